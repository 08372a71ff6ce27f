"""Safety: torque saturation and rate limit, error clipping, target sanity and the k_min hold.

Pure numpy: synthetic ArmStates from Pinocchio FK, and the Pinocchio plant for a closed loop.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_control_plant import Plant, synthetic_state

from impact_hal import geometry
from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import _kernel as kern
from impact_hal.control import build_controller
from impact_hal.control.safety import (
    Counters,
    Rejection,
    SafetyCounters,
    TargetGuard,
    TorqueLimiter,
    clip_error,
    count_torque_flags,
)
from impact_hal.control.stiffness import FixedStiffness
from impact_hal.model import PANDA_TAU_MAX, default_model, panda_spec
from impact_hal.types import ImpedanceTarget, Pose, Wrench

DT = 1e-3
SPEC = panda_spec()
MODEL = default_model()
HOME = MODEL.fk(SPEC.q_home)


def target(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, quat: np.ndarray | None = None, **kw) -> ImpedanceTarget:
    q = HOME.quaternion if quat is None else quat
    return ImpedanceTarget(Pose(HOME.position + np.array([dx, dy, dz]), q), 0.0, **kw)


def home_state(t: float = 0.0):
    return synthetic_state(MODEL, SPEC.q_home, np.zeros(7), t)


def quat_angle(a, b) -> float:
    """Rotation angle (rad) between two unit (x, y, z, w) quaternions."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(a, b)))))


def nan_target() -> ImpedanceTarget:
    """A validated target with a NaN forced in afterwards (as from a bad decoder)."""
    t = target(0.01)
    pos = np.array(t.pose.position)
    pos[1] = math.nan
    object.__setattr__(t.pose, "position", pos)
    return t


# ----------------------------------------------------------------- units


