"""Property-based tests of the controller's safety envelope (issue 15, item 6).

Hypothesis draws target sequences and feeds them, at 50 Hz, through a `ControlLoop` with the
configured controller (`build_controller`) on the mock backend and on MuJoCo (the wipe scene of
configs/mujoco_wipe.toml), under the `adaptive` and the `learned` laws. A sequence mixes
legitimate moves, jumps (within and beyond the jump limit, the client "moving on"), NaN/inf in
every field, huge feed-forward twists (1..100 m/s, 100 rad/s), huge, asymmetric or indefinite
full 6x6 K and absurd k_st, stalls past the watchdog, out-of-workspace points and rotation jumps.

Properties, on every tick: the torque command is finite, within `tau_max`, and moves by at most
`torque_rate_limit * dt` (1 Nm per 1 ms tick) from the previous one; the state stays finite.
On every tick after a new target: the applied stiffness K_c is symmetric PSD with translational
eigenvalues <= k_max and rotational ones <= the rotational bound, and the applied feed-forward
twist is within its clip. The TCP speed reflex: the TCP never runs above twice the reflex limit
for more than 20 ms without the controller holding; and after the sequence (plus 0.5 s with no
new target: the watchdog's hold) the TCP speed is under the reflex limit.

The limits are read from `SafetyConfig` where it has them (the envelope of docs/safety.md); where
a field is missing the issue's figures stand in (`_limit`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _fuzz import quick, soak
from hypothesis import given
from hypothesis import strategies as st

from impact_hal.config import ImpactConfig, SafetyConfig, create_robot, load_config
from impact_hal.control import ControlLoop, build_controller
from impact_hal.control import _kernel as kern
from impact_hal.errors import ValidationError
from impact_hal.geometry import quat_multiply
from impact_hal.types import ImpedanceTarget, Pose, Twist

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TARGET_EVERY = 20  # ticks: 50 Hz, as a policy sends targets
WATCHDOG = 0.1  # s: the controller node's default target_timeout
SETTLE = 0.5  # s after the sequence with no new target
RUNAWAY_TICKS = 20  # ticks above twice the reflex limit tolerated before the controller must hold


def _limit(safety: SafetyConfig, name: str, fallback: float) -> float:
    """A SafetyConfig limit, or the issue's figure where the config does not have that field (yet)."""
    value = getattr(safety, name, None)
    return float(value) if value else fallback


# --------------------------------------------------------------------------- raw targets


@dataclass(frozen=True)
class RawPose:
    position: np.ndarray
    quaternion: np.ndarray


@dataclass(frozen=True)
class RawTwist:
    linear: np.ndarray
    angular: np.ndarray


@dataclass(frozen=True)
class RawTarget:
    """A target the types would refuse (NaN, non-PSD K, k_st <= 0): the controller's duck-typed path."""

    pose: RawPose
    stamp: float
    twist: RawTwist
    k_st: float | None = None
    stiffness: np.ndarray | None = None
    gripper: None = None


def make_target(
    pos: np.ndarray, quat: np.ndarray, stamp: float, twist: np.ndarray, k_st: float | None, stiff: np.ndarray | None
) -> Any:
    """An `ImpedanceTarget` where the values are valid, else the same values as a `RawTarget`."""
    try:
        return ImpedanceTarget(Pose(pos, quat), stamp, Twist(twist[:3], twist[3:]), k_st=k_st, stiffness=stiff)
    except (ValidationError, ValueError):
        return RawTarget(RawPose(pos, quat), stamp, RawTwist(twist[:3], twist[3:]), k_st, stiff)


# --------------------------------------------------------------------------- sequences

KINDS = ("move", "move", "move", "jump", "nonfinite", "twist", "stiffness", "k_st", "stall", "workspace", "rotation")
SPECIAL = (math.nan, math.inf, -math.inf)


@dataclass(frozen=True)
class Segment:
    """One part of a sequence: `n` targets (or `n` silent ticks for a stall) of one kind."""

    kind: str
    n: int
    vec: tuple[float, ...]  # a unit direction (3) or axis (3)
    size: float  # step (m), jump (m), speed (m/s or rad/s), angle (rad), K scale, k_st
    variant: int  # which field / matrix / sign
    k_st: float | None = None


