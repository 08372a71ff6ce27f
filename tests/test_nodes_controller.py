"""The controller node as a process on loopback: targets move the TCP, the watchdog holds when the
teleop dies, lockstep is deterministic, bad messages are dropped and counted. In process: the
pacers' protocols (lockstep waits inside a period's first tick, timeouts, the wall pacer's
period), the loop tuning, and the realtime tick (newest target after the read, hooks before
the tick's publishing, the 100 ms watchdog)."""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")

from test_nodes_util import MOCK, WIPE, node_procs, wait_for

from impact_hal.errors import ConfigError
from impact_hal.model import panda_spec
from impact_hal.nodes.clock import MAX_LAG, LockstepPacer, WallPacer
from impact_hal.nodes.common import LoopTuning, TargetInbox
from impact_hal.nodes.controller import ControllerNode, ControllerOptions
from impact_hal.transport import keys
from impact_hal.transport.codec import Header, encode
from impact_hal.transport.messages import ControllerDiagnostics, Fault, Health, RobotObservation, Status
from impact_hal.transport.node import Node
from impact_hal.transport.session import TransportConfig, free_port, open_session
from impact_hal.types import CameraFrame, ImpedanceTarget, Pose

ROBOT = "panda"  # configs/mock.toml and mujoco_wipe.toml
TIMEOUT = 0.1  # the controller's default target timeout


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def probe(port: int) -> Iterator[Node]:
    node = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    yield node
    node.close()


class Recorder:
    """Everything the probe hears, with CLOCK_MONOTONIC arrival times."""

    def __init__(self, node: Node) -> None:
        self.states: list[RobotObservation] = []
        self.targets: list[tuple[float, ImpedanceTarget]] = []
        self.diags: list[tuple[float, ControllerDiagnostics]] = []
        self.health: list[tuple[float, Health]] = []
        self.frames: dict[str, int] = {}
        node.subscribe(keys.state(ROBOT), RobotObservation, self.states.append)
        node.subscribe(keys.target(ROBOT), ImpedanceTarget, lambda m: self.targets.append((time.monotonic(), m)))
        node.subscribe(
            keys.diagnostics(ROBOT), ControllerDiagnostics, lambda m: self.diags.append((time.monotonic(), m))
        )
        node.subscribe(keys.health(ROBOT), Health, lambda m: self.health.append((time.monotonic(), m)))
        node.subscribe(keys.cameras_all(ROBOT), CameraFrame, self._frame)

    def _frame(self, f: CameraFrame) -> None:
        self.frames[f.name] = self.frames.get(f.name, 0) + 1

    def controller_health(self) -> list[Health]:
        return [h for _, h in self.health if h.node == "controller"]


def test_targets_move_the_tcp(tmp_path: Path, port: int, probe: Node) -> None:
    rec = Recorder(probe)
    with node_procs(tmp_path, port) as start:
        ctrl = start("controller", "--config", MOCK, "--camera-fps", "10")
        pub = probe.publisher(keys.target(ROBOT), ImpedanceTarget)
        assert wait_for(lambda: rec.states, 30.0), ctrl.output()[-2000:]
        home = rec.states[-1].arm.tcp_pose
        goal = home.position + np.array([0.06, 0.03, -0.05])
        for i in range(60):  # 1.2 s at 50 Hz, ramping to the goal in 1 s
            pos = home.position + min(1.0, i / 50) * (goal - home.position)
            pub.put(ImpedanceTarget(Pose(pos, home.quaternion), rec.states[-1].stamp))
            time.sleep(0.02)
        d = rec.diags[-1][1]  # while targets flow
        assert not d.holding and d.faults == Fault.NONE and d.k_st >= 200.0 and d.target_age < 0.05
        assert np.trace(d.stiffness[:3, :3]) == pytest.approx(d.k_st + 2 * 200.0)  # U diag(k_st, k_min, k_min) U^T
        time.sleep(0.6)  # targets stop: the arm settles at the goal (holding it at k_min)
        final = rec.states[-1].arm.tcp_pose.position
        assert np.linalg.norm(final - home.position) > 0.05
        assert np.linalg.norm(final - goal) < 0.02, (final, goal)
        # the streams: state at ~250 Hz of backend time, diagnostics, both cameras, health
        stamps = np.array([s.stamp for s in rec.states[-100:]])
        assert np.allclose(np.diff(stamps), 0.004, atol=1e-6)
        assert rec.diags[-1][1].holding
        assert rec.frames.get("wrist", 0) >= 5 and rec.frames.get("back", 0) >= 5
        assert wait_for(lambda: any(h.status == Status.OK for h in rec.controller_health()), 3.0)
        # uptime: seconds since the node started (not the machine's uptime), so under a minute here
        assert 0.0 < rec.controller_health()[-1].uptime < 60.0
        assert ctrl.stop() == 0
        summary = ctrl.last_json()
        assert summary["lockstep_timeouts"] == 0 and summary["counters"]["target.ok"] >= 55


