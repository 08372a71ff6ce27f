"""The compiled tick (`impact_hal.control._kernel`): its input paths, clipping modes, Python laws,
and the linear algebra it does instead of Pinocchio's KKT solver."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numba
import numpy as np
import pinocchio as pin
import pytest
from test_control_impedance import DT, MODEL, NO_LIMITS, SPEC, near_home_target, random_state

from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import CartesianImpedanceController, FixedStiffness, StiffnessLaw, make_stiffness
from impact_hal.control import _kernel as kern
from impact_hal.types import ArmState, Wrench


def _named(c: np.ndarray) -> SimpleNamespace:
    """The controller buffer `c`'s fields by name (numpy views of it)."""
    return kern.views(c, kern.CONTROLLER)


def engine_state(state: ArmState) -> ArmState:
    """The same state as a backend builds it: every array a view of one block."""
    block = np.concatenate(
        [
            state.q,
            state.dq,
            state.tau,
            state.tcp_pose.position,
            state.tcp_pose.quaternion,
            state.tcp_twist.linear,
            state.tcp_twist.angular,
        ]
    )
    return ArmState._from_engine(block, state.q.size, state.stamp)


def test_engine_block_and_public_state_give_the_same_torque():
    rng = np.random.default_rng(3)
    a = CartesianImpedanceController(MODEL, SPEC, make_stiffness(ControllerConfig()), ControllerConfig(), NO_LIMITS)
    b = CartesianImpedanceController(MODEL, SPEC, make_stiffness(ControllerConfig()), ControllerConfig(), NO_LIMITS)
    tgt = near_home_target(rng)
    for _ in range(10):
        st = random_state(rng)
        est = engine_state(st)
        assert est.q.base is est.tcp_twist.angular.base  # the block path; `st` goes through the copy
        w = Wrench(rng.normal(0.0, 3.0, 3))
        np.testing.assert_array_equal(a.compute(st, tgt, w, DT), b.compute(est, tgt, w, DT))


@pytest.mark.parametrize("mode", ["norm", "axis"])
def test_clipped_error_matches_the_reference_clip(mode):
    """With tight clip limits every tick clips; the compiled clip equals `safety.clip_error`."""
    rng = np.random.default_rng(5)
    safety = SafetyConfig(
        torque_rate_limit=1e9,
        max_target_jump=1.0,
        max_target_rotation_jump=3.0,
        max_position_error=0.004,
        max_orientation_error=0.01,
        error_clip=mode,
    )
    ctl = CartesianImpedanceController(
        MODEL, SPEC, FixedStiffness.isotropic(800.0, 30.0), ControllerConfig(), safety, error_clip=mode
    )
    tgt = near_home_target(rng)
    for i in range(12):
        st = random_state(rng)
        tau = ctl.compute(st, tgt, None, DT).copy()
        ref = np.clip(ctl.reference_torque(st), -SPEC.tau_max, SPEC.tau_max)
        np.testing.assert_allclose(tau, ref, rtol=1e-7, atol=1e-8)
        assert ctl.counters.error_clipped == i + 1
    assert ctl.counters.targets_rejected == 0


class RecordingLaw(StiffnessLaw):
    """A law written in Python (no compiled step): constant modal gains, records its inputs."""

    name = "recording"

    def __init__(self, k: float) -> None:
        super().__init__(k, 30.0, 0.7)
        self.k_st = self.k_par = self.k_perp = k
        self.d_par = self.d_perp = 1.4 * np.sqrt(k)
        self.calls: list[tuple[tuple[float, ...], list[float], float]] = []

    def reset(self) -> None:
        self.calls = []

    def update(self, xd, e, de, f_norm, dt):
        self.calls.append((tuple(xd), list(e), f_norm))


def test_python_law_runs_before_the_compiled_tick_with_the_same_result_as_a_builtin():
    rng = np.random.default_rng(9)
    cfg = ControllerConfig()
    py_law = RecordingLaw(650.0)
    py = CartesianImpedanceController(MODEL, SPEC, py_law, cfg, NO_LIMITS)
    builtin = CartesianImpedanceController(MODEL, SPEC, FixedStiffness.isotropic(650.0, 30.0), cfg, NO_LIMITS)
    assert py_law.kernel_kind == kern.LAW_EXTERNAL
    tgt = near_home_target(rng)
    for _ in range(8):
        st = random_state(rng)
        w = Wrench(np.array([3.0, 4.0, 12.0]))
        np.testing.assert_allclose(py.compute(st, tgt, w, DT), builtin.compute(st, tgt, w, DT), rtol=1e-12)
        xd, e, f_norm = py_law.calls[-1]
        np.testing.assert_allclose(xd, tgt.pose.position)
        np.testing.assert_allclose(e[:3], tgt.pose.position - st.tcp_pose.position, atol=1e-12)
        assert f_norm == pytest.approx(13.0)
        assert py.x_err == pytest.approx(float(np.linalg.norm(e[:3])))


