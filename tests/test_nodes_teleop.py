"""Operators of the teleop node, the controller's fault mapping and camera schedule, and the monitor."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_nodes_util import MOCK, WIPE, wait_for

from impact_hal.config import load_config
from impact_hal.control import ControlDiagnostics, SafetyCounters
from impact_hal.errors import ConfigError
from impact_hal.interfaces import TeleopDevice
from impact_hal.model import PANDA_HOME, default_model
from impact_hal.nodes.operators import ClutchOperator, OperatorStep, make_operator
from impact_hal.teleop.clutch import ClutchMapper
from impact_hal.transport.messages import ControllerDiagnostics, EpisodeKind, Fault, Health, RobotObservation, Status
from impact_hal.types import ArmState, CameraFrame, GripperState, ImpedanceTarget, Pose, TeleopSample, Twist, Wrench


def _obs(t: float, pose: Pose | None = None) -> RobotObservation:
    z = np.zeros(7)
    tcp = pose or default_model().fk(PANDA_HOME)
    return RobotObservation(
        ArmState(PANDA_HOME, z, z, tcp, Twist(), t), Wrench(stamp=t), GripperState(0.08, 0, 0, False, t)
    )


def test_demo_operator_starts_tracks_and_retains() -> None:
    op = make_operator("demo", load_config(MOCK), 50.0, 0)
    first = op.step(_obs(10.0))  # timed from the first state: the plan starts here, not at t = 0
    assert first.event == EpisodeKind.START and first.target is not None and not first.done
    assert np.allclose(first.target.pose.position, default_model().fk(PANDA_HOME).position, atol=1e-9)
    steps = [op.step(_obs(10.0 + 0.02 * i)) for i in range(1, 50)]
    assert all(s.target is not None and s.event is None for s in steps)
    end = op.step(_obs(10.0 + 1000.0))
    assert end.event == EpisodeKind.RETAIN and end.done and end.target is None


def test_unknown_operator_and_wrong_scene_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown operator"):
        make_operator("juggle", load_config(MOCK), 50.0, 0)
    with pytest.raises(ConfigError, match="cannot import"):
        make_operator("no.such.module:factory", load_config(MOCK), 50.0, 0)
    plug = replace(load_config(MOCK), backend=replace(load_config(MOCK).backend, options={"scene": "plug"}))
    with pytest.raises(ConfigError, match="wipe"):
        make_operator("demo", plug, 50.0, 0)


class _Buttons(TeleopDevice):
    """A device pushed along +x with the clutch held, retain pressed at the end."""

    backend = "test"

    def __init__(self) -> None:
        super().__init__()
        self.t = 0.0

    def _read(self) -> TeleopSample:
        self.t += 0.02
        return TeleopSample(
            Pose([0.1 * self.t, 0.0, 0.0]), clutch=self.t < 0.5, trigger=0.0, stamp=self.t, retain=self.t > 0.6
        )


def test_clutch_operator_maps_device_samples_and_ends_the_episode() -> None:
    op = ClutchOperator(_Buttons(), ClutchMapper(), task="push", episodes=1)
    home = default_model().fk(PANDA_HOME)
    out = [op.step(_obs(0.02 * i, home)) for i in range(40)]
    assert out[0].event == EpisodeKind.START
    moved = [s.target.pose.position[0] for s in out if s.target is not None]
    assert moved[-1] - home.position[0] == pytest.approx(0.1 * 0.48, abs=0.003)  # clutched motion, then paused
    ends = [s for s in out if s.event == EpisodeKind.RETAIN]
    assert len(ends) == 1 and ends[0].done
    op.close()


def test_task_operator_runs_remotely_from_the_state_stream() -> None:
    """The tasks' scripted wiping operator behind the clutch mapping, seeing only RobotObservations."""
    op = make_operator("wipe", load_config(WIPE), 50.0, 0)
    home = default_model().fk(PANDA_HOME)
    targets = []
    for i in range(60):
        s = op.step(_obs(0.02 * i, home))
        if s.target is not None:
            targets.append(s.target.pose.position)
    assert targets, "the operator engaged the clutch and produced targets"
    assert np.linalg.norm(targets[-1] - home.position) > 1e-3  # it started moving toward the eraser
    op.close()