def test_limiter_rate_limits_then_saturates():
    lim = TorqueLimiter(PANDA_TAU_MAX, 1000.0)
    c = Counters()
    out = lim.apply([5.0, -5.0, 0.5, 0.0, 0.0, 0.0, 0.0], DT, c)
    assert out == pytest.approx([1.0, -1.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    assert c.torque_rate_limited == 1 and c.torque_saturated == 0
    lim.reset([87.0, 0, 0, 0, 12.0, 0, 0])
    out = lim.apply([200.0, 0, 0, 0, 12.5, 0, 0], DT, c)
    assert out[0] == 87.0 and out[4] == 12.0
    assert c.torque_saturated == 1


def _limit_reference(tau, offset, prev, tau_max, step):
    """TorqueLimiter.apply written out plainly: add, rate limit around prev, then saturate."""
    out, rate, sat = [], False, False
    for a, b, p, m in zip(tau, offset, prev, tau_max, strict=True):
        x = a + b
        if abs(x - p) > step:
            x, rate = p + math.copysign(step, x - p), True
        if abs(x) > m:
            x, sat = math.copysign(m, x), True
        out.append(x)
    return out, rate, sat


def test_limiter_matches_a_plain_reference_on_random_commands():
    rng = np.random.default_rng(3)
    lim = TorqueLimiter(PANDA_TAU_MAX, 1000.0)
    c = Counters()
    step = 1000.0 * DT
    prev = [0.0] * 7
    n_rate = n_sat = 0
    for i in range(3000):
        scale = (0.2, 2.0, 200.0)[i % 3]  # within limits, rate limited, saturated
        tau = (np.array(prev) + rng.normal(0.0, scale, 7)).tolist()
        offset = rng.normal(0.0, 0.1, 7).tolist()
        expected, rate, sat = _limit_reference(tau, offset, prev, PANDA_TAU_MAX, step)
        out = lim.apply(tau, DT, c, offset)
        assert out == pytest.approx(expected, abs=1e-12)
        assert out is not tau and out is not offset
        n_rate += rate
        n_sat += sat
        prev = expected
    assert c.torque_rate_limited == n_rate > 0 and c.torque_saturated == n_sat > 0
    with pytest.raises(ValueError, match="expected 7"):
        lim.apply([0.0] * 6, DT, c)
    with pytest.raises(ValueError, match="expected 7"):
        lim.apply([0.0] * 7, DT, c, [0.0] * 6)


def test_limiter_never_outputs_nonfinite():
    lim = TorqueLimiter(PANDA_TAU_MAX, 1000.0)
    c = Counters()
    lim.reset([3.0, -0.5, 0, 0, 0, 0, 0])
    out = lim.apply([math.nan] + [0.0] * 6, DT, c)
    assert out == pytest.approx([2.0, 0.0, 0, 0, 0, 0, 0])  # ramps toward zero at the rate limit
    assert lim.nonfinite and c.torque_nonfinite == 1
    out = lim.apply([math.inf] * 7, DT, c)
    assert all(math.isfinite(v) for v in out)


def test_clip_error_by_norm_and_by_axis():
    e = [0.3, 0.4, 0.0, 0.0, 0.0, 0.9]
    assert clip_error(e, 0.1, 0.5, "norm")
    assert e == pytest.approx([0.06, 0.08, 0.0, 0.0, 0.0, 0.5])
    e = [0.3, -0.04, 0.0, -0.9, 0.0, 0.1]
    assert clip_error(e, 0.1, 0.5, "axis")
    assert e == pytest.approx([0.1, -0.04, 0.0, -0.5, 0.0, 0.1])
    e = [0.01, 0.0, 0.0, 0.1, 0.0, 0.0]
    assert not clip_error(e, 0.1, 0.5, "norm")


def test_target_guard_reasons():
    g = TargetGuard(SafetyConfig())
    p, q = HOME.position.tolist(), HOME.quaternion.tolist()
    z6 = [0.0] * 6
    assert g.check(p, q, z6, p, q) is Rejection.NONE
    assert g.check([p[0], math.nan, p[2]], q, z6, p, q) is Rejection.NONFINITE
    assert g.check(p, q, [0.0] * 5 + [math.inf], p, q) is Rejection.NONFINITE
    assert g.check(p, q, z6, p, q, k_st=math.nan) is Rejection.NONFINITE
    assert g.check(p, [0.0, 0.0, 0.0, 2.0], z6, p, q) is Rejection.INVALID
    assert g.check([p[0] + 0.11, p[1], p[2]], q, z6, p, q) is Rejection.JUMP
    rot = Pose(HOME.position, HOME.quaternion).rotation() @ np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(0.6), -math.sin(0.6)], [0.0, math.sin(0.6), math.cos(0.6)]]
    )
    q_rot = Pose.from_rotation(HOME.position, rot).quaternion.tolist()
    assert quat_angle(q_rot, q) == pytest.approx(0.6)
    assert g.check(p, q_rot, z6, p, q) is Rejection.JUMP
    assert g.check([p[0], p[1], 1.0], q, z6, [p[0], p[1], 0.95], q) is Rejection.WORKSPACE


# ---------------------------------------------------------- controller holds


def controller(**kw):
    return build_controller(SPEC, ControllerConfig(**kw))


def assert_safe(tau: np.ndarray, prev: np.ndarray) -> None:
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= PANDA_TAU_MAX + 1e-12)
    assert np.all(np.abs(tau - prev) <= 1000.0 * DT + 1e-9)


def assert_holding_at_k_min(ctl, pos) -> None:
    assert ctl.holding
    d = ctl.diagnostics()
    assert d.law == "hold"
    np.testing.assert_allclose(d.stiffness, np.diag([200.0] * 3 + [30.0] * 3))
    np.testing.assert_allclose(ctl.desired_position, pos, atol=1e-12)


def test_nan_target_holds_the_current_pose_at_k_min():
    ctl = controller()
    tau = ctl.compute(home_state(), nan_target(), Wrench(), DT)
    assert_safe(tau, np.zeros(7))
    assert_holding_at_k_min(ctl, HOME.position)
    assert ctl.counters.target_nonfinite == 1
    assert ctl.diagnostics().rejection == "NONFINITE"


