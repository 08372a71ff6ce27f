"""The camera node (`impact_hal.nodes.camera`): the controller publishes scene snapshots and
renders nothing; the camera node draws every one of them, stamped with its backend time, the
same pixels as the robot's own cameras; lockstep runs give the same frames; bad input is one
line."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("mujoco", reason="the camera node renders MuJoCo scenes (mujoco not installed)")

from test_nodes_util import MOCK, WIPE, node_env, node_procs, wait_for

from impact_hal.backends.render import SceneRenderer
from impact_hal.config import create_robot, load_config
from impact_hal.nodes.camera import CameraNode
from impact_hal.transport import keys
from impact_hal.transport.node import Node
from impact_hal.transport.session import TransportConfig, free_port
from impact_hal.types import CameraFrame, SceneSnapshot

ROBOT = "panda"


def test_camera_node_draws_each_snapshot_as_the_robots_own_cameras() -> None:
    port = free_port()
    cfg = load_config(WIPE)
    robot = create_robot(cfg)
    robot.connect()
    robot.reset(2)
    rng = np.random.default_rng(1)
    snaps, expected = [], {}
    for i in range(3):  # three poses the home pose is not, drawn here by the robot's own cameras
        q = robot.scene_snapshot().joints.copy()
        q[:7] += rng.normal(0.0, 0.05, 7)
        robot._sim.pose_for_render(q, {})  # type: ignore[attr-defined]
        snap = robot.scene_snapshot()
        snaps.append(SceneSnapshot(0.1 * (i + 1), snap.seed, snap.joints, snap.bodies, snap.erased))
        expected[snaps[-1].stamp] = {c: robot.cameras[c].read().rgb for c in ("wrist", "back")}
    robot.disconnect()
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    node = CameraNode(SceneRenderer(cfg), ROBOT, transport=TransportConfig(port=port), health_period=None)
    got: list[CameraFrame] = []
    probe.subscribe(keys.cameras_all(ROBOT), CameraFrame, got.append)
    pub = probe.publisher(keys.snapshot(ROBOT), SceneSnapshot)
    sent = threading.Event()

    def drive() -> None:  # the node renders on the thread that made its renderer (GL): this one's caller
        try:
            if wait_for(pub.matched, 10.0):
                for i, snap in enumerate(snaps):
                    pub.put(snap)
                    wait_for(lambda n=2 * (i + 1): len(got) >= n, 20.0)
                sent.set()
        finally:
            node.stop()

    thread = threading.Thread(target=drive, daemon=True)
    thread.start()
    try:
        assert node.run() == 0
    finally:
        thread.join(30.0)
        probe.close()
    assert sent.is_set()
    assert sorted((f.stamp, f.name) for f in got) == sorted((t, c) for t in expected for c in ("wrist", "back"))
    for f in got:
        assert np.array_equal(f.rgb, expected[f.stamp][f.name]), (f.name, f.stamp)
    assert node.frames_sent == 6 and node.snapshots == 3 and node.snapshots_dropped == 0
    assert node.summary()["camera"]["render"]["n"] == 3


def test_snapshots_beyond_the_queue_are_dropped_and_counted() -> None:
    cfg = load_config(WIPE)
    node = CameraNode(
        SceneRenderer(cfg, ["back"]), ROBOT, queue=2, transport=TransportConfig(port=free_port()), health_period=None
    )
    try:
        snap = SceneSnapshot(0.0, 0, np.zeros(9), np.array([[0.0, 0, 0, 0, 0, 0, 1]]), np.zeros(12, bool))
        for _ in range(5):
            node._on_snapshot(snap)  # nothing renders meanwhile: the node is not spinning
        assert (node.snapshots, node.snapshots_dropped, len(node._pending)) == (5, 3, 2)
        assert node.counters()["camera.snapshots_dropped"] == 3
        assert node.summary()["camera"]["frames_dropped"] == 3
    finally:
        node.close()
        node.renderer.close()


def _frames_of_a_lockstep_run(tmp_path: Path) -> tuple[list[tuple[str, float, str]], dict]:
    port = free_port()
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    frames: list[tuple[str, float, str]] = []
    lock = threading.Lock()

    def on_frame(f: CameraFrame) -> None:
        with lock:
            frames.append((f.name, f.stamp, hashlib.sha256(f.rgb.tobytes()).hexdigest()))

    probe.subscribe(keys.cameras_all(ROBOT), CameraFrame, on_frame)
    try:
        with node_procs(tmp_path, port) as start:
            cam = start("camera", "--config", WIPE)
            ctrl = start(
                "controller",
                "--config",
                WIPE,
                "--clock",
                "lockstep",
                "--cameras",
                "snapshot",
                "--camera-fps",
                "10",
                "--sim-seconds",
                "1.0",
            )
            start("teleop", "--config", WIPE, "--operator", "demo", "--rate", "50", "--lockstep")
            assert ctrl.proc.wait(120.0) == 0, ctrl.output()[-3000:]
            if hasattr(os, "SCHED_IDLE"):  # a rendering camera node yields the CPU to the controller
                assert os.sched_getscheduler(cam.proc.pid) == os.SCHED_IDLE
            summary = ctrl.last_json()
            assert wait_for(lambda: len(frames) >= 2 * summary["camera"]["snapshots_sent"], 10.0)
    finally:
        probe.close()
    with lock:
        return sorted(frames), summary


def test_lockstep_with_a_camera_node_gives_the_same_frames_every_run(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, sa = _frames_of_a_lockstep_run(tmp_path / "a")
    b, sb = _frames_of_a_lockstep_run(tmp_path / "b")
    for s in (sa, sb):
        cam = s["camera"]
        assert cam["mode"] == "snapshot" and cam["errors"] == 0 and cam["frame_wait_timeouts"] == 0
        assert cam["snapshots_sent"] == 11  # after the first tick, then every 0.1 s up to 1 s of backend time
    assert len(a) == 22 and a == b  # every snapshot drawn once per camera; the same stamps and pixels
    stamps = sorted({t for _, t, _ in a})
    assert stamps[0] == pytest.approx(0.001) and np.allclose(np.diff(stamps[1:]), 0.1, atol=1e-9)
    assert len({h for n, _, h in a if n == "back"}) > 1  # the scene moved: the frames differ


def test_snapshot_cameras_need_a_simulator_and_the_node_checks_its_input(tmp_path: Path) -> None:
    env = node_env()
    ctrl = subprocess.run(
        [sys.executable, "-m", "impact_hal.nodes.controller", "--config", MOCK, "--cameras", "snapshot"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ctrl.returncode == 2
    assert "--cameras snapshot" in ctrl.stderr and "mock" in ctrl.stderr and "Traceback" not in ctrl.stderr
    for args, match in [
        (["--config", WIPE, "--cameras", "left"], "not in the config"),
        (["--config", MOCK], "mock"),
        (["--config", WIPE, "--queue", "0"], "--queue"),
    ]:
        run = subprocess.run(
            [sys.executable, "-m", "impact_hal.nodes.camera", *args],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 2, run.stderr
        assert match in run.stderr and "Traceback" not in run.stderr


def test_zenoh_carries_frames_between_processes_through_shared_memory() -> None:
    """Our sessions keep Zenoh's shared-memory transport on: a 240x320 frame from another process
    on this host arrives as a shared-memory buffer, not over the socket."""
    port = free_port()
    import zenoh  # noqa: F401  (the probe's session below)

    from impact_hal.transport.session import open_session

    session = open_session(TransportConfig(port=port))
    shm: list[bool] = []
    sub = session.declare_subscriber(keys.camera(ROBOT, "wrist"), lambda s: shm.append(s.payload.as_shm() is not None))
    code = f"""