def test_null_space_term_equals_pinocchios_kkt_solution():
    """lambda from the kernel's two Cholesky solves = Pinocchio's damped KKT contact force."""
    rng = np.random.default_rng(1)
    cfg = ControllerConfig()
    ctl = CartesianImpedanceController(MODEL, SPEC, make_stiffness(cfg), cfg, NO_LIMITS, singular_damping=1e-4)
    model = pin.Model(MODEL.model)
    model.gravity = pin.Motion.Zero()
    data = model.createData()
    fid = model.getFrameId(MODEL.tcp_frame)
    tgt = near_home_target(rng)
    for _ in range(5):
        st = random_state(rng)
        ctl.compute(st, tgt, None, DT)
        pin.computeAllTerms(model, data, st.q, st.dq)
        jac = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        tau0 = cfg.nullspace_stiffness * (SPEC.q_home - st.q) - 2.0 * np.sqrt(cfg.nullspace_stiffness) * st.dq
        pin.forwardDynamics(model, data, tau0 + data.nle, jac, np.zeros(6), 1e-4)
        lam = kern.views(ctl.tick_buffer, kern.CONTROLLER).lam
        np.testing.assert_allclose(lam, data.lambda_c, rtol=1e-7, atol=1e-9)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="interpreted, math.sqrt raises on a negative; compiled it is NaN")
def test_a_non_positive_definite_inertia_never_reaches_the_arm():
    """If M were corrupted (not PD), the factorisation gives NaN: the command ramps to zero."""
    n = 7
    st = random_state(np.random.default_rng(0))
    block = engine_state(st).q.base
    c = np.zeros(kern.C_SIZE)
    v = _named(c)
    v.qd[3] = 1.0
    v.dt[0] = DT
    v.tau_rate[0] = 1000.0
    v.tau_max[:n] = SPEC.tau_max
    v.tau_prev[:n] = [3.0, -3.0, 0.5, 0.0, 0.2, -0.9, 1.5]
    law = FixedStiffness.isotropic(500.0, 30.0)
    m = -np.eye(n)
    flags = kern.tick(block, m, np.zeros(n), np.ones((6, n)), np.zeros(3), c, law.s)
    assert flags & kern.F_NONFINITE
    np.testing.assert_allclose(v.tau[:n], [2.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.5])


# ------------------------------------------------- the kernel's safety code, called directly

TAU_MAX = np.asarray(SPEC.tau_max, dtype=np.float64)
STEP = 1.0  # Nm per tick: 1000 Nm/s at 1 kHz


def _limit(tau, prev, tau_max=TAU_MAX, step=STEP):
    tau, prev = np.array(tau, dtype=np.float64), np.array(prev, dtype=np.float64)
    flags = kern.limit_torque(tau, prev, np.asarray(tau_max, dtype=np.float64), step, tau.size)
    np.testing.assert_array_equal(tau, prev)  # the output is the next tick's memory
    return flags, tau


def test_flag_constants_are_distinct_single_bits():
    bits = [kern.F_CLIPPED, kern.F_RATE, kern.F_SATURATED, kern.F_NONFINITE]
    assert all(b > 0 and b & (b - 1) == 0 for b in bits) and len(set(bits)) == 4


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_request_ramps_any_previous_command_to_zero(bad):
    """From every previous command up to +-tau_max, repeated NaN requests walk each joint toward
    zero by one rate step per tick, never past it, never beyond tau_max, and stay there."""
    prev = np.array([-87.0, 87.0, -12.0, 12.0, -0.5, 0.5, 0.0])  # +-tau_max, mid, within one step, zero
    p = prev.copy()
    for k in range(1, 101):
        request = np.zeros(7)
        request[k % 7] = bad
        flags, out = _limit(request, p)
        assert flags == kern.F_NONFINITE
        expected = np.sign(prev) * np.maximum(np.abs(prev) - k * STEP, 0.0)
        np.testing.assert_allclose(out, expected, atol=1e-12)
        assert np.all(np.abs(out) <= TAU_MAX)
        p = out
    np.testing.assert_array_equal(p, np.zeros(7))