def _diag(holding: bool, rejection: str, tank: float | None = None, ignored: bool = False) -> ControlDiagnostics:
    e = np.zeros(6)
    return ControlDiagnostics(
        0.0, "adaptive", 200.0, np.eye(6), np.eye(6), np.eye(3), e, e, np.zeros(7), 0.0, holding, rejection,
        SafetyCounters(), tank, ignored_fields=ignored,
    )  # fmt: skip


def test_fault_bits() -> None:
    from impact_hal.nodes.controller import faults_of

    assert faults_of(_diag(False, "NONE")) == Fault.NONE
    assert faults_of(_diag(True, "STALE")) == Fault.TARGET_STALE
    assert faults_of(_diag(True, "JUMP")) == Fault.TARGET_JUMP
    assert faults_of(_diag(True, "NONFINITE")) == Fault.TARGET_INVALID
    assert faults_of(_diag(True, "WORKSPACE"), sources=2) == Fault.WORKSPACE | Fault.MULTIPLE_SOURCES
    assert faults_of(_diag(False, "STALE", tank=0.0)) == Fault.ENERGY_TANK  # the last rejection is history
    assert faults_of(_diag(True, "TWIST")) == faults_of(_diag(True, "STIFFNESS")) == Fault.TARGET_LIMIT
    assert faults_of(_diag(True, "SPEED")) == faults_of(_diag(True, "JOINT_SPEED")) == Fault.SPEED_REFLEX
    assert faults_of(_diag(False, "NONE", ignored=True)) == Fault.IGNORED_FIELDS  # flagged, no hold


def test_every_rejection_has_a_fault_bit_and_every_counter_is_exported() -> None:
    from impact_hal.control.safety import Rejection
    from impact_hal.nodes.common import HOLD_FAULTS
    from impact_hal.nodes.controller import REJECTION_FAULTS

    assert set(REJECTION_FAULTS) == {r.name for r in Rejection if r != Rejection.NONE}
    assert set(REJECTION_FAULTS.values()) <= set(HOLD_FAULTS)  # a client can say why it holds
    assert len({int(f) for f in Fault if f}) == len([f for f in Fault if f]) == 11


def test_camera_schedule_staggers_and_skips() -> None:
    from impact_hal.nodes.controller import _CameraSchedule

    s = _CameraSchedule(["wrist", "back"], 10.0, 0.0)
    due = {round(t * 1e-3, 3): s.due(t * 1e-3) for t in range(0, 201)}
    fired = {t: d for t, d in due.items() if d}
    assert fired == {0.0: ["wrist"], 0.05: ["back"], 0.1: ["wrist"], 0.15: ["back"], 0.2: ["wrist"]}
    assert s.due(5.0) == ["wrist", "back"]  # far behind: one frame each, no burst
    assert s.due(5.001) == []
    assert _CameraSchedule(["wrist"], 0.0, 0.0).due(100.0) == []