def test_raw_array_target_with_nan_is_caught():
    ctl = controller()
    ok = target(0.01)
    ctl.compute(home_state(), ok, Wrench(), DT)
    raw = SimpleNamespace(
        pose=SimpleNamespace(position=[0.4, float("nan"), 0.4], quaternion=[0.0, 0.0, 0.0, 1.0]), twist=None, stamp=0.0
    )
    tau = ctl.compute(home_state(), raw, Wrench(), DT)
    assert_safe(tau, tau)
    assert_holding_at_k_min(ctl, ok.pose.position)
    junk = SimpleNamespace(pose=SimpleNamespace(position=[0.4, 0.0], quaternion=[0.0, 0.0, 0.0, 1.0]))
    ctl.compute(home_state(), junk, Wrench(), DT)
    assert ctl.counters.target_invalid == 1


def test_jump_holds_the_last_accepted_target():
    ctl = controller()
    first = target(0.02)
    ctl.compute(home_state(), first, Wrench(), DT)
    assert not ctl.holding
    ctl.compute(home_state(), target(0.02 + 0.15), Wrench(), DT)
    assert_holding_at_k_min(ctl, first.pose.position)
    assert ctl.counters.target_jump == 1
    # a sane target close to the last safe one resumes normal operation, law from its start
    ctl.compute(home_state(), target(0.03), Wrench(), DT)
    assert not ctl.holding and ctl.diagnostics().law == "adaptive" and ctl.k_st == 200.0


def test_first_target_far_from_the_arm_is_a_jump():
    ctl = controller()
    ctl.compute(home_state(), target(0.3), Wrench(), DT)
    assert_holding_at_k_min(ctl, HOME.position)


def test_outside_workspace_holds():
    ctl = controller()
    ctl.compute(home_state(), target(0.0, 0.0, 0.05), Wrench(), DT)
    ws = SafetyConfig().workspace_max
    outside = ImpedanceTarget(Pose(np.array([ws[0] + 0.01, 0.0, HOME.position[2]]), HOME.quaternion), 0.0)
    ctl2 = build_controller(SPEC, ControllerConfig(), SafetyConfig(max_target_jump=10.0))
    ctl2.compute(home_state(), outside, Wrench(), DT)
    assert_holding_at_k_min(ctl2, HOME.position)
    assert ctl2.counters.target_workspace == 1


def test_stale_target_holds_when_a_timeout_is_set():
    from impact_hal.control.impedance import CartesianImpedanceController

    cfg = ControllerConfig()
    from impact_hal.control.stiffness import make_stiffness

    ctl = CartesianImpedanceController(MODEL, SPEC, make_stiffness(cfg), cfg, target_timeout=0.05)
    t = target(0.01)
    ctl.compute(home_state(0.0), t, Wrench(), DT)
    ctl.compute(home_state(0.04), t, Wrench(), DT)
    assert not ctl.holding
    ctl.compute(home_state(0.06), t, Wrench(), DT)
    assert ctl.holding and ctl.counters.target_stale == 1


class _NanLaw(FixedStiffness):
    name = "broken"

    def __init__(self) -> None:
        super().__init__((200.0,) * 3 + (30.0,) * 3)
        self.k_perp = math.nan


def test_nonfinite_torque_is_never_output():
    from impact_hal.control.impedance import CartesianImpedanceController

    ctl = CartesianImpedanceController(MODEL, SPEC, _NanLaw())
    tau = ctl.compute(home_state(), target(0.01), Wrench(), DT)
    assert_safe(tau, np.zeros(7))
    assert ctl.counters.torque_nonfinite == 1
    assert ctl.holding  # and the hold law takes over
    tau2 = ctl.compute(home_state(), target(0.01), Wrench(), DT)
    assert_safe(tau2, tau)