import time, numpy as np
from impact_hal.transport.node import Node
from impact_hal.transport import keys
from impact_hal.transport.session import TransportConfig
from impact_hal.types import CameraFrame
n = Node("sender", "{ROBOT}", transport=TransportConfig(port={port}), health_period=None)
pub = n.publisher(keys.camera("{ROBOT}", "wrist"), CameraFrame)
deadline = time.monotonic() + 10
while not pub.matched() and time.monotonic() < deadline:
    time.sleep(0.02)
frame = CameraFrame("wrist", np.zeros((240, 320, 3), np.uint8), np.eye(3), np.eye(4), 0.0)
for _ in range(10):
    pub.put(frame); time.sleep(0.05)
time.sleep(0.5)
n.close()
"""
    try:
        proc = subprocess.run([sys.executable, "-c", code], env=node_env(), capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        time.sleep(0.2)
        assert len(shm) >= 8 and sum(shm) >= len(shm) - 2, shm  # the first may precede the SHM handshake
    finally:
        sub.undeclare()
        session.close()


def _dataset_of_a_lockstep_run(tmp_path: Path) -> tuple[dict[str, np.ndarray], list[str], dict]:
    from impact_hal.dataset import LeRobotDatasetReader
    from impact_hal.dataset.features import camera_key

    port = free_port()
    out = tmp_path / "ds"
    with node_procs(tmp_path, port) as start:
        rec = start("recorder", "--config", WIPE, "--out", out, "--task", "wipe")
        start("camera", "--config", WIPE)
        ctrl = start(
            "controller",
            *("--config", WIPE, "--clock", "lockstep", "--cameras", "snapshot", "--camera-fps", "10"),
            *("--sim-seconds", "2.0", "--lockstep-timeout", "5"),
        )
        tele = start(
            "teleop", *("--config", WIPE, "--operator", "demo", "--rate", "50", "--lockstep", "--max-seconds", "1.0")
        )
        assert tele.proc.wait(120.0) == 0, tele.output()[-3000:]  # RETAIN at 1 s of backend time
        assert wait_for(lambda: (out / "meta" / "episodes").is_dir(), 30.0), rec.output()[-3000:]
        assert ctrl.stop() == 0
        assert rec.stop() == 0, rec.output()[-3000:]
        summary = ctrl.last_json()
    with LeRobotDatasetReader(out) as ds:
        assert ds.num_episodes == 1
        rows = ds.episode(0)
        n = len(rows["timestamp"])
        pixels = [
            hashlib.sha256(ds.video_frame(0, camera_key(c), i).tobytes()).hexdigest()
            for c in ("wrist", "back")
            for i in range(n)
        ]
    return rows, pixels, summary


def test_lockstep_with_a_camera_node_records_the_same_dataset_every_run(tmp_path: Path) -> None:
    """The recorder node pairs states, frames, diagnostics and targets by stamp: two lockstep runs
    with the same seed write the same episode, value for value and pixel for pixel."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, pa, sa = _dataset_of_a_lockstep_run(tmp_path / "a")
    b, pb, _ = _dataset_of_a_lockstep_run(tmp_path / "b")
    assert sa["camera"]["frame_wait_timeouts"] == 0
    assert len(a["timestamp"]) >= 40  # ~1 s at 50 fps
    for key in a:
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
    assert pa == pb
    assert len(set(pa)) > 2  # the images change over the episode
