"""The camera node on real hardware (`impact_hal.nodes.camera.DeviceCameraNode`), with `synthetic`
cameras and the FCI fake instead of devices: it publishes each frame once, stamped in robot time
mapped from the controller's state stream (`impact_hal.nodes.robot_clock`), never before the first
state; a flange camera follows the TCP pose on the wire; the controller with ``--cameras node``
opens no camera; bad input is one line."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("zenoh")

from test_nodes_util import node_env, wait_for

from impact_hal import geometry
from impact_hal.backends.fci.frames import inverse_transform, parse_transform
from impact_hal.config import BackendConfig, ImpactConfig
from impact_hal.nodes.camera import DeviceCameraNode
from impact_hal.nodes.robot_clock import RobotClock, StateHistory
from impact_hal.testing.fakes import robot as fake
from impact_hal.transport import keys
from impact_hal.transport.messages import RobotObservation, Status
from impact_hal.transport.node import Node
from impact_hal.transport.session import TransportConfig, free_port
from impact_hal.types import ArmState, CameraFrame, CameraSpec, Pose, Twist

ROBOT = "panda"
IP = "10.0.0.31"
K = 1234.5  # robot clock - local monotonic of the state publisher below (s)
SPECS = (CameraSpec("wrist", 48, 64, 60.0), CameraSpec("back", 48, 64, 60.0))
EE_TO_TCP = [0.0, 0.0, 0.2, 0.0, 0.0, -0.3826834323650898, 0.9238795325112867]
F_T_EE = [0.01, -0.02, 0.1034, 0.0871557, 0.0, 0.0, 0.9961947]  # 10 deg about x: no product here commutes
WRIST_POSE = [0.07, 0.0, 0.05, 0.0, 0.0, 0.7071068, 0.7071068]
BACK = {"kind": "synthetic", "position": [-0.05, 0.41, 0.56], "look_at": [0.45, 0.0, 0.05]}
DEVICES = {"wrist": {"kind": "synthetic", "mount": "flange", "pose": WRIST_POSE}, "back": BACK}
STAMP_BOUND = 2e-3  # s: a frame's robot stamp is at most this early and 0.1 ms late (robot_clock's bound)
# s: the least delay of ~250 states through a real controller process; a few tenths of a ms on a
# quiet machine (printed), up to ~10 ms with two CPU hogs beside the test
LIVE_DELAY_BOUND = 0.02


def fci_config(**options: Any) -> ImpactConfig:
    base: dict[str, Any] = {
        "driver": "fake",
        "ip": IP,
        "gripper": "none",
        "ft": "franka",
        "realtime_config": "ignore",
        "f_t_ee": F_T_EE,
        "ee_to_tcp": EE_TO_TCP,
        "camera_devices": DEVICES,
    }
    base.update(options)
    return ImpactConfig(robot=ROBOT, backend=BackendConfig("fci", base), cameras=SPECS)


@pytest.fixture(autouse=True)
def _servers() -> Iterator[None]:
    fake.reset_servers()
    yield
    fake.reset_servers()


@pytest.fixture
def port() -> int:
    return free_port()


def _camera_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("camera-") and t.is_alive()]


# ------------------------------------------------------------------ the clock mapping, in isolation


def test_robot_clock_takes_the_least_delayed_state_of_its_window() -> None:
    now = [100.0]
    clock = RobotClock(window=2.0, local=lambda: now[0])
    assert clock.offset() is None and clock.now() is None and clock.to_robot(1.0) is None
    theta = 50.0  # robot - local
    rng = np.random.default_rng(0)
    delays = rng.uniform(0.5e-3, 5e-3, 400)
    delays[100] = 0.1e-3  # the least delayed message, at local 100.4 s
    for i, d in enumerate(delays):  # 200 Hz for 2 s: stamped when sent, observed d later
        sent = 100.0 + i * 0.005
        clock.observe(sent + theta, sent + d)
    assert clock.offset() == pytest.approx(theta - 0.1e-3, abs=1e-12)  # the max; a mean would be 2.75 ms low
    assert np.mean([theta - d for d in delays]) < theta - 2e-3
    now[0] = 102.0
    assert clock.now() == pytest.approx(102.0 + theta - 0.1e-3, abs=1e-9)
    later = np.full(120, 1e-3)
    for i, d in enumerate(later, start=400):  # 0.6 s more: the 0.1 ms sample leaves the 2 s window
        sent = 100.0 + i * 0.005
        clock.observe(sent + theta, sent + d)
    arrivals = 100.0 + np.arange(520) * 0.005 + np.concatenate([delays, later])
    inside = arrivals >= arrivals[-1] - 2.0  # brute force: the least delay among the window's samples
    assert not inside[100] and clock.offset() == pytest.approx(theta - np.concatenate([delays, later])[inside].min())
    first = clock.synced_at
    clock.observe(3.0, 103.0)  # the stamp went back: a restarted controller, a new epoch
    assert clock.resets == 1 and clock.offset() == pytest.approx(-100.0) and clock.synced_at == 103.0 != first


def test_state_history_gives_the_pose_nearest_an_instant() -> None:
    hist = StateHistory(size=4)
    assert hist.nearest(1.0) is None
    for i in range(6):
        hist.add(_observation(1.0 + 0.004 * i, np.array([0.1 * i, 0.0, 0.3])))
    assert len(hist) == 4  # the newest four: stamps 1.008 .. 1.020
    pose, stamp = hist.nearest(1.0131)  # type: ignore[misc]
    assert stamp == pytest.approx(1.012) and pose[0, 3] == pytest.approx(0.3)
    assert hist.nearest(5.0)[1] == pytest.approx(1.020)  # type: ignore[index]
    assert hist.nearest(0.0)[1] == pytest.approx(1.008)  # type: ignore[index]
    assert hist.nearest(None)[1] == pytest.approx(1.020)  # type: ignore[index]


# ------------------------------------------------------------------ the node over Zenoh


def _tcp_at(stamp: float) -> np.ndarray:
    """The published TCP pose as a function of its robot stamp: 0.2 m/s along x, pointing down."""
    position = np.array([0.3 + 0.2 * (stamp - K - _T0[0]), 0.05, 0.4])
    return geometry.transform(position, geometry.rpy_to_matrix(np.pi, 0.0, 0.4))


_T0 = [0.0]


def _observation(
    stamp: float, position: np.ndarray | None = None, matrix: np.ndarray | None = None
) -> RobotObservation:
    if matrix is None:
        matrix = geometry.transform(np.asarray(position), np.eye(3))
    pose = Pose(matrix[:3, 3].copy(), geometry.matrix_to_quat(matrix[:3, :3]))
    arm = ArmState(np.zeros(7), np.zeros(7), np.zeros(7), pose, Twist(), stamp)
    return RobotObservation(arm)


class StatePublisher:
    """Publishes `RobotObservation`s at 250 Hz on a robot clock `K` s ahead of this host's
    monotonic clock, each stamped up to 3 ms before it is put (a transport delay, as seen by the
    receiver), with the TCP moving as `_tcp_at` says."""

    def __init__(self, node: Node) -> None:
        self.pub = node.publisher(keys.state(ROBOT), RobotObservation)
        self.first: float | None = None
        self.stamps: list[float] = []
        self._stop = threading.Event()
        self._rng = np.random.default_rng(3)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.004):
            stamp = time.monotonic() + K - float(self._rng.uniform(0.0, 3e-3))
            if self.first is None:
                self.first = stamp
            self.stamps.append(stamp)
            self.pub.put(_observation(stamp, matrix=_tcp_at(stamp)))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def test_frames_carry_robot_time_and_the_flange_camera_follows_the_tcp(port: int) -> None:
    _T0[0] = time.monotonic()
    node = DeviceCameraNode(fci_config(), transport=TransportConfig(port=port), health_period=None)
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    got: list[tuple[CameraFrame, float]] = []
    lock = threading.Lock()

    def on_frame(f: CameraFrame) -> None:
        with lock:
            got.append((f, time.monotonic()))

    probe.subscribe(keys.cameras_all(ROBOT), CameraFrame, on_frame)
    states = StatePublisher(probe)
    runner = threading.Thread(target=node.run, daemon=True)
    runner.start()
    try:
        assert wait_for(lambda: node.frames_before_state >= 20, 5.0)  # 60 fps x 2 cameras, streaming
        assert got == [] and node.counters()["camera.frames_sent"] == 0  # no frame before the first state
        assert node.health_status()[0] == Status.DEGRADED
        states.start()
        assert wait_for(lambda: len(got) >= 120, 10.0)  # ~1 s of both cameras
        offset_error = node.clock.offset() - K  # type: ignore[operator]
    finally:
        states.stop()
        node.stop()
        runner.join(10.0)
        time.sleep(0.1)
        probe.close()
    with lock:
        frames = list(got)
    assert not runner.is_alive() and not _camera_threads()
    counters = node.counters()
    assert counters["camera.frames_sent"] == len(frames) == sum(node.frames_sent.values())
    assert counters["camera.frames_before_state"] >= 20 and counters["camera.errors"] == 0
    assert counters["camera.stale"] == 0 and counters["clock.resets"] == 0
    for name in ("wrist", "back"):
        stamps = [f.stamp for f, _ in frames if f.name == name]
        assert len(stamps) == len(set(stamps)) == node.frames_sent[name] >= 50  # each frame once
        assert np.all(np.diff(stamps) > 0.0)
    # robot time: the mapping is within its bound, and no frame is stamped after it arrived here
    assert -STAMP_BOUND <= offset_error <= 1e-4, offset_error
    assert states.first is not None
    for f, received in frames:
        assert f.stamp >= states.first - STAMP_BOUND  # captured after the first state
        assert received + K - 0.1 <= f.stamp <= received + K + 1e-4  # robot time of a capture just before arrival
    # the base camera stays where the config puts it; the wrist camera rides on the published TCP
    back = np.array([f.extrinsics for f, _ in frames if f.name == "back"])
    expected_back = geometry.transform(
        np.array(BACK["position"]), geometry.look_at(np.array(BACK["position"]), np.array(BACK["look_at"]))
    )
    np.testing.assert_allclose(back, np.broadcast_to(expected_back, back.shape), atol=1e-12)
    f_t_tcp = parse_transform(F_T_EE) @ parse_transform(EE_TO_TCP)
    cam_in_flange = parse_transform(WRIST_POSE)
    published = np.array(states.stamps)
    lags, xs = [], []
    for f, _ in frames:
        if f.name != "wrist":
            continue
        tcp_seen = f.extrinsics @ inverse_transform(cam_in_flange) @ f_t_tcp  # the TCP pose it was placed from
        seen = (tcp_seen[0, 3] - 0.3) / 0.2 + K + _T0[0]  # the stamp of that pose (_tcp_at inverted)
        i = int(np.argmin(np.abs(published - seen)))
        assert abs(published[i] - seen) < 1e-6  # the pose of a published state, composed as the config says
        np.testing.assert_allclose(tcp_seen, _tcp_at(published[i]), atol=1e-9)
        lags.append(f.stamp - published[i])
        # the newest state at capture: none newer had been put 0.1 s before it (on a quiet machine
        # 20 ms holds; a loaded one, as CI's two test workers, can hold a state back for longer)
        if i + 1 < len(published):
            assert published[i + 1] > f.stamp - 0.1, (f.stamp, published[i], published[i + 1])
        xs.append(f.extrinsics[0, 3])
    # not from the future, and typically a state period old (250 Hz, up to 3 ms delay)
    assert min(lags) > -STAMP_BOUND and np.median(lags) < 6e-3, np.percentile(lags, [0, 50, 100])
    assert max(xs) - min(xs) > 0.1  # it moved with the arm: 0.2 m/s over ~1 s
    summary = node.summary()["camera"]
    assert summary["source"] == "devices" and summary["clock"]["states"] > 100
    print(f"robot clock offset error {offset_error * 1e3:+.3f} ms, latency {summary['latency']}")


def test_a_camera_that_stops_is_counted_stale_and_shown_in_health(port: int) -> None:
    devices = {"back": {**BACK, "stale_after": 0.2}}
    cfg = fci_config(camera_devices=devices, f_t_ee=None)
    cfg = ImpactConfig(robot=ROBOT, backend=cfg.backend, cameras=(SPECS[1],))  # no flange camera: no f_t_ee needed
    node = DeviceCameraNode(cfg, transport=TransportConfig(port=port), health_period=None)
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    states = StatePublisher(probe)
    runner = threading.Thread(target=node.run, daemon=True)
    states.start()
    runner.start()
    try:
        assert wait_for(lambda: node.frames_sent["back"] >= 10, 5.0)
        assert node.health_status()[0] == Status.OK
        node.cams["back"].source.grab = lambda timeout: time.sleep(0.01)  # type: ignore[attr-defined]
        assert wait_for(lambda: node.stale == 1, 3.0)
        sent = node.frames_sent["back"]
        status, detail = node.health_status()
        assert status == Status.DEGRADED and "back stale" in detail
        time.sleep(0.5)
        assert node.stale == 1 and node.frames_sent["back"] == sent  # counted once per outage, nothing sent
    finally:
        states.stop()
        node.stop()
        runner.join(10.0)
        probe.close()
    assert node.counters()["camera.stale"] == 1 and node.errors == 0


def test_without_any_state_the_node_exits_1_after_its_timeout(port: int) -> None:
    node = DeviceCameraNode(fci_config(), state_timeout=0.6, transport=TransportConfig(port=port), health_period=None)
    t0 = time.monotonic()
    assert node.run() == 1
    assert 0.5 < time.monotonic() - t0 < 5.0
    assert "no state on impact/panda/state" in node.failure and node.health_status()[0] == Status.FAULT
    assert sum(node.frames_sent.values()) == 0 and node.frames_before_state > 0
    assert not _camera_threads()


# ------------------------------------------------------------------ with the controller on the FCI fake


def test_controller_with_cameras_node_opens_no_camera_and_the_node_stamps_in_its_robot_time(port: int) -> None:
    from impact_hal.nodes.controller import ControllerNode, ControllerOptions

    fake.serve(IP, realtime=True, franka_hand=False)  # F_T_EE = identity, wall-paced robot time
    cfg = fci_config(f_t_ee=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    tp = TransportConfig(port=port)
    options = ControllerOptions(cameras="node", tuning=False, progress=0.0)
    ctrl = ControllerNode(cfg, options, transport=tp)
    assert ctrl.robot is not None and dict(ctrl.robot.cameras) == {} and ctrl.robot.spec.cameras == ()
    assert not _camera_threads()  # no device opened in the controller process
    node = DeviceCameraNode(cfg, transport=tp, health_period=None)
    probe = Node("probe", ROBOT, transport=tp, health_period=None)
    states: list[tuple[float, np.ndarray]] = []
    frames: list[CameraFrame] = []
    sent: list[tuple[float, float]] = []  # (robot stamp, the controller's CLOCK_MONOTONIC when it encoded)

    def on_state(o: RobotObservation, header: Any) -> None:
        states.append((o.stamp, o.arm.tcp_pose.matrix()))
        sent.append((o.stamp, header.sent_ns * 1e-9))

    probe.subscribe(keys.state(ROBOT), RobotObservation, on_state, with_header=True)
    probe.subscribe(keys.cameras_all(ROBOT), CameraFrame, frames.append)
    cam_runner = threading.Thread(target=node.run, daemon=True)
    cam_runner.start()
    codes: list[int] = []
    ctrl_runner = threading.Thread(target=lambda: codes.append(ctrl.run()), daemon=True)
    try:
        assert wait_for(lambda: node._pubs["wrist"].matched(), 5.0)
        ctrl_runner.start()  # the fake's readOnce paces robot time to the wall clock
        assert wait_for(lambda: len(frames) >= 100 and len(states) >= 250, 10.0)
        now = time.monotonic()
        estimate = node.clock.offset()
    finally:
        ctrl.stop()
        ctrl_runner.join(10.0)
        node.stop()
        cam_runner.join(10.0)
        probe.close()
    assert codes == [0]
    # Each state left the controller at `sent` (same host, same clock) and arrived later, so the
    # node's estimate (max of stamp - arrival over its window) is at most the max of stamp - sent
    # over the same window, and below it by no more than the least delay of that window. This
    # holds however the fake's robot clock moves (it slips behind the wall clock when the loop
    # runs late, which a real robot's does not).
    bound = max(stamp - t for stamp, t in sent if t >= now - node.clock.window)
    assert bound - LIVE_DELAY_BOUND <= estimate <= bound + 1e-3, (estimate, bound)  # type: ignore[operator]
    print(f"robot clock offset {(estimate - bound) * 1e3:+.3f} ms from the least-delayed state's")  # type: ignore[operator]
    summary = ctrl.summary()
    assert summary["camera"]["mode"] == "node" and summary["camera"]["errors"] == 0
    assert "camera/wrist.tx" not in summary["counters"]  # the controller sent no frame
    assert node.frames_sent["wrist"] > 40 and node.frames_sent["back"] > 40
    stamps = np.array([s for s, _ in states])
    assert stamps[0] > 12.0  # the fake's robot clock starts at 12.345 s, not at this host's monotonic
    offsets = [stamp - t for stamp, t in sent]
    slip = max(offsets) - min(offsets)  # how far the fake's robot clock fell behind the wall clock
    for f in frames:  # in the fake's robot time: after the first state, before the last (+ the stop, the slip)
        assert stamps[0] - STAMP_BOUND <= f.stamp <= stamps[-1] + 0.1 + slip
    for name in ("wrist", "back"):
        assert np.all(np.diff([f.stamp for f in frames if f.name == name]) > 0.0)
    ee_t_tcp = parse_transform(EE_TO_TCP)
    for f in frames[-20:]:  # the arm holds its pose (no target): the wrist camera sits at the flange's
        if f.name == "wrist":
            i = int(np.argmin(np.abs(stamps - f.stamp)))
            expected = states[i][1] @ inverse_transform(ee_t_tcp) @ parse_transform(WRIST_POSE)
            np.testing.assert_allclose(f.extrinsics, expected, atol=1e-3)


def test_cameras_node_in_simulation_is_snapshot(port: int) -> None:
    pytest.importorskip("mujoco", reason="the simulated robot of this check is MuJoCo's (mujoco not installed)")
    from test_nodes_util import WIPE

    from impact_hal.config import load_config
    from impact_hal.nodes.controller import ControllerNode, ControllerOptions

    ctrl = ControllerNode(load_config(WIPE), ControllerOptions(cameras="node"), transport=TransportConfig(port=port))
    try:
        assert ctrl._snap_pub is not None and ctrl._cam_pubs == {}  # snapshots for camera nodes, no frame here
    finally:
        ctrl.close()
        ctrl._shutdown_robot()


# ------------------------------------------------------------------ the command lines


def _write_config(path: Path, devices: str) -> Path:
    path.write_text(
        f"""robot = "{ROBOT}"