def test_step_target_respects_torque_and_rate_limits_on_synthetic_states():
    ctl = controller(stiffness="high")
    rng = np.random.default_rng(7)
    q = SPEC.q_home.copy()
    prev = np.zeros(7)
    step = target(0.07, -0.04, -0.04)  # a 9 cm step, just inside the jump limit
    for i in range(400):
        q = q + rng.normal(0.0, 0.01, 7)
        dq = rng.normal(0.0, 1.0, 7)
        tau = ctl.compute(synthetic_state(MODEL, q, dq, i * DT), step, Wrench(), DT).copy()
        assert_safe(tau, prev)
        prev = tau
    c = ctl.counters
    assert c.torque_rate_limited > 0 and c.torque_saturated > 0
    assert c.targets_rejected == 0 and not ctl.holding


def test_step_target_closed_loop_respects_limits():
    ctl = controller(stiffness="high")
    plant = Plant(SPEC.q_home)
    prev = np.zeros(7)
    step = target(0.08, 0.03, -0.04)
    for _ in range(600):
        tau = ctl.compute(plant.state(), step, Wrench(), DT).copy()
        assert_safe(tau, prev)
        prev = tau
        plant.step(tau)
    assert ctl.counters.torque_rate_limited > 0


def test_error_clipping_limits_the_spring_force():
    ctl = build_controller(SPEC, ControllerConfig(stiffness="high"), SafetyConfig(max_position_error=0.02))
    ctl.compute(home_state(), target(0.05), Wrench(), DT)
    d = ctl.diagnostics()
    assert ctl.counters.error_clipped == 1
    assert np.linalg.norm(d.error[:3]) == pytest.approx(0.02)
    assert d.x_err == pytest.approx(0.05)  # the stiffness law sees the true error
    np.testing.assert_allclose(d.wrench[:3], 1000.0 * d.error[:3], atol=1e-9)


@dataclasses.dataclass(frozen=True)
class _SafetyWithProposedFields(SafetyConfig):
    error_clip: str = "axis"
    target_timeout: float = 0.05


@dataclasses.dataclass(frozen=True)
class _ControllerWithProposedFields(ControllerConfig):
    force_filter_hz: float = 25.0
    singular_damping: float = 1e-5


def test_build_controller_picks_up_the_proposed_config_fields():
    ctl = build_controller(SPEC, _ControllerWithProposedFields(), _SafetyWithProposedFields())
    assert ctl.error_clip == "axis" and ctl.target_timeout == 0.05 and ctl.singular_damping == 1e-5
    assert ctl.law.force_filter_hz == 25.0
    plain = build_controller(SPEC)
    assert plain.error_clip == "norm" and plain.target_timeout is None and plain.law.force_filter_hz is None


# ------------------------------------------------- every guard, axis, face and reason

# Binary-exact numbers, so a limit is hit exactly: 0.125 m jump limit, a box of [-1, 1] x [-2, 2] x [0, 3].
EXACT = SafetyConfig(max_target_jump=0.125, workspace_min=(-1.0, -2.0, 0.0), workspace_max=(1.0, 2.0, 3.0))
CENTER = [0.25, 0.5, 1.5]
UNIT_Q = [0.0, 0.0, 0.0, 1.0]
Z6 = [0.0] * 6
REF_Q = (np.array([0.3, -0.5, 0.4, 0.7]) / np.linalg.norm([0.3, -0.5, 0.4, 0.7])).tolist()  # all four terms count


def _rotated(q: list[float], axis: int, angle: float) -> list[float]:
    """`q` followed by a rotation of `angle` about body axis `axis` (x, y, z, w quaternions)."""
    r = np.zeros(4)
    r[axis], r[3] = math.sin(0.5 * angle), math.cos(0.5 * angle)
    return geometry.quat_multiply(np.array(q), r).tolist()