def test_watchdog_holds_within_the_timeout_when_the_teleop_dies(tmp_path: Path, port: int, probe: Node) -> None:
    rec = Recorder(probe)
    with node_procs(tmp_path, port) as start:
        ctrl = start("controller", "--config", MOCK, "--camera-fps", "0")
        teleop = start("teleop", "--config", MOCK, "--operator", "demo", "--rate", "50")
        assert wait_for(lambda: len(rec.targets) >= 60, 40.0), teleop.output()[-2000:] + ctrl.output()[-2000:]
        moving = [d for _, d in rec.diags[-5:]]
        assert not any(d.holding for d in moving)
        teleop.proc.kill()  # mid-motion: the plan's first move lasts 4 s
        teleop.proc.wait()
        assert wait_for(lambda: any(d.holding for _, d in rec.diags), 2.0)
        t_last = rec.targets[-1][0]
        t_hold, hold = next((t, d) for t, d in rec.diags if d.holding)
        latency = t_hold - t_last
        print(f"hold latency {latency * 1e3:.1f} ms after the last target (target age {hold.target_age * 1e3:.1f} ms)")
        assert Fault.TARGET_STALE in hold.faults
        assert TIMEOUT <= hold.target_age <= TIMEOUT + 0.0011  # backend clock: within one tick of the timeout
        assert TIMEOUT - 0.01 <= latency <= TIMEOUT + 0.05  # wall clock, on a loaded machine
        assert wait_for(
            lambda: any(h.status == Status.DEGRADED and "TARGET_STALE" in h.detail for h in rec.controller_health()),
            1.0,
        )
        # no torque spike at the switch to k_min: every tick's step within the rate limit, all within tau_max
        tau = np.array([s.arm.tau for s in rec.states])
        tau_max = panda_spec().tau_max
        assert np.all(np.abs(tau) <= tau_max + 1e-9)
        assert np.max(np.abs(np.diff(tau, axis=0))) <= 4 * 1.0 + 1e-9  # states 4 ticks apart, 1 Nm per tick
        # fresh targets: tracking resumes
        pub = probe.publisher(keys.target(ROBOT), ImpedanceTarget)
        last_target = rec.targets[-1][1]
        n_diag = len(rec.diags)

        def resumed() -> bool:
            pub.put(ImpedanceTarget(last_target.pose, rec.states[-1].stamp))
            time.sleep(0.02)
            return any(not d.holding for _, d in rec.diags[n_diag:])

        assert wait_for(resumed, 3.0)
        time.sleep(0.6)  # a health report with the counters; the targets stopped again: a second hold
        counters = rec.controller_health()[-1].as_dict()
        assert counters["control.hold_events"] == 2
        assert counters["tau.max_step_mNm"] <= 1000  # controller-side record of every tick
        assert counters["tau.max_abs_mNm"] <= 1000 * float(tau_max.max())
        assert ctrl.stop() == 0


def _lockstep_run(tmp_path: Path, tag: str) -> dict[str, object]:
    port = free_port()
    with node_procs(tmp_path / tag, port) as start:
        ctrl = start("controller", "--config", WIPE, "--clock", "lockstep", "--camera-fps", "0", "--sim-seconds", "1.5")
        start("teleop", "--config", WIPE, "--operator", "demo", "--rate", "50", "--lockstep")
        assert ctrl.proc.wait(60.0) == 0, ctrl.output()[-3000:]
        return ctrl.last_json()


