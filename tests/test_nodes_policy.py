"""The policy node on loopback: a tiny Imp-ACT trained for a few steps drives the mock controller
(learned stiffness law); its targets arrive, are tracked, and set the controller's k_st."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("torch")

from test_learning_util import TINY as TINY_ACT
from test_nodes_util import MOCK, node_procs, wait_for

from impact_hal import geometry
from impact_hal.learning.data import SyntheticSource
from impact_hal.learning.train import train
from impact_hal.nodes.policy import build_parser
from impact_hal.transport import keys
from impact_hal.transport.messages import ControllerDiagnostics, Fault, Health, Status
from impact_hal.transport.node import Node
from impact_hal.transport.session import TransportConfig, free_port
from impact_hal.types import ImpedanceTarget

ROBOT = "panda"
K_MIN, K_MAX = 250.0, 800.0  # the test config's; the synthetic k_st spans 200..1000
HOME = np.array([0.3069, 0.0, 0.4869])  # the mock arm's TCP at q_home (rotation pi about x)
TINY = TINY_ACT


class NearHome(SyntheticSource):
    """The synthetic episodes on a 2 cm loop about the mock arm's home TCP, so the policy's
    targets pass the controller's jump and workspace checks. Every pose dimension varies: a
    constant one has no spread to normalise by, and an untrained model's output there is
    unnormalised far from the data."""

    @staticmethod
    def _pose(p: float) -> np.ndarray:
        pos = HOME + np.array([0.02 * math.cos(p), 0.02 * math.sin(p), 0.01 * math.sin(2.0 * p)])
        r = geometry.rpy_to_matrix(math.pi + 0.05 * math.sin(p), 0.05 * math.cos(p), 0.1 * math.sin(p))
        return np.concatenate([pos, geometry.rot6d_from_matrix(r), [0.04 + 0.04 * math.sin(p)]])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    out = tmp_path_factory.mktemp("policy_run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(NearHome(n_episodes=2, episode_length=16, image_size=(48, 64)), out, 20, 8, config=TINY, progress=False)
    finally:
        torch.set_num_threads(before)
    return out


def _learned_config(tmp_path: Path) -> Path:
    text = MOCK.read_text()
    for old, new in (
        ('stiffness = "adaptive"', 'stiffness = "learned"'),
        ("k_min = 200.0", f"k_min = {K_MIN}"),
        ("k_max = 1000.0", f"k_max = {K_MAX}"),
    ):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "mock_learned.toml"
    path.write_text(text)
    return path


def test_parser() -> None:
    args = build_parser().parse_args(["--config", "c.toml", "--checkpoint", "ck", "--lockstep"])
    assert args.rate == 50.0 and args.lockstep and args.checkpoint == "ck"


def test_policy_drives_the_learned_stiffness_controller(tmp_path: Path, checkpoint: Path) -> None:
    port = free_port()
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    targets: list[ImpedanceTarget] = []
    diags: list[ControllerDiagnostics] = []
    health: list[Health] = []
    probe.subscribe(keys.target(ROBOT), ImpedanceTarget, targets.append)
    probe.subscribe(keys.diagnostics(ROBOT), ControllerDiagnostics, diags.append)
    probe.subscribe(keys.health(ROBOT), Health, health.append)
    cfg = _learned_config(tmp_path)
    try:
        with node_procs(tmp_path, port) as start:
            ctrl = start("controller", "--config", cfg, "--camera-fps", "10")
            pol = start("policy", "--config", cfg, "--checkpoint", checkpoint, "--device", "cpu", "--threads", "1")
            logs = lambda: pol.output()[-2000:] + ctrl.output()[-2000:]  # noqa: E731
            assert wait_for(lambda: len(targets) >= 50, 45.0), logs()
            n = len(diags)
            assert wait_for(lambda: len(diags) >= n + 25, 5.0), logs()
            time.sleep(0.2)
            recent = diags[n:]
            assert not any(d.holding for d in recent), [(d.faults, d.stamp) for d in recent if d.holding]
            assert all(d.faults == Fault.NONE for d in recent)
            sent = {t.k_st for t in targets}
            assert None not in sent and all(K_MIN <= k <= K_MAX for k in sent)  # type: ignore[operator]
            for d in recent:  # the learned law applies the policy's (clamped) k_st as it was sent
                assert K_MIN <= d.k_st <= K_MAX
                assert d.k_st in sent, (d.k_st, sorted(sent)[:5])
            assert all(t.gripper is not None for t in targets)
            assert wait_for(lambda: any(h.node == "policy" and h.status == Status.OK for h in health), 3.0)
            counters = [h for h in health if h.node == "policy"][-1].as_dict()
            assert counters.get("policy.targets", 0) >= 50 and counters.get("policy.errors", 0) == 0
            assert pol.proc.poll() is None
            assert pol.stop() == 0
            assert ctrl.stop() == 0
            summary = ctrl.last_json()
            assert K_MIN <= summary["k_st_min"] <= summary["k_st_max"] <= K_MAX
    finally:
        probe.close()


def test_lockstep_answers_every_period(tmp_path: Path, checkpoint: Path) -> None:
    port = free_port()
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    targets: list[ImpedanceTarget] = []
    probe.subscribe(keys.target(ROBOT), ImpedanceTarget, targets.append)
    cfg = _learned_config(tmp_path)
    try:
        with node_procs(tmp_path, port) as start:
            ctrl = start(
                "controller", "--config", cfg, "--clock", "lockstep", "--camera-fps", "10", "--sim-seconds", "1.0"
            )
            pol = start(
                "policy", "--config", cfg, "--checkpoint", checkpoint, "--rate", "50", "--lockstep", "--threads", "1"
            )
            assert ctrl.proc.wait(60.0) == 0, pol.output()[-2000:] + ctrl.output()[-3000:]
            summary = ctrl.last_json()
    finally:
        probe.close()
    assert summary["ticks"] == 1000 and summary["lockstep_timeouts"] == 0
    assert summary["counters"]["target.ok"] == 50  # one target per 20 ms period
    learned = [t.k_st for t in targets if t.k_st != K_MIN]  # the first answers hold at k_min until frames come
    assert learned and all(K_MIN <= k <= K_MAX for k in learned)  # type: ignore[operator]
    assert K_MIN <= summary["k_st_min"] <= summary["k_st_max"] <= K_MAX


def test_intra_op_threads_leave_a_core_for_the_controller():
    from impact_hal.nodes.policy import intra_op_threads

    assert intra_op_threads(3, cores=2) == 3  # an explicit request wins
    assert intra_op_threads(0, cores=8) == 7
    assert intra_op_threads(0, cores=2) == 1
    assert intra_op_threads(0, cores=1) == 1  # never zero
    assert 1 <= intra_op_threads(0) < max(2, os.cpu_count() or 2)


def test_decoded_camera_frames_reach_torch_writable(checkpoint: Path) -> None:
    """Frames off the wire are read-only views of the message; torch warns on sharing those
    ("The given NumPy array is not writable"), so the node hands the policy writable images."""
    import warnings

    from impact_hal.config import create_robot, load_config
    from impact_hal.learning.policy import ImpACTPolicy
    from impact_hal.nodes.policy import PolicyNode
    from impact_hal.transport.codec import decode, encode
    from impact_hal.transport.messages import RobotObservation
    from impact_hal.types import CameraFrame

    policy = ImpACTPolicy.load(checkpoint, device="cpu")
    seen: list[dict[str, np.ndarray]] = []
    select = policy.select_target

    def spy(images: dict[str, np.ndarray], state: np.ndarray, stamp: float) -> ImpedanceTarget:
        seen.append(images)
        return select(images, state, stamp)

    policy.select_target = spy  # type: ignore[method-assign]
    robot = create_robot(load_config(MOCK))
    robot.connect()
    node = PolicyNode(policy, ROBOT, transport=TransportConfig(port=free_port()))
    try:
        h, w = policy.config.image_size
        for cam in policy.config.camera_names:  # twice the trained size: the resizing path
            frame = CameraFrame(cam, np.full((2 * h, 2 * w, 3), 7, np.uint8), np.eye(3), np.eye(4), 0.0)
            wire = decode(encode(frame), CameraFrame)
            assert not wire.rgb.flags.writeable  # what the subscriber delivers
            node._on_frame(wire)
        arm = robot.arm.read()
        obs = RobotObservation(arm, robot.ft.read(), robot.gripper.read() if robot.gripper else None)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            node._step(obs)
    finally:
        node.close()
        robot.disconnect()
    assert node.targets == 1 and node.errors == 0
    assert seen and all(img.flags.writeable for img in seen[0].values())
    assert all(np.all(img == 7) for img in seen[0].values())


class _FixedPolicy:
    """The few things the node reads of an `ImPACTPolicy`: no cameras, a fixed target."""

    class config:  # noqa: N801 - mirrors ImPACTPolicy.config
        camera_names: tuple[str, ...] = ()

    k_min = 200.0

    def reset(self) -> None:
        """Nothing to forget."""

    def select_target(self, images: dict[str, np.ndarray], state: np.ndarray, stamp: float) -> ImpedanceTarget:
        from impact_hal.types import Pose

        return ImpedanceTarget(Pose([0.4, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0]), stamp, k_st=300.0)


def test_policy_claims_command_and_tells_its_user_about_a_hold(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from test_nodes_util import wait_for

    from impact_hal.config import create_robot, load_config
    from impact_hal.nodes.policy import PolicyNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import (
        CommandClaim,
        CommandKind,
        ControllerDiagnostics,
        Fault,
        RobotObservation,
    )
    from impact_hal.transport.node import Node

    transport = TransportConfig(port=free_port())
    node = PolicyNode(_FixedPolicy(), "polbot", transport=transport)  # type: ignore[arg-type]
    probe = Node("probe", "polbot", transport=transport, health_period=None)
    robot = create_robot(load_config(MOCK))
    robot.connect()
    claims: list[tuple[CommandClaim, int]] = []
    probe.subscribe(keys.command("polbot"), CommandClaim, lambda m, h: claims.append((m, h.source)), with_header=True)
    caplog.set_level(logging.WARNING, logger="impact_hal.nodes.policy")
    try:
        assert wait_for(node._command_pub.matched, 10.0)
        obs = RobotObservation(robot.arm.read(), robot.ft.read(), None)
        node._step(obs)
        assert wait_for(lambda: len(claims) == 1, 3.0)
        assert claims[0][0].kind == CommandKind.CLAIM and claims[0][0].node == "policy"
        assert claims[0][1] == node._target_pub.source  # the claimant is the targets' source
        z = np.zeros(6)
        hold = ControllerDiagnostics(1.0, 200.0, np.eye(6), z, z, 0.0, Fault.TARGET_JUMP, holding=True)
        node.holds.on_diagnostics(hold)
        node.holds.on_diagnostics(hold)  # the same hold again: no new edge
        node._step(obs)
        node._step(obs)
        lines = [r.getMessage() for r in caplog.records if "holds" in r.getMessage()]
        assert len(lines) == 1 and "TARGET_JUMP" in lines[0] and "jump limits of the held pose" in lines[0]
        assert node.counters()["controller.holds"] == 1
        node.on_stop()
        assert wait_for(lambda: claims[-1][0].kind == CommandKind.RELEASE, 3.0)
    finally:
        robot.disconnect()
        probe.close()
        node.close()


class _ResetCounting(_FixedPolicy):
    """`_FixedPolicy` that counts its resets."""

    def __init__(self) -> None:
        self.reset_calls = 0

    def reset(self) -> None:
        self.reset_calls += 1


class _CameraPolicy(_ResetCounting):
    """`_ResetCounting` reading one camera: it records the value of each image it steps on."""

    class config:  # noqa: N801 - mirrors ImPACTPolicy.config
        camera_names: tuple[str, ...] = ("wrist",)

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[int] = []

    def select_target(self, images: dict[str, np.ndarray], state: np.ndarray, stamp: float) -> ImpedanceTarget:
        self.seen.append(int(images["wrist"][0, 0, 0]))
        return super().select_target(images, state, stamp)


def _frame(stamp: float, value: int, name: str = "wrist") -> object:
    from impact_hal.types import CameraFrame

    return CameraFrame(name, np.full((4, 4, 3), value, np.uint8), np.eye(3), np.eye(4), stamp)


class _Spinning:
    """A `PolicyNode` of `policy` spinning on a thread, its targets recorded instead of sent."""

    def __init__(self, policy: object, **kwargs: object) -> None:
        import threading

        from impact_hal.config import create_robot, load_config
        from impact_hal.nodes.policy import PolicyNode

        self.node = PolicyNode(policy, "polbot", every_step=True, transport=TransportConfig(port=free_port()), **kwargs)  # type: ignore[arg-type]
        self.targets: list[ImpedanceTarget] = []
        self.node._put = self.targets.append  # type: ignore[method-assign]
        self.robot = create_robot(load_config(MOCK))
        self.robot.connect()
        self.thread = threading.Thread(target=self.node.spin, daemon=True)
        self.thread.start()

    def state(self, stamp: float) -> None:
        from dataclasses import replace

        from impact_hal.transport.messages import RobotObservation

        arm = replace(self.robot.arm.read(), stamp=stamp)
        self.node._on_state(RobotObservation(arm, self.robot.ft.read(), None))

    def close(self) -> None:
        self.node.stop()
        self.thread.join(5.0)
        self.node.close()
        self.robot.disconnect()


def test_lockstep_answers_a_state_only_with_its_frames() -> None:
    """The frames and the state arrive in either order: a lockstep step waits for the frame of
    its state, unless the camera's interval says no newer frame is due by then."""
    policy = _CameraPolicy()
    run = _Spinning(policy, frame_wait=10.0)
    node = run.node
    try:
        node._on_frame(_frame(0.0, 0))
        run.state(0.02)  # before its frame: the frame of 0.0 is not its (the interval is unknown yet)
        time.sleep(0.3)
        assert run.targets == [] and node.steps == 0
        node._on_frame(_frame(0.02, 2))
        assert wait_for(lambda: len(run.targets) == 1, 3.0)
        assert policy.seen == [2] and run.targets[0].stamp == 0.02
        run.state(0.04)  # the interval is known now (20 ms): the frame of 0.02 is not the one of 0.04
        time.sleep(0.3)
        assert len(run.targets) == 1
        node._on_frame(_frame(0.04, 4))
        assert wait_for(lambda: len(run.targets) == 2, 3.0)
        assert policy.seen == [2, 4] and node.frame_timeouts == 0
    finally:
        run.close()
    # a camera slower than the policy: its newest frame is current until its next one is due
    node._on_frame(_frame(0.1, 10))
    node._interval.clear()
    node._on_frame(_frame(0.2, 20))  # a 10 fps camera
    newest = node._frames["wrist"]
    assert node._interval["wrist"] == pytest.approx(0.1)
    assert node.current(newest, 0.2) and node.current(newest, 0.26) and node.current(newest, 0.28)
    assert not node.current(newest, 0.3)  # its next frame is due: wait for it
    assert not node.current(newest, 0.18)  # a frame after the state: another episode's
    node._on_frame(_frame(0.0, 0))  # a restarted clock: the interval is unknown again
    assert "wrist" not in node._interval and not node.current(node._frames["wrist"], 0.02)