def test_rejection_reasons_are_distinct():
    """An alias (two names, one value) would make a rejection indistinguishable from NONE."""
    assert len(Rejection) == len(Rejection.__members__) == 11
    assert len({int(r) for r in Rejection}) == 11 and int(Rejection.NONE) == 0
    assert all(r is not Rejection.NONE for r in Rejection if r.name != "NONE")


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_workspace_every_axis_and_both_faces(axis):
    g = TargetGuard(EXACT)
    for face, bound in (("min", EXACT.workspace_min[axis]), ("max", EXACT.workspace_max[axis])):
        out = 1e-6 if face == "max" else -1e-6
        for value, expected in ((bound, Rejection.NONE), (bound + out, Rejection.WORKSPACE)):
            p = list(CENTER)
            p[axis] = value
            assert g.check(p, UNIT_Q, Z6, p, UNIT_Q) is expected, (face, axis, value)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_jump_every_axis_both_directions(axis, sign):
    g = TargetGuard(EXACT)
    for d, expected in ((0.125, Rejection.NONE), (0.125 + 1e-9, Rejection.JUMP), (0.5, Rejection.JUMP)):
        p = list(CENTER)
        p[axis] += sign * d
        assert g.check(p, UNIT_Q, Z6, CENTER, UNIT_Q) is expected, (axis, sign, d)


def test_jump_is_the_euclidean_distance():
    g = TargetGuard(EXACT)
    for dx, dy, dz in ((0.1, 0.1, 0.0), (0.0, -0.1, 0.1), (0.08, -0.08, 0.08)):  # each < 0.125, norm > 0.125
        p = [CENTER[0] + dx, CENTER[1] + dy, CENTER[2] + dz]
        assert g.check(p, UNIT_Q, Z6, CENTER, UNIT_Q) is Rejection.JUMP
    p = [CENTER[0] + 0.07, CENTER[1] - 0.07, CENTER[2] + 0.07]  # norm 0.121
    assert g.check(p, UNIT_Q, Z6, CENTER, UNIT_Q) is Rejection.NONE


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rotation_jump_every_axis_both_directions(axis, sign):
    g = TargetGuard(EXACT)  # max_target_rotation_jump 0.5 rad
    for angle, expected in ((0.49, Rejection.NONE), (0.51, Rejection.JUMP), (2.5, Rejection.JUMP)):
        q = _rotated(REF_Q, axis, sign * angle)
        assert quat_angle(q, REF_Q) == pytest.approx(angle)
        assert g.check(CENTER, q, Z6, CENTER, REF_Q) is expected, (axis, sign, angle)
        neg = [-v for v in q]  # the same rotation
        assert g.check(CENTER, neg, Z6, CENTER, REF_Q) is expected


def test_rotation_jump_of_a_slightly_non_unit_quaternion():
    """Within the norm tolerance the angle is that of the normalised quaternion."""
    g = TargetGuard(EXACT)
    for scale in (1.0 - 0.9e-3, 1.0 + 0.9e-3):
        for angle, expected in ((0.495, Rejection.NONE), (0.505, Rejection.JUMP)):
            q = [scale * v for v in _rotated(REF_Q, 1, angle)]
            assert g.check(CENTER, q, Z6, CENTER, REF_Q) is expected, (scale, angle)


@pytest.mark.parametrize(
    ("quat", "expected"),
    [
        ([0.0, 0.0, 0.0, 2.0], Rejection.INVALID),  # long
        ([0.0, 0.0, 0.0, 0.5], Rejection.INVALID),  # short
        ([0.0, 0.0, 0.0, 0.0], Rejection.INVALID),  # zero
        ([0.0, 0.0, 0.0, 1.0 + 1.1e-3], Rejection.INVALID),
        ([0.0, 0.0, 0.0, 1.0 - 1.1e-3], Rejection.INVALID),
        ([0.0, 0.0, 0.0, 1.0 + 0.9e-3], Rejection.NONE),
        ([0.0, 0.0, 0.0, 1.0 - 0.9e-3], Rejection.NONE),
        ([0.0, 0.0, 0.0, -1.0], Rejection.NONE),
        ([0.0, 0.0, math.nan, 1.0], Rejection.NONFINITE),
        ([0.0, 0.0, 0.0, math.inf], Rejection.NONFINITE),
        ([0.0, 0.0, 0.0], Rejection.INVALID),  # shape
    ],
)
def test_quaternion_norm(quat, expected):
    g = TargetGuard(EXACT)
    assert g.check(CENTER, quat, Z6, CENTER, UNIT_Q) is expected