def test_lockstep_runs_are_identical(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = _lockstep_run(tmp_path, "a"), _lockstep_run(tmp_path, "b")
    assert a["ticks"] == b["ticks"] == 1500
    assert a["lockstep_timeouts"] == b["lockstep_timeouts"] == 0
    assert a["counters"]["target.ok"] == 75  # type: ignore[index]  # one target per 20 ms period
    assert a["final"] == b["final"]  # bit-identical q, dq, TCP pose
    assert a["k_st_max"] == b["k_st_max"] and a["peak_force_n"] == b["peak_force_n"]
    assert a["final"]["q"] != panda_spec().q_home.tolist()  # type: ignore[index]  # it did move


def test_malformed_and_wrong_version_targets_are_dropped_and_counted(tmp_path: Path, port: int, probe: Node) -> None:
    rec = Recorder(probe)
    raw = open_session(TransportConfig(port=port))
    try:
        with node_procs(tmp_path, port) as start:
            ctrl = start("controller", "--config", MOCK, "--camera-fps", "0")
            assert wait_for(lambda: rec.states, 30.0), ctrl.output()[-2000:]
            pub = raw.declare_publisher(keys.target(ROBOT))
            home = rec.states[-1].arm.tcp_pose
            good = encode(ImpedanceTarget(Pose(home.position, home.quaternion), rec.states[-1].stamp), seq=1, source=9)
            v2 = bytearray(good)
            v2[4] = 2
            nan = bytearray(good)
            struct.pack_into("<d", nan, 40, math.nan)
            bad = [b"", b"junk", bytes(v2), bytes(nan), encode(rec.states[-1]), good[:-8], good + b"\0"]
            for b in bad:
                pub.put(b)
            pub.put(good)
            assert wait_for(lambda: rec.diags and math.isfinite(rec.diags[-1][1].target_age), 3.0)

            def counters() -> dict[str, int]:
                hs = rec.controller_health()
                return hs[-1].as_dict() if hs else {}

            assert wait_for(lambda: counters().get("target.dropped", 0) == len(bad), 3.0), counters()
            c = counters()
            assert c["target.dropped.version"] == 1 and c["target.dropped.type"] == 1
            assert c["target.dropped.invalid"] == 1 and c["target.dropped.length"] == 4
            assert c["target.ok"] == 1
            assert any(h.status == Status.DEGRADED for h in rec.controller_health())
            # still running: states keep coming, and a well-formed target is still tracked
            n = len(rec.states)
            assert wait_for(lambda: len(rec.states) > n + 50, 2.0)
            assert ctrl.proc.poll() is None
            target = ImpedanceTarget(Pose(home.position, home.quaternion), rec.states[-1].stamp)
            for i in range(20):
                pub.put(encode(target, seq=2 + i, source=9))
                time.sleep(0.02)
            assert not rec.diags[-1][1].holding
            assert ctrl.stop() == 0
    finally:
        raw.close()


# ---------------------------------------------------------------------------- in-process: the tick and the clocks


class FakeStepper:
    """A `Stepper` on a fake clock: records ticks, boundary states and the targets applied."""

    def __init__(self, dt: float = 0.001) -> None:
        self.dt = dt
        self.inbox = TargetInbox()
        self.overruns = 0
        self.lockstep_timeouts = 0
        self.boundary_every = 0
        self.t = 0.0
        self.applied = 0
        self.events: list[tuple[str, float]] = []
        self.stamps: list[float] = []  # stamp of each applied target
        self.sources: list[int] = []  # header source of each applied target
        self.stop_after = 10**9
        self.stop_in_wait = False
        self._stopping = False

    @property
    def stopping(self) -> bool:
        return self._stopping

    def now(self) -> float:
        return self.t

    def tick(self, boundary: object | None = None) -> None:
        self.events.append(("read", self.t))
        if boundary is not None:
            picked = boundary(self.t)  # type: ignore[operator]
            if picked is not None:
                arrival, stamp = picked
                self.applied = arrival.n
                self.stamps.append(stamp)
                self.sources.append(arrival.header.source)
        self.events.append(("write", self.t))
        self.t = round(self.t + self.dt, 9)
        if len([e for e in self.events if e[0] == "write"]) >= self.stop_after:
            self._stopping = True

    def publish_boundary(self, state: object) -> None:
        self.events.append(("boundary", float(state)))  # type: ignore[arg-type]
        if self.stop_in_wait:
            self._stopping = True


def _header(stamp: float = 0.0, source: int = 7) -> Header:
    return Header(1, 0, 0, source, 0, stamp, time.monotonic_ns(), 0)


def _target(stamp: float) -> ImpedanceTarget:
    return ImpedanceTarget(Pose([0.3, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0]), stamp)


def test_lockstep_waits_inside_the_first_tick_and_applies_the_matching_target() -> None:
    ctl = FakeStepper()
    ctl.stop_after = 9  # three 3-tick periods
    answered: list[float] = []

    def publish_boundary(state: object) -> None:  # the operator answers each boundary at once
        t = float(state)  # type: ignore[arg-type]
        ctl.events.append(("boundary", t))
        if t not in answered:
            answered.append(t)
            ctl.inbox.on_target(_target(t - 0.02), _header())  # an old answer: ignored by the matching rule
            ctl.inbox.on_target(_target(t), _header())

    ctl.publish_boundary = publish_boundary  # type: ignore[method-assign]
    LockstepPacer(0.003, timeout=1.0).run(ctl)
    assert ctl.boundary_every == 3 and ctl.lockstep_timeouts == 0
    assert ctl.stamps == pytest.approx([0.0, 0.003, 0.006])  # restamped t_k
    # each period: read, then the boundary state (the one just read), the target, write; then 2 more ticks
    kinds = [k for k, _ in ctl.events]
    assert kinds[:8] == ["read", "boundary", "write", "read", "write", "read", "write", "read"]
    assert kinds.count("boundary") == 3


def test_lockstep_takes_only_the_commanders_targets() -> None:
    """A second source answering each boundary first (with a matching stamp) is never applied:
    lockstep waits for the commander's answer."""
    ctl = FakeStepper()
    ctl.stop_after = 9
    answered: list[float] = []

    def publish_boundary(state: object) -> None:
        t = float(state)  # type: ignore[arg-type]
        if t not in answered:
            answered.append(t)
            if t == 0.0:
                ctl.inbox.on_target(_target(t), _header(source=7))  # the first after idle commands
            ctl.inbox.on_target(_target(t), _header(source=8))  # the intruder, first each period
            if t > 0.0:
                ctl.inbox.on_target(_target(t), _header(source=7))

    ctl.publish_boundary = publish_boundary  # type: ignore[method-assign]
    LockstepPacer(0.003, timeout=1.0).run(ctl)
    assert ctl.lockstep_timeouts == 0 and ctl.sources == [7, 7, 7]
    assert ctl.inbox.foreign == 3 and ctl.inbox.foreign_within()


def test_lockstep_timeout_runs_on_the_wall_clock_and_resynchronises() -> None:
    ctl = FakeStepper()
    ctl.stop_after = 6
    t0 = time.monotonic()
    LockstepPacer(0.003, timeout=0.05, start_timeout=0.05).run(ctl)
    assert ctl.lockstep_timeouts == 1 and ctl.stamps == []
    assert time.monotonic() - t0 >= 0.05 + 0.003  # the wait, then wall-paced ticks
    ctl2 = FakeStepper()
    ctl2.stop_after = 9

    def publish_boundary(s: object) -> None:  # nothing for the first period, then an answer to each
        t = float(s)  # type: ignore[arg-type]
        if t >= 0.003 and len(ctl2.stamps) < round(t / 0.003):
            # the first answer is stamped before its t_k: only an unsynchronised pacer takes it
            ctl2.inbox.on_target(_target(0.0 if t < 0.005 else t), _header())

    ctl2.publish_boundary = publish_boundary  # type: ignore[method-assign]
    LockstepPacer(0.003, timeout=0.02, start_timeout=0.02).run(ctl2)
    assert ctl2.lockstep_timeouts == 1
    assert ctl2.stamps == pytest.approx([0.003, 0.006])  # resynchronised on the next period


def test_lockstep_stop_while_waiting_ends_the_tick_before_its_write() -> None:
    ctl = FakeStepper()
    ctl.stop_in_wait = True
    LockstepPacer(0.003, timeout=0.0).run(ctl)
    assert [k for k, _ in ctl.events] == ["read", "boundary"]


def test_wall_pacer_keeps_the_period_and_counts_a_long_stall() -> None:
    ctl = FakeStepper(dt=0.002)
    ctl.stop_after = 50
    walls: list[float] = []
    tick = ctl.tick

    def timed_tick(boundary: object | None = None) -> None:
        walls.append(time.monotonic())
        if len(walls) == 20:
            time.sleep(MAX_LAG + 0.02)  # a stall beyond MAX_LAG: dropped, not caught up
        tick(boundary)

    ctl.tick = timed_tick  # type: ignore[method-assign]
    WallPacer(spin=2e-4).run(ctl)
    assert ctl.overruns == 1
    gaps = np.diff(walls[25:])
    assert abs(float(np.median(gaps)) - 0.002) < 2e-4
    with pytest.raises(ConfigError):
        WallPacer(spin=-1.0)


def test_loop_tuning_applies_and_restores() -> None:
    import gc
    import sys

    interval, enabled = sys.getswitchinterval(), gc.isenabled()
    with LoopTuning(switch_interval=1e-4) as tuning:
        assert sys.getswitchinterval() == pytest.approx(1e-4)
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        assert "gc frozen, collected between ticks" in tuning.applied
        junk = []
        for _ in range(3000):  # cycles: only a collection frees them
            a: list[object] = []
            a.append(a)
            junk.append(a)
        del junk, a
        tuning.collect()
        assert sum(tuning.collections) >= 1
    assert sys.getswitchinterval() == pytest.approx(interval)
    assert gc.isenabled() == enabled and gc.get_freeze_count() == 0


@pytest.fixture
def mock_node(port: int) -> Iterator[ControllerNode]:
    from impact_hal.config import ImpactConfig

    config = dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=())
    node = ControllerNode(
        config,
        ControllerOptions(state_rate=1000.0, camera_fps=0.0),
        name="controller_inproc",
        transport=TransportConfig(port=port),
    )
    yield node
    node.on_stop()
    node.close()