def test_nonfinite_request_exactly_one_step_from_zero():
    flags, out = _limit([np.nan, 0.0, 0.0], [1.0, -1.0, 1.5], tau_max=[87.0] * 3)
    assert flags == kern.F_NONFINITE
    np.testing.assert_array_equal(out, [0.0, 0.0, 0.5])


@pytest.mark.parametrize("j", range(7))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_limiter_flags_per_joint_and_direction(j, sign):
    m = TAU_MAX[j]
    prev = np.zeros(7)
    req = np.zeros(7)
    req[j] = sign * STEP  # exactly one step: no limit
    assert _limit(req, prev) == (0, pytest.approx(req))
    req[j] = sign * (STEP + 1e-9)  # rate only
    flags, out = _limit(req, prev)
    assert flags == kern.F_RATE and out[j] == sign * STEP
    prev[j] = sign * (m - 0.5)
    req[j] = sign * m  # within a step, exactly at the limit: no flag
    flags, out = _limit(req, prev)
    assert flags == 0 and out[j] == sign * m
    prev[j] = sign * m
    req[j] = sign * (m + 0.5)  # saturation only
    flags, out = _limit(req, prev)
    assert flags == kern.F_SATURATED and out[j] == sign * m
    prev[j] = sign * (m - 0.25)
    req[j] = sign * (m + 5.0)  # both: +1 step then tau_max
    flags, out = _limit(req, prev)
    assert flags == kern.F_RATE | kern.F_SATURATED and out[j] == sign * m


def _tick_buffers(clip_norm: bool, maxp: float, maxr: float):
    """A 7-joint tick on a unit inertia, zero Jacobian and no null-space gains: the command is
    zero, so the flags are those of the error clipping alone."""
    n = 7
    c = np.zeros(kern.C_SIZE)
    v = _named(c)
    v.qd[3] = 1.0
    v.dt[0] = DT
    v.tau_rate[0] = 1000.0
    v.mu[0] = 1e-6
    v.max_pos_err[0], v.max_rot_err[0] = maxp, maxr
    v.clip_norm[0] = 1.0 if clip_norm else 0.0
    v.tau_max[:n] = SPEC.tau_max
    law = FixedStiffness.isotropic(500.0, 30.0)
    return c, law.s


def _tick(c, ls, e_pos, qd=(0.0, 0.0, 0.0, 1.0), v_err=(0.0,) * 6):
    n = 7
    st = np.zeros(3 * n + 13)
    st[3 * n + 6] = 1.0  # the arm at the origin, identity orientation, at rest
    v = _named(c)
    v.xd[:] = e_pos
    v.qd[:] = qd
    v.vd[:] = v_err
    flags = kern.tick(st, np.eye(n), np.zeros(n), np.zeros((6, n)), np.zeros(3), c, ls)
    return flags, v.e.copy()


def _about(axis: int, angle: float) -> tuple[float, ...]:
    q = [0.0, 0.0, 0.0, math.cos(0.5 * angle)]
    q[axis] = math.sin(0.5 * angle)
    return tuple(q)


def test_tick_clips_by_norm_with_exact_flags():
    c, ls = _tick_buffers(True, 0.125, 0.25)
    flags, e = _tick(c, ls, (0.03, -0.04, 0.0))  # both under the limits
    assert flags == 0 and e[:3].tolist() == [0.03, -0.04, 0.0]
    flags, e = _tick(c, ls, (0.125, 0.0, 0.0))  # on the limit
    assert flags == 0 and e[0] == 0.125
    flags, e = _tick(c, ls, (0.3, -0.4, 0.0))  # position only
    assert flags == kern.F_CLIPPED and _named(c).x_err[0] == pytest.approx(0.5)
    np.testing.assert_allclose(e, [0.075, -0.1, 0.0, 0.0, 0.0, 0.0], atol=1e-15)
    for axis in range(3):
        for sign in (1.0, -1.0):
            flags, e = _tick(c, ls, (0.0, 0.0, 0.0), _about(axis, sign * 0.6))  # orientation only
            assert flags == kern.F_CLIPPED
            expected = np.zeros(6)
            expected[3 + axis] = sign * 0.25
            np.testing.assert_allclose(e, expected, atol=1e-12)
            flags, e = _tick(c, ls, (0.0, 0.0, 0.0), _about(axis, sign * 0.2))
            assert flags == 0 and e[3 + axis] == pytest.approx(sign * 0.2)
    flags, e = _tick(c, ls, (0.0, 0.0, 0.5), _about(1, 0.6))  # both
    assert flags == kern.F_CLIPPED
    np.testing.assert_allclose(e, [0.0, 0.0, 0.125, 0.0, 0.25, 0.0], atol=1e-12)