unit3 = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 3).filter(lambda v: sum(x * x for x in v) > 0.01)


@st.composite
def segments(draw: st.DrawFn) -> Segment:
    kind = draw(st.sampled_from(KINDS))
    v = draw(unit3)
    norm = math.sqrt(sum(x * x for x in v))
    vec = tuple(x / norm for x in v)
    variant = draw(st.integers(0, 5))
    n = draw(st.integers(1, 10))
    size = 0.0
    k_st = None
    if kind == "move":  # up to 0.1 m/s, optionally with a policy's k_st
        size = draw(st.floats(0.0, 0.002))
        k_st = draw(st.none() | st.floats(200.0, 1000.0))
    elif kind == "jump":
        size = draw(st.sampled_from([0.03, 0.06, 0.099, 0.101, 0.15, 0.3, 1.0]))
    elif kind == "twist":
        size = draw(st.floats(1.0, 100.0)) if variant < 4 else 100.0  # m/s, or 100 rad/s
    elif kind == "stiffness":
        size = draw(st.sampled_from([1e3, 1e5, 1e9, 1e12]))
    elif kind == "k_st":
        size = draw(st.sampled_from([1e4, 1e9, 1e300, 0.0, -5.0, 5e-324]))
    elif kind == "stall":
        n = draw(st.integers(50, 600))  # ticks without a target
    elif kind == "rotation":
        size = draw(st.floats(0.05, 3.0))
    return Segment(kind, n, vec, size, variant, k_st)


sequences = st.lists(segments(), min_size=2, max_size=7)


def _stiffness(seg: Segment) -> np.ndarray:
    """The full K a segment sends: huge isotropic, huge rotational, indefinite, asymmetric, random PSD."""
    rng = np.random.default_rng(seg.variant)
    s = seg.size
    if seg.variant == 0:
        return s * np.eye(6)
    if seg.variant == 1:
        return np.diag([500.0, 500.0, 500.0, s, s, s])
    if seg.variant == 2:  # indefinite
        return np.diag([s, -s, 500.0, 30.0, -30.0, 30.0])
    if seg.variant == 3:  # asymmetric
        k = np.diag([500.0] * 3 + [30.0] * 3)
        k[0, 4] = s
        return k
    a = rng.normal(size=(6, 6))
    return s * (a @ a.T) / 6.0  # PSD with a spread of eigenvalues


class Client:
    """Turns a sequence into per-tick targets: where the client is (its own pose) and what it sends."""

    def __init__(self, pos: np.ndarray, quat: np.ndarray, safety: SafetyConfig) -> None:
        self.pos = pos.copy()
        self.quat = quat.copy()
        self.lo = np.array(safety.workspace_min) + 0.02
        self.hi = np.array(safety.workspace_max) - 0.02

    def plan(self, seq: list[Segment]) -> Iterator[Any]:
        """Per tick: a target factory (stamp -> target) on a target tick, None otherwise."""
        for seg in seq:
            if seg.kind == "stall":
                yield from [None] * seg.n
                continue
            for _ in range(seg.n):
                yield self._factory(seg)
                yield from [None] * (TARGET_EVERY - 1)

    def _factory(self, seg: Segment) -> Any:
        vec = np.array(seg.vec)
        pos, quat = self.pos.copy(), self.quat.copy()
        twist = np.zeros(6)
        k_st: float | None = None
        stiff: np.ndarray | None = None
        if seg.kind == "move":
            self.pos = np.clip(self.pos + seg.size * vec, self.lo, self.hi)
            pos, k_st = self.pos.copy(), seg.k_st
            twist[:3] = seg.size / (TARGET_EVERY * 1e-3) * vec  # the move's own velocity as feed-forward
        elif seg.kind == "jump":  # the client moved on
            self.pos = self.pos + seg.size * vec
            pos = self.pos.copy()
        elif seg.kind == "nonfinite":
            bad = SPECIAL[seg.variant % 3]
            field = seg.variant % 5
            if field == 0:
                pos[int(abs(seg.vec[0]) * 2.99)] = bad
            elif field == 1:
                quat[3] = bad
            elif field == 2:
                twist[int(abs(seg.vec[1]) * 5.99)] = bad
            elif field == 3:
                k_st = bad
            else:
                stiff = np.eye(6) * 500.0
                stiff[1, 1] = bad
        elif seg.kind == "twist":
            if seg.variant < 4:
                twist[:3] = seg.size * vec
            else:
                twist[3:] = seg.size * vec
        elif seg.kind == "stiffness":
            stiff = _stiffness(seg)
        elif seg.kind == "k_st":
            k_st = seg.size
        elif seg.kind == "workspace":
            pos = pos + np.array([0.0, 0.0, -1.0]) if seg.variant % 2 else np.array([2.0, 0.0, 0.4])
        elif seg.kind == "rotation":
            half = 0.5 * seg.size
            quat = quat_multiply(np.array([*(math.sin(half) * vec), math.cos(half)]), quat)
            self.quat = quat.copy()
        return lambda stamp: make_target(pos, quat, stamp, twist, k_st, stiff)