def test_realtime_tick_takes_the_newest_target_and_hooks_before_publishing(mock_node: ControllerNode) -> None:
    node = mock_node
    order: list[str] = []
    put = node._state_pub.put
    node._state_pub.put = lambda msg: (order.append("state"), put(msg))[1]  # type: ignore[method-assign]
    node.target_hooks.append(lambda a: order.append(f"hook {a.n}"))
    node.tick()
    assert order == ["state"]
    home = node.loop.last_state.tcp_pose  # type: ignore[union-attr]
    for dx in (0.01, 0.02):  # two targets between ticks: the newest wins
        pose = Pose(home.position + np.array([dx, 0.0, 0.0]), home.quaternion)
        node.inbox.on_target(ImpedanceTarget(pose, 123.0), _header())
    before = node.now()
    node.tick()
    assert order == ["state", "hook 2", "state"]  # hook right after the torque, then the tick's state
    target = node.loop.target
    assert target.pose.position[0] == pytest.approx(home.position[0] + 0.02)
    assert before - 0.01 < target.stamp <= before  # restamped: its arrival in backend time
    node.tick()
    assert order[-1] == "state"  # no new target: no hook
    # the watchdog: holds once the newest target is older than 0.1 s of backend time
    ticks = 0
    while not node.controller.holding and ticks < 200:
        node.tick()
        ticks += 1
    assert node.controller.holding and 98 <= ticks <= 101


