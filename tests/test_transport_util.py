"""Helpers shared by the transport tests (message equality, hypothesis strategies) and their own tests."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np
from hypothesis import strategies as st

from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    ControllerDiagnostics,
    EpisodeEvent,
    EpisodeKind,
    Fault,
    Health,
    RobotObservation,
    Status,
    TaskState,
)
from impact_hal.types import (
    ArmState,
    CameraFrame,
    GripperCommand,
    GripperState,
    ImpedanceTarget,
    Pose,
    TeleopSample,
    Twist,
    Wrench,
)


def same(a: Any, b: Any) -> bool:
    """Exact structural equality of messages (types, bit-equal arrays, fields)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b) and not a.flags.writeable
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, enum.Enum):
        return a is b
    return bool(a == b)


def sample_arm(dof: int = 7, stamp: float = 1.25) -> ArmState:
    q = np.linspace(-1.0, 1.0, dof)
    return ArmState(
        q, q * 0.1, q * 2.0, Pose([0.4, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0]), Twist([0.1, 0, 0], [0, 0, 0.2]), stamp
    )


def sample_observation() -> RobotObservation:
    arm = sample_arm()
    return RobotObservation(
        arm, Wrench([1.0, 2.0, 3.0], [0.1, 0.2, 0.3], 1.25), GripperState(0.04, 0.0, 5.0, True, 1.25)
    )


def sample_target(k_st: float | None = 600.0) -> ImpedanceTarget:
    return ImpedanceTarget(Pose([0.45, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0]), 2.5, gripper=GripperCommand(0.02), k_st=k_st)


# ------------------------------------------------------------------ strategies

floats = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False, width=64)
nonneg = st.floats(min_value=0.0, max_value=1e3, allow_nan=False, width=64)
stamps = st.floats(min_value=0.0, max_value=1e9, allow_nan=False, width=64)


def vec(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(floats, min_size=n, max_size=n).map(np.array)


@st.composite
def quats(draw: st.DrawFn) -> np.ndarray:
    v = np.array(draw(st.lists(st.floats(-1.0, 1.0, width=64), min_size=4, max_size=4)))
    n = float(np.linalg.norm(v))
    if n < 1e-3:
        v, n = np.array([0.0, 0.0, 0.0, 1.0]), 1.0
    return v / n


poses = st.builds(Pose, vec(3), quats())
twists = st.builds(Twist, vec(3), vec(3))
wrenches = st.builds(Wrench, vec(3), vec(3), stamps)
gripper_states = st.builds(GripperState, nonneg, floats, floats, st.booleans(), stamps)
gripper_commands = st.builds(GripperCommand, nonneg, nonneg, nonneg)


@st.composite
def arm_states(draw: st.DrawFn) -> ArmState:
    n = draw(st.integers(1, 9))
    return ArmState(draw(vec(n)), draw(vec(n)), draw(vec(n)), draw(poses), draw(twists), draw(stamps))


@st.composite
def camera_frames(draw: st.DrawFn) -> CameraFrame:
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    px = np.frombuffer(draw(st.binary(min_size=h * w * 3, max_size=h * w * 3)), dtype=np.uint8).reshape(h, w, 3)
    name = draw(st.sampled_from(["wrist", "back", "cam_0", "Ö-cam"]))
    return CameraFrame(name, px, draw(vec(9)).reshape(3, 3), draw(vec(16)).reshape(4, 4), draw(stamps))


teleop_samples = st.builds(
    TeleopSample, poses, st.booleans(), st.floats(0.0, 1.0), stamps, retain=st.booleans(), discard=st.booleans()
)


@st.composite
def targets(draw: st.DrawFn) -> ImpedanceTarget:
    gripper = draw(st.none() | gripper_commands)
    mode = draw(st.sampled_from(["none", "k_st", "matrix"]))
    k_st = draw(st.floats(1.0, 5000.0)) if mode == "k_st" else None
    stiffness = None
    if mode == "matrix":
        a = np.array(draw(st.lists(st.floats(-30.0, 30.0), min_size=36, max_size=36))).reshape(6, 6)
        s = a @ a.T
        stiffness = (s + s.T) / 2.0
    return ImpedanceTarget(draw(poses), draw(stamps), draw(twists), gripper=gripper, k_st=k_st, stiffness=stiffness)


observations = st.builds(RobotObservation, arm_states(), wrenches, st.none() | gripper_states)


@st.composite
def diagnostics(draw: st.DrawFn) -> ControllerDiagnostics:
    return ControllerDiagnostics(
        draw(stamps),
        draw(nonneg),
        draw(vec(36)).reshape(6, 6),
        draw(vec(6)),
        draw(vec(6)),
        target_age=draw(st.just(float("inf")) | nonneg),
        faults=Fault(draw(st.integers(0, 255))),
        holding=draw(st.booleans()),
    )


names = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,20}", fullmatch=True)
healths = st.builds(
    Health,
    names,
    st.sampled_from(list(Status)),
    nonneg,
    stamps,
    st.dictionaries(st.text(min_size=1, max_size=30), st.integers(0, 2**64 - 1), max_size=6),
    st.text(max_size=50),
)
episodes = st.builds(
    EpisodeEvent, st.sampled_from(list(EpisodeKind)), st.integers(0, 2**32 - 1), stamps, st.text(max_size=40)
)

claims = st.builds(CommandClaim, st.sampled_from(list(CommandKind)), stamps, st.one_of(st.just(""), names))


@st.composite
def task_states(draw: st.DrawFn) -> TaskState:
    ink = draw(st.booleans())
    plug = draw(st.booleans())
    return TaskState(
        draw(stamps),
        draw(st.text(max_size=20)),
        draw(st.booleans()),
        draw(st.floats(0.0, 1.0)) if ink else None,
        tuple(draw(st.lists(st.booleans(), max_size=40))) if ink else (),
        draw(nonneg) if plug else None,
        draw(st.booleans()) if plug else False,
    )


any_message = st.one_of(
    poses,
    twists,
    wrenches,
    arm_states(),
    gripper_states,
    gripper_commands,
    camera_frames(),
    teleop_samples,
    targets(),
    observations,
    diagnostics(),
    healths,
    episodes,
    claims,
    task_states(),
)


# ------------------------------------------------------------------ tests of the helpers


def test_same_detects_differences() -> None:
    a = sample_arm()
    assert same(a, sample_arm())
    assert not same(a, sample_arm(stamp=2.0))
    assert not same(a, sample_arm(dof=6))
    assert not same(sample_target(), sample_target(k_st=None))
    assert not same(a, sample_observation())