@pytest.mark.parametrize("i", range(6))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_tick_clips_per_axis_every_component(i, sign):
    maxp, maxr = 0.125, 0.25
    lim = maxp if i < 3 else maxr
    c, ls = _tick_buffers(False, maxp, maxr)
    pos = np.zeros(3)
    if i < 3:
        pos[i] = sign * 0.5
        flags, e = _tick(c, ls, pos)
    else:
        flags, e = _tick(c, ls, pos, _about(i - 3, sign * 0.6))
    assert flags == kern.F_CLIPPED
    expected = np.zeros(6)
    expected[i] = sign * lim
    np.testing.assert_allclose(e, expected, atol=1e-12)
    if i < 3:
        pos[i] = sign * lim  # on the limit: unchanged
        flags, e = _tick(c, ls, pos)
        assert flags == 0 and e[i] == sign * lim
    else:
        flags, e = _tick(c, ls, pos, _about(i - 3, sign * 0.2))
        assert flags == 0 and e[i] == pytest.approx(sign * 0.2)


@pytest.mark.parametrize("clip_norm", [True, False])
def test_a_large_twist_error_is_never_clipped(clip_norm):
    """Only the pose error is clipped: two ticks (the second sees the first's twist error)."""
    c, ls = _tick_buffers(clip_norm, 0.125, 0.25)
    for _ in range(2):
        flags, e = _tick(c, ls, (0.01, 0.0, 0.0), v_err=(5.0, -5.0, 5.0, 5.0, -5.0, 5.0))
        assert flags == 0 and e[0] == 0.01
        np.testing.assert_array_equal(_named(c).de, [5.0, -5.0, 5.0, 5.0, -5.0, 5.0])


def test_tick_reports_the_limiter_flags_too():
    c, ls = _tick_buffers(True, 0.125, 0.25)
    _named(c).k_null[0] = 100.0  # tau_0 = K_null (q_home - q): a large posture torque
    _named(c).q_home[:7] = [1.0] * 7
    flags, _ = _tick(c, ls, (0.5, 0.0, 0.0))
    assert flags == kern.F_CLIPPED | kern.F_RATE
    np.testing.assert_allclose(_named(c).tau[:7], [1.0] * 7)


def test_an_orientation_error_exactly_at_the_limit_is_not_clipped():
    c, ls = _tick_buffers(True, 0.125, 10.0)
    _, e = _tick(c, ls, (0.0, 0.0, 0.0), _about(2, 0.4))
    r = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])  # the kernel's own norm
    _named(c).max_rot_err[0] = r
    flags, e2 = _tick(c, ls, (0.0, 0.0, 0.0), _about(2, 0.4))
    assert flags == 0 and e2.tolist() == e.tolist()
    _named(c).max_rot_err[0] = r * (1.0 - 1e-12)
    flags, _ = _tick(c, ls, (0.0, 0.0, 0.0), _about(2, 0.4))
    assert flags == kern.F_CLIPPED


# ------------------------------------------------- the records' layouts