def test_progress_lines_every_progress_seconds_of_backend_time(port: int, caplog: pytest.LogCaptureFixture) -> None:
    """A graph run (`make demo`) shows where it is: one line per `progress` s of sim time."""
    import logging

    from impact_hal.config import ImpactConfig

    with pytest.raises(ConfigError, match="progress"):
        ControllerOptions(progress=-1.0)
    config = dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=())
    options = ControllerOptions(camera_fps=0.0, progress=0.1)
    node = ControllerNode(config, options, name="ctrl_progress", transport=TransportConfig(port=port))
    caplog.set_level(logging.INFO, logger="impact_hal.nodes.controller")
    try:
        for _ in range(250):  # 0.25 s at 1 kHz: lines at 0.1 and 0.2 s
            node.tick()
        lines = lambda: [r.getMessage() for r in caplog.records if "s sim" in r.getMessage()]  # noqa: E731
        assert wait_for(lambda: len(lines()) >= 2, 5.0)  # logged from the publish worker
        time.sleep(0.05)
    finally:
        node.on_stop()
        node.close()
    got = lines()
    assert len(got) == 2, got
    assert got[0].startswith("ctrl_progress: t = 0.1 s sim") and got[1].startswith("ctrl_progress: t = 0.2 s sim")
    assert all("k_st" in line for line in got)