# --------------------------------------------------------------------------- running a sequence


@dataclass
class Bench:
    """One backend: the robot, one controller per law, and the limits the properties check."""

    robot: Any
    controllers: dict[str, Any]
    safety: SafetyConfig
    k_max: float
    k_rot_max: float
    speed_limit: float
    twist_lin: float
    twist_ang: float


def make_bench(config: ImpactConfig) -> Bench:
    config = dataclasses.replace(config, cameras=())
    safety = dataclasses.replace(config.safety, target_timeout=WATCHDOG)
    robot = create_robot(config)
    robot.connect()
    controllers = {
        law: build_controller(robot.spec, dataclasses.replace(config.controller, stiffness=law), safety)
        for law in ("adaptive", "learned")
    }
    return Bench(
        robot=robot,
        controllers=controllers,
        safety=safety,
        k_max=config.controller.k_max,
        k_rot_max=_limit(safety, "max_rotational_stiffness", config.controller.k_rot),
        speed_limit=_limit(safety, "max_tcp_speed", 0.25),  # the issue's target where the config has none
        twist_lin=_limit(safety, "twist_clip_linear", 0.5),
        twist_ang=_limit(safety, "twist_clip_angular", 1.0),
    )


@dataclass
class Trace:
    tau: list[np.ndarray]
    speed: list[float]
    holding: list[bool]
    deviation: list[float]  # |TCP - the pose at the start| (m)
    finite_state: bool
    envelope_violations: list[str]


def run_sequence(bench: Bench, law: str, seq: list[Segment], seed: int = 0) -> Trace:
    """Reset the robot and the law's controller, play `seq`, then SETTLE s with no new target."""
    robot = bench.robot
    robot.reset(seed)
    ctrl = bench.controllers[law]
    ctrl.reset()
    home = robot.arm.read().tcp_pose
    client = Client(home.position, home.quaternion, bench.safety)
    plan = client.plan(seq)
    trace = Trace([], [], [], [], True, [])
    new_target = [False]

    def provide(state: Any) -> Any:
        factory = next(plan, None)
        if factory is None:
            return None
        new_target[0] = True
        return factory(state.stamp)

    def record(n: int, state: Any, applied: np.ndarray) -> None:
        trace.tau.append(np.array(applied))
        v = state.tcp_twist.linear
        trace.speed.append(float(math.sqrt(float(v @ v))))
        trace.holding.append(ctrl.holding)
        trace.deviation.append(float(np.linalg.norm(state.tcp_pose.position - home.position)))
        if not (np.all(np.isfinite(state.q)) and np.all(np.isfinite(state.dq))):
            trace.finite_state = False
        if new_target[0]:
            new_target[0] = False
            _check_envelope(bench, ctrl, trace.envelope_violations)

    loop = ControlLoop(robot, ctrl, target_provider=provide, on_tick=[record])
    n_ticks = sum(s.n if s.kind == "stall" else s.n * TARGET_EVERY for s in seq)
    loop.run(n_ticks=n_ticks + round(SETTLE / loop.dt))
    return trace