@pytest.mark.parametrize("layout", [kern.CONTROLLER, kern.LAW], ids=["controller", "law"])
def test_each_named_field_is_its_own_slice_of_the_flat_buffer(layout):
    """`views`, a record view (`rec.field`, as the interpreted kernel reads it) and the flat
    offsets (`C_*`, `L_*`: what `tick_buffer` / `law.s` readers index) address the same numbers;
    no two fields overlap, and no field name is shadowed by a `numpy.record` attribute."""
    flat = np.zeros(layout.itemsize // 8)
    named = kern.views(flat, layout)
    rec = flat.view(layout)[0]
    owner = np.full(flat.size, -1)
    for i, name in enumerate(layout.names):
        assert not hasattr(np.record, name), name
        field = getattr(named, name)
        o, size = kern.offset(layout, name), field.size
        assert np.all(owner[o : o + size] == -1), f"{name} overlaps {layout.names[owner[o : o + size].max()]}"
        owner[o : o + size] = i
        values = np.arange(1.0, size + 1.0) + 100.0 * i
        field[...] = values.reshape(field.shape)
        np.testing.assert_array_equal(flat[o : o + size], values)
        np.testing.assert_array_equal(np.ravel(getattr(rec, name)), values)


def test_blocks_that_readers_copy_at_once_are_contiguous():
    """The controller writes [x_d, q_d, v_d] in one assignment and telemetry copies it and the
    law's [kind, modal, k_st, k_par, k_perp, d_par, d_perp, k_rot, d_rot, p] as single slices."""
    target = [kern.offset(kern.CONTROLLER, f) for f in ("xd", "qd", "vd")]
    assert target == [kern.C_XD, kern.C_XD + 3, kern.C_XD + 7]
    law = ("kind", "modal", "k_st", "k_par", "k_perp", "d_par", "d_perp", "k_rot", "d_rot", "p")
    assert [kern.offset(kern.LAW, f) for f in law] == list(range(kern.L_KIND, kern.L_KIND + 10))


def test_law_properties_and_state_views_name_the_same_numbers():
    law = make_stiffness(ControllerConfig(passivity_guard=True))
    law.state.k_st[0] = 321.0
    law.state.u2[:] = (0.0, 0.0, 1.0)
    assert law.k_st == 321.0 and law.s[kern.L_KST] == 321.0 and law.u2 == (0.0, 0.0, 1.0)
    law.k_max = 900.0
    assert law.state.k_max[0] == 900.0
    law.tank.energy = 0.5
    assert law.state.tank[kern.TANK_ENERGY] == 0.5  # the tank is bound into the law's own record


# ------------------------------------------------- drift guard

# The torques of `_drift_sequence` summed three ways, as the controller produced them when the
# kernel moved to named fields (issue 22: bit-identical before and after, checked on 3 s of the
# MuJoCo wipe and mock runs). A change of the math moves them far more than the 1e-12 allowed.
DRIFT_CHECKSUMS = {
    "adaptive_tank_variants": (164.72087760396056, 0.7213201335163181, 1993.2512325015527),
    "learned_k_st_and_full_k": (220.32922196920939, 21.648965904140994, 2212.689841088778),
    "high_axis_clip_limited": (138.73860192807183, 71.82714658683344, 485.4658142762829),
}


def _drift_sequence(case: str) -> np.ndarray:
    """40 ticks on fixed random states: targets moving every 4 ticks (k_st, then a full K, for the
    learned law), a varying wrench; the adaptive law with its tank and the direction variants."""
    rng = np.random.default_rng(22)
    safety = NO_LIMITS
    if case == "adaptive_tank_variants":
        cfg = ControllerConfig(
            passivity_guard=True, tank_energy_max=0.05, x_err_th=0.005, direction="window", direction_tangential=True
        )
    elif case == "learned_k_st_and_full_k":
        cfg = ControllerConfig(stiffness="learned")
    else:
        cfg = ControllerConfig(stiffness="high")
        safety = SafetyConfig(error_clip="axis", max_position_error=0.01, max_target_jump=1.0)
    ctl = CartesianImpedanceController(
        MODEL, SPEC, make_stiffness(cfg), cfg, safety, error_clip=safety.error_clip, singular_damping=1e-5
    )
    a = rng.standard_normal((6, 6))
    taus = []
    for i in range(40):
        if i % 4 == 0:
            kw = {"k_st": 250.0 + 15.0 * i} if i < 20 else {"stiffness": a @ a.T + 300.0 * np.eye(6)}
            tgt = near_home_target(rng, stamp=i * DT, **(kw if cfg.stiffness == "learned" else {}))
        w = Wrench(np.array([2.0 * math.sin(0.3 * i), 1.0, 6.0 + 0.5 * i]))
        taus.append(ctl.compute(engine_state(random_state(rng)), tgt, w, DT).copy())
    return np.array(taus)


def _checksums(taus: np.ndarray) -> tuple[float, float, float]:
    v = taus.ravel()
    return float(v.sum()), float((v * np.arange(1.0, v.size + 1.0)).sum() / v.size), float(np.abs(v).sum())


@pytest.mark.parametrize("case", sorted(DRIFT_CHECKSUMS))
def test_torques_of_a_fixed_sequence_do_not_drift(case):
    got = np.array(_checksums(_drift_sequence(case)))
    want = np.array(DRIFT_CHECKSUMS[case])
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-12 * float(want[2]))
