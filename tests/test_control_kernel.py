"""The compiled tick (`impact_hal.control._kernel`): its input paths, clipping modes, Python laws,
and the linear algebra it does instead of Pinocchio's KKT solver."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from test_control_impedance import DT, MODEL, NO_LIMITS, SPEC, near_home_target, random_state

from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import CartesianImpedanceController, FixedStiffness, StiffnessLaw, make_stiffness
from impact_hal.control import _kernel as kern
from impact_hal.types import ArmState, Wrench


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
        lam = ctl._c[kern.C_LAM : kern.C_LAM + 6]
        np.testing.assert_allclose(lam, data.lambda_c, rtol=1e-7, atol=1e-9)


def test_a_non_positive_definite_inertia_never_reaches_the_arm():
    """If M were corrupted (not PD), the factorisation gives NaN: the command ramps to zero."""
    n = 7
    st = random_state(np.random.default_rng(0))
    block = engine_state(st).q.base
    c = np.zeros(kern.C_SIZE)
    c[kern.C_QD + 3] = 1.0
    c[kern.C_DT] = DT
    c[kern.C_RATE] = 1000.0
    c[kern.C_TAUMAX : kern.C_TAUMAX + n] = SPEC.tau_max
    c[kern.C_PREV : kern.C_PREV + n] = [3.0, -3.0, 0.5, 0.0, 0.2, -0.9, 1.5]
    law = FixedStiffness.isotropic(500.0, 30.0)
    m = -np.eye(n)
    flags = kern.tick(block, m, np.zeros(n), np.ones((6, n)), np.zeros(3), c, law.s)
    assert flags & kern.F_NONFINITE
    np.testing.assert_allclose(c[kern.C_TAU : kern.C_TAU + n], [2.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.5])