@pytest.mark.parametrize(
    ("k_st", "expected"),
    [
        (None, Rejection.NONE),
        (600.0, Rejection.NONE),
        (0.5, Rejection.NONE),
        (1e-6, Rejection.NONE),
        (0.0, Rejection.INVALID),
        (-0.0, Rejection.INVALID),
        (-5.0, Rejection.INVALID),
        (math.nan, Rejection.NONFINITE),
        (math.inf, Rejection.NONFINITE),
        (-math.inf, Rejection.NONFINITE),
    ],
)
def test_k_st(k_st, expected):
    g = TargetGuard(EXACT)
    assert g.check(CENTER, UNIT_Q, Z6, CENTER, UNIT_Q, k_st=k_st) is expected


def test_shapes_stiffness_and_the_order_of_checks():
    g = TargetGuard(EXACT)
    ok = np.eye(6).ravel().tolist()
    assert g.check(CENTER, UNIT_Q, Z6, CENTER, UNIT_Q, stiffness=ok) is Rejection.NONE
    for bad in (math.nan, math.inf, -math.inf):
        k = list(ok)
        k[20] = bad
        assert g.check(CENTER, UNIT_Q, Z6, CENTER, UNIT_Q, stiffness=k) is Rejection.NONFINITE
    assert g.check(CENTER[:2], UNIT_Q, Z6, CENTER, UNIT_Q) is Rejection.INVALID
    assert g.check(CENTER, UNIT_Q, Z6[:5], CENTER, UNIT_Q) is Rejection.INVALID
    for i in range(6):
        tw = list(Z6)
        tw[i] = math.nan
        assert g.check(CENTER, UNIT_Q, tw, CENTER, UNIT_Q) is Rejection.NONFINITE
    far = [5.0, 0.5, 1.5]  # outside the box and a jump: the workspace is reported
    assert g.check(far, UNIT_Q, Z6, CENTER, UNIT_Q) is Rejection.WORKSPACE
    assert g.check(far, [0.0, 0.0, 0.0, 2.0], Z6, CENTER, UNIT_Q) is Rejection.INVALID
    assert g.check([math.nan, 0.5, 1.5], [0.0, 0.0, 0.0, 2.0], Z6, CENTER, UNIT_Q, k_st=-1.0) is Rejection.NONFINITE
    assert g.check(CENTER, UNIT_Q, Z6, CENTER, UNIT_Q, k_st=-1.0, stiffness=[math.nan] * 36) is Rejection.INVALID


def test_rotation_limit_beyond_pi_accepts_any_rotation():
    g = TargetGuard(SafetyConfig(max_target_rotation_jump=4.0))
    q = _rotated(REF_Q, 2, 3.1)
    assert g.check(HOME.position.tolist(), q, Z6, HOME.position.tolist(), REF_Q) is Rejection.NONE


def _raw(position, quaternion, k_st=None):
    return SimpleNamespace(
        pose=SimpleNamespace(position=list(position), quaternion=list(quaternion)), twist=None, stamp=0.0, k_st=k_st
    )


def test_every_rejection_is_observable_with_exact_counters():
    """A known sequence: each reason shows in diagnostics and in its own counter, and only there."""
    ctl = controller()
    p, q = HOME.position.tolist(), HOME.quaternion.tolist()
    st0 = home_state()
    steps = [
        (target(0.01), "NONE", False),
        (nan_target(), "NONFINITE", True),
        (target(0.01 + 0.15), "JUMP", True),
        (_raw([p[0], p[1], 0.95], q), "WORKSPACE", True),
        (_raw(p, [0.0, 0.0, 0.0, 2.0]), "INVALID", True),
        (_raw(p, [0.0, 0.0, 0.0, 0.0]), "INVALID", True),
        (_raw(p, [0.5 * v for v in q]), "INVALID", True),
        (_raw(p, q, k_st=-5.0), "INVALID", True),
        (_raw(p, q, k_st=0.0), "INVALID", True),
        (_raw(p, q, k_st=math.nan), "NONFINITE", True),
        (target(0.02), "NONFINITE", False),  # accepted: the last reason stays on record
        (target(0.03), "NONFINITE", False),
    ]
    for i, (t, reason, holding) in enumerate(steps):
        tau = ctl.compute(st0, t, Wrench(), DT)
        assert np.all(np.isfinite(tau)), i
        assert ctl.holding is holding, i
        assert ctl.diagnostics().rejection == reason, i
        if holding:
            assert_holding_at_k_min(ctl, target(0.01).pose.position)
    c = ctl.counters
    assert (c.target_nonfinite, c.target_invalid, c.target_jump, c.target_workspace) == (2, 5, 1, 1)
    assert c.targets_rejected == 9
    assert c.hold_ticks == 9 and c.target_stale == 0 and c.torque_nonfinite == 0
    ctl.reset()
    assert ctl.counters == SafetyCounters()