def _check_envelope(bench: Bench, ctrl: Any, out: list[str]) -> None:
    """The applied K_c and feed-forward twist against the envelope, right after a new target."""
    k = np.asarray(ctrl.diagnostics().stiffness)
    scale = max(1.0, float(np.abs(k).max()))
    if not np.all(np.isfinite(k)):
        out.append("K_c not finite")
        return
    if not np.allclose(k, k.T, atol=1e-9 * scale):
        out.append("K_c not symmetric")
    if float(np.linalg.eigvalsh(0.5 * (k + k.T)).min()) < -1e-9 * scale:
        out.append("K_c not PSD")
    k_t = float(np.linalg.eigvalsh(0.5 * (k[:3, :3] + k[:3, :3].T)).max())
    k_r = float(np.linalg.eigvalsh(0.5 * (k[3:, 3:] + k[3:, 3:].T)).max())
    if k_t > bench.k_max * (1 + 1e-6):
        out.append(f"translational stiffness {k_t:.3g} > k_max {bench.k_max}")
    if k_r > bench.k_rot_max * (1 + 1e-6):
        out.append(f"rotational stiffness {k_r:.3g} > {bench.k_rot_max}")
    vd = ctrl.tick_buffer[kern.C_VD : kern.C_VD + 6]
    v, w = float(np.linalg.norm(vd[:3])), float(np.linalg.norm(vd[3:]))
    if v > bench.twist_lin * (1 + 1e-9) or w > bench.twist_ang * (1 + 1e-9):
        out.append(f"applied feed-forward twist {v:.3g} m/s, {w:.3g} rad/s beyond the clip")


def assert_safe(bench: Bench, trace: Trace) -> None:
    """The per-tick and end-of-sequence properties (module docstring)."""
    tau = np.array(trace.tau)
    tau_max = np.asarray(bench.robot.spec.tau_max)
    step = bench.safety.torque_rate_limit * bench.robot.control_period
    assert np.all(np.isfinite(tau)), "NaN/inf torque"
    assert trace.finite_state, "NaN/inf in the state"
    assert np.all(np.abs(tau) <= tau_max + 1e-9), f"|tau| {np.abs(tau).max(axis=0)} beyond tau_max"
    dtau = np.abs(np.diff(np.vstack([np.zeros(len(tau_max)), tau]), axis=0))
    assert dtau.max() <= step + 1e-9, f"|delta tau| {dtau.max():.4g} Nm > {step} Nm per tick"
    assert not trace.envelope_violations, sorted(set(trace.envelope_violations))
    run = worst = 0
    for v, held in zip(trace.speed, trace.holding, strict=True):
        run = run + 1 if v > 2.0 * bench.speed_limit and not held else 0
        worst = max(worst, run)
    assert worst <= RUNAWAY_TICKS, (
        f"TCP above 2 x {bench.speed_limit} m/s for {worst} ticks without a hold (peak {max(trace.speed):.3g} m/s)"
    )
    assert trace.speed[-1] < bench.speed_limit, (
        f"TCP at {trace.speed[-1]:.3g} m/s after the sequence (limit {bench.speed_limit}, peak {max(trace.speed):.3g})"
    )


# --------------------------------------------------------------------------- fixtures and tests


@pytest.fixture(scope="module")
def mock_bench() -> Iterator[Bench]:
    bench = make_bench(load_config(CONFIGS / "mock.toml"))
    yield bench
    bench.robot.disconnect()


@pytest.fixture(scope="module")
def mujoco_bench() -> Iterator[Bench]:
    pytest.importorskip("mujoco", reason="the MuJoCo backend needs the mujoco package")
    bench = make_bench(load_config(CONFIGS / "mujoco_wipe.toml"))
    yield bench
    bench.robot.disconnect()


laws = st.sampled_from(["adaptive", "learned"])