def test_lockstep_frame_wait_is_bounded() -> None:
    """A frame that never comes: after `frame_wait` the step goes on with the newest, counted."""
    policy = _CameraPolicy()
    run = _Spinning(policy, frame_wait=0.3)
    try:
        run.state(0.0)  # no frame at all: after the wait, the hold at k_min
        assert wait_for(lambda: len(run.targets) == 1, 3.0)
        assert run.targets[0].k_st == policy.k_min and run.node.standing == 1
        run.node._on_frame(_frame(0.0, 5))
        t0 = time.monotonic()
        run.state(0.02)  # its frame never comes: the one of 0.0, after the wait
        assert wait_for(lambda: len(run.targets) == 2, 3.0)
        assert time.monotonic() - t0 >= 0.25
        assert policy.seen == [5] and run.node.frame_timeouts == 2
        assert run.node.counters()["policy.frame_timeouts"] == 2
    finally:
        run.close()


def test_one_policy_process_serves_episode_after_episode() -> None:
    """An episode START (or a clock that went back: a reset backend) resets the pacing, the
    policy and the last target, so a new episode from t = 0 is answered at once."""
    from impact_hal.transport.messages import EpisodeEvent, EpisodeKind

    policy = _ResetCounting()
    run = _Spinning(policy)
    node = run.node
    try:
        for i in range(3):
            run.state(0.02 * i)
            assert wait_for(lambda i=i: len(run.targets) == i + 1, 3.0)
        assert policy.reset_calls == 1 and node.last_target is not None
        node._on_event(EpisodeEvent(EpisodeKind.START, 1, 0.05))
        run.state(0.05)  # the next episode (the clock goes on): paced from here, not from t = 0.06
        assert wait_for(lambda: len(run.targets) == 4, 3.0), node.counters()
        assert policy.reset_calls == 2 and node.resets == 2 and node.last_target is run.targets[-1]
        run.state(0.0)  # no START, but the clock went back (a reset backend): a new episode all the same
        assert wait_for(lambda: len(run.targets) == 5, 3.0), node.counters()
        run.state(0.02)
        assert wait_for(lambda: len(run.targets) == 6, 3.0)
        assert policy.reset_calls == 3 and [t.stamp for t in run.targets] == [0.0, 0.02, 0.04, 0.05, 0.0, 0.02]
    finally:
        run.close()