def test_targets_rejected_is_the_sum_of_the_target_counters():
    c = SafetyCounters(target_nonfinite=1, target_invalid=2, target_jump=4, target_workspace=8, target_stale=16)
    assert c.targets_rejected == 15
    assert SafetyCounters().targets_rejected == 0


def test_counters_snapshot_and_reset():
    c = Counters()
    names = list(SafetyCounters.__dataclass_fields__)
    for i, name in enumerate(names):
        setattr(c, name, i + 1)
    snap = c.snapshot()
    assert [getattr(snap, n) for n in names] == list(range(1, len(names) + 1))
    c.reset()
    assert c.snapshot() == SafetyCounters()


def test_torque_flags_count_exactly_their_own_counter():
    """Each event counts once in its own counter; every combination of the four flags."""
    c = Counters()
    bits = [kern.F_CLIPPED, kern.F_RATE, kern.F_SATURATED, kern.F_NONFINITE]
    for combo in range(16):
        count_torque_flags(c, sum(b for i, b in enumerate(bits) if combo >> i & 1))
    s = c.snapshot()
    assert (s.error_clipped, s.torque_rate_limited, s.torque_saturated, s.torque_nonfinite) == (8, 8, 8, 8)
    assert s.targets_rejected == 0 and s.hold_ticks == 0


def test_limiter_flags_for_each_event_alone():
    """Rate limiting alone, saturation alone, both, neither: the counters say exactly which."""
    lim = TorqueLimiter([10.0, 10.0], 1000.0)
    c = Counters()
    lim.apply([0.5, -0.5], DT, c)  # neither
    assert c.snapshot() == SafetyCounters()
    lim.apply([5.0, 0.0], DT, c)  # rate only
    assert (c.torque_rate_limited, c.torque_saturated, c.error_clipped, c.torque_nonfinite) == (1, 0, 0, 0)
    lim.reset([10.0, -10.0])
    lim.apply([10.5, -10.5], DT, c)  # saturation only
    assert (c.torque_rate_limited, c.torque_saturated, c.error_clipped, c.torque_nonfinite) == (1, 1, 0, 0)
    assert lim.prev == [10.0, -10.0]
    lim.reset([9.5, 0.0])
    lim.apply([20.0, 0.0], DT, c)  # both: 9.5 + 1 = 10.5, then 10
    assert (c.torque_rate_limited, c.torque_saturated, c.error_clipped, c.torque_nonfinite) == (2, 2, 0, 0)
    assert lim.prev == [10.0, 0.0] and not lim.nonfinite
    lim.apply([math.nan, 0.0], DT, c)
    assert (c.torque_rate_limited, c.torque_saturated, c.error_clipped, c.torque_nonfinite) == (2, 2, 0, 1)
    assert lim.nonfinite and lim.prev == [9.0, 0.0]
    lim.apply([0.0, 0.0], DT, c)
    assert not lim.nonfinite