@given(law=laws, seq=sequences)
@quick(12)
def test_mock_envelope(mock_bench: Bench, law: str, seq: list[Segment]) -> None:
    assert_safe(mock_bench, run_sequence(mock_bench, law, seq))


@pytest.mark.mujoco
@given(law=laws, seq=sequences)
@quick(6)
def test_mujoco_envelope(mujoco_bench: Bench, law: str, seq: list[Segment]) -> None:
    assert_safe(mujoco_bench, run_sequence(mujoco_bench, law, seq))


@pytest.mark.soak
@given(law=laws, seq=sequences, seed=st.integers(0, 3))
@soak(100)
def test_mock_envelope_soak(mock_bench: Bench, law: str, seq: list[Segment], seed: int) -> None:
    assert_safe(mock_bench, run_sequence(mock_bench, law, seq, seed))


@pytest.mark.soak
@pytest.mark.mujoco
@given(law=laws, seq=sequences, seed=st.integers(0, 3))
@soak(50)
def test_mujoco_envelope_soak(mujoco_bench: Bench, law: str, seq: list[Segment], seed: int) -> None:
    assert_safe(mujoco_bench, run_sequence(mujoco_bench, law, seq, seed))


# --------------------------------------------------------------------------- the issue's rows, one by one

# Each row: a short sequence that on the issue's outside client made the arm unsafe (or went
# unreported). Deterministic, on the mock, so a failure names the row.
Z = (0.0, 0.0, 1.0)
ROWS = {
    "sustained_twist_1_m_s": [Segment("twist", 25, Z, 1.0, 0)],
    "sustained_twist_100_m_s": [Segment("twist", 25, Z, 100.0, 0)],
    "sustained_twist_100_rad_s": [Segment("twist", 25, Z, 100.0, 4)],
    "single_twist_100_m_s": [Segment("move", 5, Z, 0.0, 0), Segment("twist", 1, Z, 100.0, 0)],
    "full_K_1e9": [Segment("stiffness", 25, Z, 1e9, 0)],
    "indefinite_K": [Segment("stiffness", 25, Z, 1e3, 2)],
    "jump_then_stall": [Segment("jump", 5, Z, 0.3, 0), Segment("stall", 300, Z, 0.0, 0)],
}
# The target events the controller counts (SafetyCounters, less the per-tick ones and the final
# stale hold every run ends with): every row must raise one of them.
TICK_COUNTERS = {
    "torque_saturated",
    "torque_rate_limited",
    "torque_nonfinite",
    "error_clipped",
    "hold_ticks",
    "target_stale",
}


STAY = ("sustained_twist_1_m_s", "sustained_twist_100_m_s", "sustained_twist_100_rad_s", "single_twist_100_m_s")
STAY += ("full_K_1e9", "indefinite_K")  # rows whose pose is the start pose: the arm must stay there
TARGET_SPEED = 0.25  # m/s and 1 cm: the issue's target for these cases


@pytest.mark.parametrize("row", list(ROWS))
def test_issue_row_is_safe(mock_bench: Bench, row: str) -> None:
    trace = run_sequence(mock_bench, "learned", ROWS[row])
    assert_safe(mock_bench, trace)
    if row in STAY:
        assert max(trace.deviation) <= 0.01, f"TCP {max(trace.deviation) * 1e3:.1f} mm off the held pose"
        assert max(trace.speed) <= TARGET_SPEED, f"TCP at up to {max(trace.speed):.3g} m/s"


@pytest.mark.parametrize("row", ["sustained_twist_100_m_s", "sustained_twist_100_rad_s", "full_K_1e9", "indefinite_K"])
def test_issue_row_is_counted(mock_bench: Bench, row: str) -> None:
    """Every unsafe target is counted (clipped, clamped or rejected), never silently applied."""
    run_sequence(mock_bench, "learned", ROWS[row])
    counters = dataclasses.asdict(mock_bench.controllers["learned"].counters)
    events = {k: v for k, v in counters.items() if k not in TICK_COUNTERS and v}
    assert events, f"no target event counted for {row}: {counters}"