def test_summary_is_written_first_and_a_closed_stdout_is_survived(tmp_path: Path, port: int) -> None:
    """``controller | tee`` and Ctrl-C: tee dies first, so the summary's print finds a closed
    pipe. The --summary file is written before the print, and the node still exits 0 without a
    traceback (nor the interpreter's 'Exception ignored' on its last flush)."""
    import subprocess
    import sys

    from test_nodes_util import node_env

    out, err = tmp_path / "summary" / "run.json", tmp_path / "stderr.log"
    cmd = [sys.executable, "-m", "impact_hal.nodes.controller", "--config", str(MOCK), "--camera-fps", "0"]
    cmd += ["--sim-seconds", "0.3", "--summary", str(out), "--zenoh-port", str(port)]
    with err.open("wb") as log:
        proc = subprocess.Popen(cmd, env=node_env(), stdout=subprocess.PIPE, stderr=log)
        assert proc.stdout is not None
        proc.stdout.close()  # the reader is gone before the node prints anything
        code = proc.wait(60.0)
    text = err.read_text(errors="replace")
    assert code == 0, text[-3000:]
    assert "Traceback" not in text and "Exception ignored" not in text, text[-3000:]
    assert "stdout is closed" in text
    import json

    summary = json.loads(out.read_text())
    assert summary["node"] == "controller" and summary["ticks"] >= 250


def test_task_state_is_published_in_simulation_at_its_rate_and_at_stop(port: int, probe: Node) -> None:
    """The scene's task state on ``task`` (docs/wire.md): erased fraction and ink cells of the wipe
    scene every 0.1 s of backend time, then the end state at stop; a mock (no scene) sends none."""
    pytest.importorskip("mujoco")
    from impact_hal.config import ImpactConfig, load_config
    from impact_hal.transport.messages import TaskState

    with pytest.raises(ConfigError, match="task_rate"):
        ControllerOptions(task_rate=-1.0)
    got: list[TaskState] = []
    probe.subscribe(keys.task(ROBOT), TaskState, got.append)
    config = dataclasses.replace(load_config(WIPE), cameras=())
    options = ControllerOptions(camera_fps=0.0, progress=0.0, task_rate=10.0)
    node = ControllerNode(config, options, name="ctrl_task", transport=TransportConfig(port=port))
    try:
        assert wait_for(node._task_pub.matched, 10.0)  # type: ignore[union-attr]
        for _ in range(250):  # 0.25 s at 1 kHz: samples at 0.001, 0.1 and 0.2 s
            node.tick()
        assert wait_for(lambda: len(got) >= 3, 5.0)
    finally:
        node.on_stop()
        node.close()
    assert wait_for(lambda: len(got) >= 4, 5.0)  # and the end state
    time.sleep(0.05)
    assert len(got) == 4, [m.stamp for m in got]
    assert [m.stamp for m in got] == pytest.approx([0.001, 0.101, 0.201, 0.251], abs=1.5e-3)
    for m in got:
        assert m.task == "wipe" and not m.success and m.insertion_depth is None and not m.inserted
        assert m.erased_fraction == 0.0 and len(m.ink_erased) > 0 and not any(m.ink_erased)  # nothing wiped yet
    mock = ControllerNode(
        dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=()),
        ControllerOptions(camera_fps=0.0, progress=0.0),
        name="ctrl_mock",
        transport=TransportConfig(port=port),
    )
    try:
        assert mock._task_pub is None  # no scene, no task state (as on a real robot)
    finally:
        mock.on_stop()
        mock.close()