@pytest.mark.parametrize(
    ("tau_max", "rate"),
    [
        ([87.0, 0.0], 1000.0),
        ([87.0, -1.0], 1000.0),
        ([math.nan, 1.0], 1000.0),
        ([87.0], 0.0),
        ([87.0], -1.0),
        ([87.0], math.nan),
    ],
)
def test_limiter_constructor_rejects_bad_limits(tau_max, rate):
    with pytest.raises(ValueError, match=r"tau_max must be positive|rate_limit must be > 0"):
        TorqueLimiter(tau_max, rate)


def test_limiter_accepts_small_positive_limits():
    lim = TorqueLimiter([0.5, 0.25], 0.5)
    assert lim.tau_max == [0.5, 0.25] and lim.rate_limit == 0.5 and lim.prev == [0.0, 0.0]
    c = Counters()
    assert lim.apply([1.0, -1.0], 1.0, c) == [0.5, -0.25]
    lim.reset([7.0, -7.0])
    assert lim.prev == [0.5, -0.25]
    lim.reset()
    assert lim.prev == [0.0, 0.0]


def test_clip_error_every_component_both_signs():
    for i in range(6):
        lim = 0.125 if i < 3 else 0.25
        for sign in (1.0, -1.0):
            e = [0.0] * 6
            e[i] = sign * 3.0
            assert clip_error(e, 0.125, 0.25, "axis")
            assert e[i] == sign * lim and sum(abs(v) for v in e) == lim
            e = [0.0] * 6
            e[i] = sign * lim  # on the limit: unchanged
            assert not clip_error(e, 0.125, 0.25, "axis") and e[i] == sign * lim
            e = [0.0] * 6
            e[i] = sign * 3.0
            assert clip_error(e, 0.125, 0.25, "norm")
            assert e[i] == pytest.approx(sign * lim)
    e = [0.0, 0.0, 0.125, 0.0, 0.25, 0.0]
    assert not clip_error(e, 0.125, 0.25, "norm") and e == [0.0, 0.0, 0.125, 0.0, 0.25, 0.0]
    e = [0.0, 0.3, 0.4, 0.0, 0.0, 0.0]
    assert clip_error(e, 0.125, 0.25, "norm") and e == pytest.approx([0.0, 0.075, 0.1, 0.0, 0.0, 0.0])


def test_zero_or_short_quaternion_targets_hold_without_dividing_by_zero():
    ctl = controller()
    p = HOME.position.tolist()
    for quat in ([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.5], [0.0, 0.0, 0.0, 0.99]):
        ctl.reset()
        tau = ctl.compute(home_state(), _raw(p, quat), Wrench(), DT)
        assert np.all(np.isfinite(tau)) and ctl.holding
        assert ctl.counters.target_invalid == 1
        assert ctl.diagnostics().rejection == "INVALID"
    ctl.reset()
    ctl.reset()
    ctl.compute(home_state(), _raw(p, (1.0005 * HOME.quaternion).tolist()), Wrench(), DT)  # within tolerance
    assert not ctl.holding and ctl.diagnostics().rejection == "NONE"
    np.testing.assert_allclose(ctl._qd, HOME.quaternion, atol=1e-12)  # renormalised


def test_rotation_of_exactly_the_limit_is_accepted():
    """Like the position jump (`> max_target_jump`), the limit itself is allowed."""
    g = TargetGuard(EXACT)
    c = math.cos(0.5 * EXACT.max_target_rotation_jump)
    q = [math.sqrt(1.0 - c * c), 0.0, 0.0, c]
    assert math.sqrt(sum(v * v for v in q)) == 1.0  # so the guard's cos(angle / 2) is exactly c
    assert g.check(CENTER, q, Z6, CENTER, UNIT_Q) is Rejection.NONE
    q = [math.sqrt(1.0 - (c - 1e-12) ** 2), 0.0, 0.0, c - 1e-12]
    assert g.check(CENTER, q, Z6, CENTER, UNIT_Q) is Rejection.JUMP


def test_counters_snapshot_is_frozen():
    snap = controller().counters
    with pytest.raises(dataclasses.FrozenInstanceError):
        snap.hold_ticks = 1  # type: ignore[misc]
    assert not hasattr(snap, "__dict__")  # slots: a snapshot per published diagnostics message