[backend]
name = "fci"
driver = "fake"
ip = "{IP}"
gripper = "none"
ft = "franka"
{devices}
[cameras.wrist]
height = 48
width = 64
[cameras.back]
height = 48
width = 64
"""
    )
    return path


def test_bad_camera_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    good = """f_t_ee = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
[backend.camera_devices.wrist]
kind = "synthetic"
mount = "flange"
[backend.camera_devices.back]
kind = "synthetic"
"""
    cfg = _write_config(tmp_path / "real.toml", good)
    no_f_t_ee = _write_config(tmp_path / "no_fte.toml", good.split("\n", 1)[1])
    no_device = _write_config(tmp_path / "no_dev.toml", good.split("[backend.camera_devices.back]")[0])
    cases = [
        ("camera", ["--config", cfg, "--cameras", "left"], "--cameras: ['left'] not in the config"),
        ("camera", ["--config", cfg, "--cameras", "back", "back"], "each camera once"),
        ("camera", ["--config", no_f_t_ee], "f_t_ee"),
        ("camera", ["--config", no_f_t_ee, "--cameras", "back", "--state-timeout", "-1"], "--state-timeout"),
        ("camera", ["--config", no_device], "camera 'back' of [cameras] has no device"),
        ("controller", ["--config", cfg, "--cameras", "nodes"], "invalid choice: 'nodes'"),
        ("controller", ["--config", no_f_t_ee, "--cameras", "snapshot"], "--cameras snapshot"),  # as before
    ]
    for module, args, match in cases:
        run = subprocess.run(
            [sys.executable, "-m", f"impact_hal.nodes.{module}", *map(str, args), "--zenoh-port", str(free_port())],
            env=node_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 2, (args, run.stderr)
        assert match in run.stderr and "Traceback" not in run.stderr, (args, run.stderr)
        if "invalid choice" not in match:  # a node's own check: one error line (argparse prints its usage)
            assert sum(" ERROR " in ln for ln in run.stderr.splitlines()) == 1, (args, run.stderr)


def test_sim_seconds_counts_from_the_start_on_a_robot_whose_clock_is_not_at_zero(port: int) -> None:
    """The FCI fake's robot clock starts at 12.345 s: --sim-seconds 0.2 runs 0.2 s of it (~200
    ticks), not a single tick because robot time is already past 0.2 s."""
    from impact_hal.nodes.controller import ControllerNode, ControllerOptions

    fake.serve(IP, realtime=True, franka_hand=False)
    cfg = fci_config(f_t_ee=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    options = ControllerOptions(cameras="node", tuning=False, progress=0.0, sim_seconds=0.2)
    ctrl = ControllerNode(cfg, options, transport=TransportConfig(port=port))
    start = ctrl.now()
    assert start > 12.0
    codes: list[int] = []
    runner = threading.Thread(target=lambda: codes.append(ctrl.run()), daemon=True)
    runner.start()
    runner.join(10.0)
    if runner.is_alive():
        ctrl.stop()
        runner.join(5.0)
    assert codes == [0]
    assert 180 <= ctrl.loop.ticks <= 220, ctrl.loop.ticks
    assert 0.2 - 1e-6 <= ctrl.loop.last_state.stamp + ctrl.dt - start <= 0.22  # type: ignore[union-attr]


def test_a_cameras_stamps_only_increase_when_the_offset_estimate_falls(port: int) -> None:
    """The window's best sample ages out and the estimate drops by 5 ms between two captures
    1 ms apart: the second frame is stamped just after the first, not 4 ms before it."""
    node = DeviceCameraNode(fci_config(), transport=TransportConfig(port=port), health_period=None)
    sent: list[CameraFrame] = []

    class _Pub:
        def put(self, frame: CameraFrame) -> None:
            sent.append(frame)

    try:
        node._pubs = {name: _Pub() for name in node.cams}  # type: ignore[misc]
        frame = node.cams["back"].read()
        t = time.monotonic()
        node.clock.observe(100.0, t - 0.001)  # offset 100 - (t - 1 ms)
        node._publish(dataclasses.replace(frame, stamp=t))
        # 3 s later: the first sample left the window, and the only one in it is 6 ms lower
        node.clock.observe(103.0 - 0.005, t + 3.0)
        assert node.clock.offset() == pytest.approx(100.0 - 0.005 - t, abs=1e-6)
        node._publish(dataclasses.replace(frame, stamp=t + 0.001))  # captured 1 ms after the first
    finally:
        node.stop()
        node.close()
    assert [f.name for f in sent] == ["back", "back"]
    assert sent[1].stamp > sent[0].stamp
    assert node.stamps_held == 1 and node.counters()["camera.stamps_held"] == 1
