"""The impedance law: the fast tick against the dense textbook formula, null-space consistency,
no gravity, diagnostics, and closed-loop behaviour on the Pinocchio plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_control_plant import Plant, synthetic_state

from impact_hal import geometry
from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import CartesianImpedanceController, build_controller
from impact_hal.control.impedance import orientation_error_quat
from impact_hal.control.stiffness import FixedStiffness, LearnedStiffness, make_stiffness
from impact_hal.model import default_model, panda_spec
from impact_hal.types import ImpedanceTarget, Pose, Twist, Wrench

DT = 1e-3
SPEC = panda_spec()
MODEL = default_model()
HOME = MODEL.fk(SPEC.q_home)
NO_LIMITS = SafetyConfig(torque_rate_limit=1e9, max_position_error=10.0, max_orientation_error=3.0)


def near_home_target(rng: np.random.Generator, stamp: float = 0.0, **kw) -> ImpedanceTarget:
    rot = geometry.so3_exp(rng.normal(0.0, 0.05, 3)) @ HOME.rotation()
    return ImpedanceTarget(
        Pose.from_rotation(HOME.position + rng.normal(0.0, 0.02, 3), rot),
        stamp,
        twist=Twist(rng.normal(0.0, 0.05, 3), rng.normal(0.0, 0.1, 3)),
        **kw,
    )


def random_state(rng: np.random.Generator):
    return synthetic_state(MODEL, SPEC.q_home + rng.normal(0.0, 0.1, 7), rng.normal(0.0, 0.3, 7))


@pytest.mark.parametrize("law", ["adaptive", "learned_matrix", "anisotropic"])
def test_fast_tick_matches_the_dense_reference(law):
    rng = np.random.default_rng(11)
    cfg = ControllerConfig()
    stiffness = {
        "adaptive": lambda: make_stiffness(cfg),
        "learned_matrix": lambda: LearnedStiffness(),
        "anisotropic": lambda: FixedStiffness((300.0, 500.0, 800.0, 20.0, 25.0, 30.0)),
    }[law]()
    ctl = CartesianImpedanceController(MODEL, SPEC, stiffness, cfg, NO_LIMITS)
    a = rng.standard_normal((6, 6))
    for i in range(20):
        kw = {"stiffness": a @ a.T + 100.0 * np.eye(6)} if law == "learned_matrix" else {}
        if i == 0 or i % 5 == 0:
            tgt = near_home_target(rng, **kw)
        st_ = random_state(rng)
        tau = ctl.compute(st_, tgt, Wrench(np.array([1.0, 2.0, 3.0 + i])), DT).copy()
        ref = np.clip(ctl.reference_torque(st_), -SPEC.tau_max, SPEC.tau_max)  # saturation still applies
        np.testing.assert_allclose(tau, ref, rtol=1e-7, atol=1e-8)
    assert ctl.counters.torque_rate_limited == 0


def test_null_space_torque_is_dynamically_consistent():
    rng = np.random.default_rng(5)
    m = pin.Model(MODEL.model)
    m.gravity = pin.Motion.Zero()
    data = m.createData()
    for _ in range(5):
        q = SPEC.q_home + rng.normal(0.0, 0.3, 7)
        st_ = synthetic_state(MODEL, q, np.zeros(7))
        ctl = build_controller(SPEC, ControllerConfig(), NO_LIMITS)
        tgt = ImpedanceTarget(st_.tcp_pose, 0.0)  # zero pose and twist error: only the posture acts
        tau = ctl.compute(st_, tgt, None, DT)
        assert np.linalg.norm(tau) > 0.1  # q is away from q_home
        j = MODEL.jacobian(q)
        mm = MODEL.mass_matrix(q)
        # the null-space torque causes no TCP acceleration: J M^-1 tau = 0 (up to the regulariser)
        acc = j @ np.linalg.solve(mm, tau)
        assert np.linalg.norm(acc) < 1e-3 * np.linalg.norm(np.linalg.solve(mm, tau))
        pin.computeAllTerms(m, data, q, np.zeros(7))


def test_no_gravity_in_the_command():
    ctl = build_controller(SPEC)
    st_ = synthetic_state(MODEL, SPEC.q_home, np.zeros(7))
    for _ in range(3):
        tau = ctl.compute(st_, ImpedanceTarget(st_.tcp_pose, 0.0), None, DT)
    np.testing.assert_allclose(tau, 0.0, atol=1e-9)  # at rest on target at q_home: nothing to do


def test_coriolis_is_compensated():
    rng = np.random.default_rng(2)
    q, dq = SPEC.q_home + rng.normal(0.0, 0.1, 7), rng.normal(0.0, 1.0, 7)
    st_ = synthetic_state(MODEL, q, dq)
    cfg = ControllerConfig(nullspace_stiffness=0.0)
    ctl = CartesianImpedanceController(MODEL, SPEC, FixedStiffness((0.0,) * 6), cfg, NO_LIMITS)
    tau = ctl.compute(st_, ImpedanceTarget(st_.tcp_pose, 0.0), None, DT)
    np.testing.assert_allclose(tau, MODEL.coriolis(q, dq), atol=1e-9)


quats = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda v: math.sqrt(sum(c * c for c in v)) > 0.1)


@settings(max_examples=200, deadline=None)
@given(a=quats, b=quats)
def test_orientation_error_matches_the_log_map(a, b):
    qa = geometry.quat_normalize(np.array(a))
    qb = geometry.quat_normalize(np.array(b))
    expected = geometry.orientation_error(geometry.quat_to_matrix(qa), geometry.quat_to_matrix(qb))
    got = np.array(orientation_error_quat(tuple(qa), tuple(qb)))
    r_err = geometry.quat_to_matrix(qa) @ geometry.quat_to_matrix(qb).T
    np.testing.assert_allclose(geometry.so3_exp(got), r_err, atol=1e-9)  # exp(e) = R_d R_a^T exactly
    assert np.linalg.norm(got) <= math.pi + 1e-12  # the principal branch
    if np.linalg.norm(expected) < math.pi - 1e-3:  # near pi, so3_log is approximate and +/- axis coincide
        np.testing.assert_allclose(got, expected, atol=1e-7)


def test_per_tick_views_for_observers_are_read_only_and_current():
    """`tick_buffer` / `active_law` / `holding`: what a per-tick observer (telemetry) reads."""
    from impact_hal.control import _kernel as kern

    rng = np.random.default_rng(5)
    ctl = build_controller(SPEC)
    st_ = random_state(rng)
    tgt = ImpedanceTarget(Pose(st_.tcp_pose.position + np.array([0.01, 0.0, 0.0]), st_.tcp_pose.quaternion), 0.0)
    ctl.compute(st_, tgt, Wrench(), DT)
    buf = ctl.tick_buffer
    np.testing.assert_array_equal(buf[kern.C_XD : kern.C_XD + 3], tgt.pose.position)
    assert buf[kern.C_XERR] == ctl.x_err and ctl.active_law is ctl.law and not ctl.holding
    with pytest.raises(ValueError, match="read-only"):
        buf[kern.C_XD] = 0.0
    named = kern.views(buf, kern.CONTROLLER)  # the same numbers by field name, read-only too
    np.testing.assert_array_equal(named.xd, tgt.pose.position)
    np.testing.assert_array_equal(named.qd, tgt.pose.quaternion)
    assert named.x_err[0] == ctl.x_err
    np.testing.assert_array_equal(named.tau[: SPEC.dof], ctl.diagnostics().torque)
    with pytest.raises(ValueError, match="read-only"):
        named.vd[0] = 1.0
    far = ImpedanceTarget(Pose(tgt.pose.position + np.array([0.5, 0.0, 0.0]), tgt.pose.quaternion), 0.02)
    ctl.compute(st_, far, Wrench(), DT)  # a jump: rejected, the controller holds
    assert ctl.holding and ctl.active_law is ctl.hold_law
    np.testing.assert_array_equal(ctl.tick_buffer[kern.C_XD : kern.C_XD + 3], tgt.pose.position)  # not applied


def test_diagnostics_snapshot():
    rng = np.random.default_rng(4)
    ctl = build_controller(SPEC)
    st_ = random_state(rng)
    tgt = near_home_target(rng)
    ctl.compute(st_, tgt, Wrench(), DT)
    d = ctl.diagnostics()
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.k_st = 1.0  # type: ignore[misc]
    assert d.law == "adaptive" and 200.0 <= d.k_st <= 1000.0 and not d.holding
    assert d.stiffness.shape == (6, 6) and d.damping.shape == (6, 6) and d.basis.shape == (3, 3)
    assert d.error.shape == (6,) and d.wrench.shape == (6,) and d.torque.shape == (7,)
    de = np.concatenate([tgt.twist.linear - st_.tcp_twist.linear, tgt.twist.angular - st_.tcp_twist.angular])
    np.testing.assert_allclose(d.wrench, d.stiffness @ d.error + d.damping @ de, atol=1e-9)
    assert d.counters.hold_ticks == 0 and d.tank_energy is None
    d2 = ctl.diagnostics()
    assert d2.stiffness is not d.stiffness  # each snapshot owns its arrays


# ------------------------------------------------------------- closed loop


def run_closed_loop(ctl, plant, target_at, seconds: float, every: int = 20):
    """Targets at 50 Hz (every 20 ticks) from target_at(t); returns (errors, k_st) per tick."""
    errors, ks = [], []
    tgt = None
    for i in range(int(seconds / DT)):
        st_ = plant.state()
        if i % every == 0:
            tgt = target_at(st_.stamp)
        tau = ctl.compute(st_, tgt, Wrench(), DT)
        plant.step(tau)
        errors.append(float(np.linalg.norm(tgt.pose.position - st_.tcp_pose.position)))
        ks.append(ctl.k_st)
    return np.array(errors), np.array(ks)


def line_target(t: float) -> ImpedanceTarget:
    s = min(0.1 * t, 0.2)  # 20 cm at 0.1 m/s
    return ImpedanceTarget(Pose(HOME.position + np.array([0.0, s, 0.0]), HOME.quaternion), t)


def test_tracking_error_lower_with_high_than_low_stiffness_on_the_plant():
    errs = {}
    for name in ("low", "high"):
        ctl = build_controller(SPEC, ControllerConfig(stiffness=name))
        e, _ = run_closed_loop(ctl, Plant(SPEC.q_home), line_target, 1.6)
        errs[name] = e[500:1500].mean()  # steady motion
    assert errs["high"] < 0.6 * errs["low"]


def test_step_converges_and_adaptive_raises_k_st_only_while_the_error_is_large():
    ctl = build_controller(SPEC)
    goal = ImpedanceTarget(Pose(HOME.position + np.array([0.0, 0.08, 0.0]), HOME.quaternion), 0.0)
    e, ks = run_closed_loop(ctl, Plant(SPEC.q_home), lambda t: goal, 2.5)
    big = e > 0.05
    assert big[0] and ks[-1] > 200.0
    assert np.all(np.diff(ks)[~big[1:]] == 0.0)  # no increase inside the band, no force drop here
    assert np.all(np.diff(ks)[big[1:]] > 0.0)
    assert e[-1] < 0.01
    np.testing.assert_allclose(ctl.diagnostics().basis[:, 0], (0.0, 1.0, 0.0), atol=1e-9)  # P_hat: along the step