def test_monitor_draws_what_it_hears(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    pytest.importorskip("rerun")
    from impact_hal.monitor.recording import MonitorView
    from impact_hal.nodes.monitor import MonitorNode
    from impact_hal.transport import keys
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    out = tmp_path / "m.rrd"
    monitor = MonitorNode(MonitorView("test", save=out), "monbot", rate=30.0, transport=transport)
    src = Node("src", "monbot", transport=transport, health_period=None)
    try:
        state = src.publisher(keys.state("monbot"), RobotObservation)
        diag = src.publisher(keys.diagnostics("monbot"), ControllerDiagnostics)
        cam = src.publisher(keys.camera("monbot", "wrist"), CameraFrame)
        health = src.publisher(keys.health("monbot"), Health)
        assert wait_for(state.matched, 10.0)
        assert wait_for(cam.matched, 10.0)
        k = np.diag([400.0, 200.0, 200.0, 30.0, 30.0, 30.0])
        for i in range(10):
            t = 0.05 * i
            state.put(_obs(t))
            hold = i >= 5
            faults = Fault.TARGET_STALE if hold else Fault.NONE
            diag.put(ControllerDiagnostics(t, 400.0, k, np.zeros(6), np.zeros(6), 0.02, faults, hold))
            cam.put(CameraFrame("wrist", np.zeros((4, 6, 3), np.uint8), np.eye(3), np.eye(4), t))
            health.put(Health("controller", Status.DEGRADED if hold else Status.OK, t, time.time()))
            time.sleep(0.01)
            monitor.tick()
        time.sleep(0.1)
        monitor.on_stop()
        assert monitor.drawn["state"] >= 5 and monitor.drawn["camera"] >= 5 and monitor.drawn["diagnostics"] >= 5
        assert monitor._last_faults == (int(Fault.TARGET_STALE), True)
        assert monitor._node_status["controller"][0] == Status.DEGRADED
        assert out.stat().st_size > 1000
    finally:
        src.close()
        monitor.close()


class _Late:
    """An operator with nothing to say for its first steps, then one target, then nothing again."""

    task = "late"

    def __init__(self) -> None:
        self.n = 0

    def step(self, obs: RobotObservation) -> OperatorStep:
        self.n += 1
        if self.n == 3:
            pose = Pose(obs.arm.tcp_pose.position + np.array([0.01, 0.0, 0.0]), obs.arm.tcp_pose.quaternion)
            return OperatorStep(ImpedanceTarget(pose, 0.0, Twist([0.1, 0.0, 0.0])), EpisodeKind.START)
        return OperatorStep(None)

    def close(self) -> None:
        pass


@pytest.mark.parametrize("every_step", [False, True])
def test_teleop_answers_every_step_only_for_lockstep(every_step: bool) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.transport import keys
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    node = TeleopNode(_Late(), "telbot", every_step=every_step, transport=transport)
    probe = Node("probe", "telbot", transport=transport, health_period=None)
    try:
        got: list[ImpedanceTarget] = []
        probe.subscribe(keys.target("telbot"), ImpedanceTarget, got.append)
        assert wait_for(node._target_pub.matched, 10.0)
        home = default_model().fk(PANDA_HOME)
        for i in range(5):
            node._step(_obs(1.0 + 0.02 * i, home))
        assert wait_for(lambda: len(got) == (5 if every_step else 1), 3.0)
        assert [t.stamp for t in got] == ([1.0 + 0.02 * i for i in range(5)] if every_step else [1.04])
        if every_step:  # before the operator's first target: the pose at start; after: its last, at rest
            assert np.allclose(got[0].pose.position, home.position) and np.allclose(got[0].twist.linear, 0.0)
            assert np.allclose(got[4].pose.position, got[2].pose.position) and np.allclose(got[4].twist.linear, 0.0)
            assert got[2].twist.linear[0] == pytest.approx(0.1)
    finally:
        probe.close()
        node.close()


def test_device_operators_are_registered(monkeypatch: pytest.MonkeyPatch) -> None:
    from impact_hal.nodes import operators

    assert {"keyboard", "spacemouse", "vr"} <= set(operators.operator_names())
    monkeypatch.setitem(operators.DEVICES, "vr", ("test_nodes_teleop:_Buttons", operators.OPENXR_TO_ROBOT))
    op = make_operator("vr", load_config(MOCK), 72.0, 0)
    assert isinstance(op, ClutchOperator) and op.episodes == 0 and op.device.is_connected
    assert op.mapper.config.device_to_robot is not None
    np.testing.assert_allclose(op.mapper.config.device_to_robot, operators.OPENXR_TO_ROBOT)
    steps = [op.step(_obs(0.02 * i)) for i in range(40)]
    assert not any(s.done for s in steps)  # a person's session: episodes until the node is stopped
    op.close()
    assert not op.device.is_connected


class _StallingHand(TeleopDevice):
    """A hand pushing along +x at 0.1 m/s with the clutch held; its samples stop for `stall` s
    of the controller's time (the hand moving on meanwhile), then come back."""

    backend = "test"

    def __init__(self, clock: list[float], stall_from: float, stall: float) -> None:
        super().__init__()
        self.clock = clock
        self.stall_from = stall_from
        self.stall = stall

    def _read(self) -> TeleopSample | None:
        t = self.clock[0]
        if self.stall_from <= t < self.stall_from + self.stall:
            return None
        return TeleopSample(Pose([0.1 * t, 0.0, 0.0]), clutch=True, trigger=0.0, stamp=t)


@pytest.mark.parametrize("follows_rule", [True, False])
def test_teleop_resumes_after_a_stall_by_re_anchoring_its_clutch(
    follows_rule: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A 2 s stall while the hand moves on 20 cm: the controller holds (stale), the hand's next
    target is far beyond the jump limit of the held pose. The teleop node sees the hold on the
    diagnostics stream and re-anchors its clutch on the TCP: tracking resumes. A client that does
    not follow the rule is rejected (JUMP) on every target and keeps holding."""
    pytest.importorskip("zenoh")
    import dataclasses as dc

    from impact_hal.config import ImpactConfig
    from impact_hal.nodes.controller import ControllerNode, ControllerOptions
    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.teleop.clutch import ClutchConfig
    from impact_hal.transport.session import TransportConfig, free_port

    robot = "resumebot"
    transport = TransportConfig(port=free_port())
    config = dc.replace(ImpactConfig(robot=robot), cameras=())
    # a 0.3 s watchdog: the test runs the controller's clock, and a loaded machine's delays between a
    # target's arrival and its pick count against its age (it is restamped with its arrival)
    options = ControllerOptions(camera_fps=0.0, progress=0.0, target_timeout=0.3)
    ctrl = ControllerNode(config, options, transport=transport)
    clock = [0.0]
    hand = _StallingHand(clock, stall_from=0.5, stall=2.0)
    op = ClutchOperator(hand, ClutchMapper(ClutchConfig(max_step=0.5)), task="push", episodes=0)
    tel = TeleopNode(op, robot, transport=transport)
    if not follows_rule:
        monkeypatch.setattr(tel, "reanchor", lambda tcp: False)
    try:
        assert wait_for(lambda: tel._target_pub.matched() and ctrl._diag_pub.matched(), 10.0)
        ctrl.tick()
        t0 = ctrl.now()
        holding_at: list[float] = []
        for _ in range(200):  # 4 s at 50 Hz: the teleop answers each state, the controller runs 20 ticks
            clock[0] = ctrl.now() - t0
            obs = RobotObservation(ctrl.loop.last_state, Wrench(stamp=clock[0]), None)  # type: ignore[arg-type]
            n = ctrl.inbox.latest.n if ctrl.inbox.latest else 0
            sent = tel.targets
            tel._step(obs)
            if tel.targets > sent:
                assert wait_for(lambda n=n: ctrl.inbox.latest is not None and ctrl.inbox.latest.n > n, 3.0)
            for _ in range(20):
                ctrl.tick()
            time.sleep(0.002)  # diagnostics reach the teleop node
            if ctrl.controller.holding:
                holding_at.append(clock[0])
            if 2.0 <= clock[0] < 2.02:
                held_x = float(ctrl.loop.last_state.tcp_pose.position[0])  # type: ignore[union-attr]
        jumps = ctrl.controller.counters.target_jump
        assert {round(t, 2) for t in holding_at} >= {0.9, 1.5, 2.4}  # stale 0.3 s after the stall began
        if follows_rule:
            assert not ctrl.controller.holding and tel.reanchors >= 1 and tel.holds.holds >= 1
            assert jumps <= 2 and not [t for t in holding_at if 2.7 < t < 3.5], (holding_at, jumps)  # resumed
            x = float(ctrl.loop.last_state.tcp_pose.position[0])  # type: ignore[union-attr]
            assert x - held_x > 0.05, (x, held_x)  # then followed the hand (0.1 m/s for ~1.4 s) from the held pose
        else:
            assert ctrl.controller.holding and jumps > 50  # every target after the stall rejected
    finally:
        tel.close()
        ctrl.on_stop()
        ctrl.close()


def _dataset(root: Path, total: object) -> Path:
    import json

    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "total_episodes": total}))
    return root


def test_dataset_episodes_continues_a_lerobot_dataset(tmp_path: Path) -> None:
    from impact_hal.nodes.teleop import dataset_episodes

    assert dataset_episodes(_dataset(tmp_path / "a", 7)) == 7
    with pytest.raises(ConfigError, match="no LeRobot dataset there"):
        dataset_episodes(tmp_path / "missing")
    with pytest.raises(ConfigError, match="no total_episodes count"):
        dataset_episodes(_dataset(tmp_path / "b", "7"))
    (tmp_path / "c" / "meta").mkdir(parents=True)
    (tmp_path / "c" / "meta" / "info.json").write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read"):
        dataset_episodes(tmp_path / "c")


def test_teleop_cli_episode_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from impact_hal.nodes.teleop import build_parser, main

    assert build_parser().parse_args([]).episode is None  # default: a recorder's count, or 0
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--episode", "3", "--dataset", str(tmp_path)])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err
    assert main(["--config", str(MOCK), "--dataset", str(tmp_path / "none")]) == 2  # one line, no traceback
    assert main(["--config", str(MOCK), "--episode", "-1"]) == 2


def _health(counters: dict[str, int], node: str = "recorder") -> Health:
    return Health(node, Status.OK, 1.0, time.time(), counters)


def test_teleop_takes_the_dataset_count_of_a_running_recorder(caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("zenoh")
    import logging
    import threading

    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import EpisodeEvent
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    node = TeleopNode(_Late(), "telbot", episode=None, recorder_wait=10.0, transport=transport)
    probe = Node("probe", "telbot", transport=transport, health_period=None)
    events: list[EpisodeEvent] = []
    probe.subscribe(keys.episode("telbot"), EpisodeEvent, events.append)
    health = probe.publisher(keys.health("telbot"), Health)
    spin = threading.Thread(target=node.spin, daemon=True)
    try:
        assert wait_for(lambda: health.matched() and node._episode_pub.matched(), 10.0)
        spin.start()  # listens for a recorder before its first step
        time.sleep(0.2)
        assert node._episode_pending  # nothing heard yet: still waiting
        health.put(_health({"loop.overruns": 1}, node="controller"))  # not a recorder: ignored
        health.put(_health({"recorder.saved": 2, "recorder.episodes": 9}))
        assert wait_for(lambda: not node._episode_pending, 5.0)
        assert node.episode == 9
        home = default_model().fk(PANDA_HOME)
        for i in range(3):  # the operator's START comes on its third step
            node._on_state(_obs(0.02 * i, home))
            time.sleep(0.05)
        assert wait_for(lambda: len(events) == 1, 5.0)
        assert events[0].kind == EpisodeKind.START and events[0].episode == 9
    finally:
        node.stop()
        spin.join(5.0)
        probe.close()
        node.close()
    # a recorder that reports only this run's saves: that, with a warning; none: 0
    quiet = TeleopNode(_Late(), "telbot2", episode=None, transport=TransportConfig(port=free_port()))
    try:
        caplog.set_level(logging.WARNING, logger="impact_hal.nodes.teleop")
        quiet._on_health(_health({"recorder.saved": 4}))
        quiet._step(_obs(0.0))
        assert quiet.episode == 4 and any("reports no recorder.episodes" in r.getMessage() for r in caplog.records)
    finally:
        quiet.close()
    alone = TeleopNode(_Late(), "telbot3", episode=None, recorder_wait=0.2, transport=TransportConfig(port=free_port()))
    try:
        t0 = time.monotonic()
        alone.stop()
        alone.spin()  # stopped at once: only the recorder wait
        assert alone.episode == 0 and not alone._episode_pending and time.monotonic() - t0 < 2.0
    finally:
        alone.close()


class _Clutching(TeleopDevice):
    """The clutch held, released at 0.3 s, engaged again at 0.5 s, retain pressed at 0.82 s."""

    backend = "test"

    def __init__(self) -> None:
        super().__init__()
        self.t = 0.0

    def _read(self) -> TeleopSample:
        self.t += 0.02
        held = self.t < 0.3 - 1e-9 or self.t >= 0.5 - 1e-9
        return TeleopSample(
            Pose([0.1 * self.t, 0.0, 0.0]), clutch=held, trigger=0.0, stamp=self.t, retain=self.t > 0.81
        )


def test_teleop_puts_the_clutch_on_the_wire_as_pause_and_resume() -> None:
    """Inside an episode a released clutch is PAUSE and its engagement RESUME, stamped with the
    step's state and sent before the step's target (docs/wire.md); a device without clutch edges
    sends only START and the end."""
    pytest.importorskip("zenoh")
    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import EpisodeEvent
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    op = ClutchOperator(_Clutching(), ClutchMapper(), task="push", episodes=1)
    node = TeleopNode(op, "clutchbot", transport=transport, screen=False)
    probe = Node("probe", "clutchbot", transport=transport, health_period=None)
    try:
        got: list[EpisodeEvent] = []
        probe.subscribe(keys.episode("clutchbot"), EpisodeEvent, got.append)
        assert wait_for(node._episode_pub.matched, 10.0)
        home = default_model().fk(PANDA_HOME)
        for i in range(1, 50):
            node._step(_obs(0.02 * i, home))
            if node.finished:
                break
        assert wait_for(lambda: len(got) == 4, 3.0), got
        assert [e.kind for e in got] == [EpisodeKind.START, EpisodeKind.PAUSE, EpisodeKind.RESUME, EpisodeKind.RETAIN]
        assert [e.stamp for e in got] == pytest.approx([0.02, 0.30, 0.50, 0.82])
        assert {e.episode for e in got} == {0} and {e.task for e in got} == {"push"}
        assert node.counters()["episode.pauses"] == 1 and node.episode == 1
    finally:
        probe.close()
        node.close()


def test_teleop_node_tells_the_operator_when_the_task_succeeds(caplog: pytest.LogCaptureFixture) -> None:
    """A remote operator sees success: the controller's TaskState edges become log lines."""
    pytest.importorskip("zenoh")
    import logging

    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import TaskState
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    caplog.set_level(logging.INFO, logger="impact_hal.nodes.teleop")
    transport = TransportConfig(port=free_port())
    node = TeleopNode(_Late(), "taskbot", transport=transport, screen=False)
    probe = Node("probe", "taskbot", transport=transport, health_period=None)
    try:
        pub = probe.publisher(keys.task("taskbot"), TaskState)
        assert wait_for(pub.matched, 10.0)
        for t, done in ((1.0, False), (1.1, False), (1.2, True), (1.3, True)):
            pub.put(TaskState(t, "plug", done, None, (), 0.012 if done else 0.002, done))
            assert wait_for(lambda done=done: node.task_success is done, 3.0)
    finally:
        probe.close()
        node.close()
    lines = [r.getMessage() for r in caplog.records if "task plug" in r.getMessage()]
    assert lines == ["teleop: task plug: success at t=1.200 s, plug 12.0 mm deep"]
