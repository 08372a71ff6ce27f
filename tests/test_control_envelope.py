"""The safety envelope of docs/safety.md (issue 15): feed-forward twist, full K, speed reflexes,
the resume rule, ignored target fields, and the NaN/inf guards of Algorithm 1's basis.

Pure numpy (Pinocchio synthetic states and the Pinocchio plant) by default; the MuJoCo cases
skip without mujoco, and the whole seed-22 wipe episode is marked slow.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from test_control_plant import Plant, synthetic_state

from impact_hal.config import ControllerConfig, SafetyConfig, parse_config
from impact_hal.control import _kernel as kern
from impact_hal.control import build_controller
from impact_hal.control.safety import Rejection, TargetGuard, check_stiffness, clamp_stiffness
from impact_hal.control.stiffness import FixedStiffness, LearnedStiffness, SelfTuningStiffness
from impact_hal.errors import ConfigError
from impact_hal.model import default_model, panda_spec
from impact_hal.types import ImpedanceTarget, Pose, Twist, Wrench

DT = 1e-3
SPEC = panda_spec()
MODEL = default_model()
HOME = MODEL.fk(SPEC.q_home)
Z6 = [0.0] * 6


def target(dx: float = 0.0, *, lin=(0.0, 0.0, 0.0), ang=(0.0, 0.0, 0.0), **kw) -> ImpedanceTarget:
    pose = Pose(HOME.position + np.array([dx, 0.0, 0.0]), HOME.quaternion)
    return ImpedanceTarget(pose, 0.0, Twist(np.array(lin, float), np.array(ang, float)), **kw)


def raw(dx: float = 0.0, *, stiffness=None, k_st=None, twist=Z6) -> SimpleNamespace:
    """An unvalidated target, as a decoded wire message may be."""
    pos = (HOME.position + np.array([dx, 0.0, 0.0])).tolist()
    return SimpleNamespace(
        pose=SimpleNamespace(position=pos, quaternion=HOME.quaternion.tolist()),
        twist=SimpleNamespace(linear=list(twist[:3]), angular=list(twist[3:])),
        stamp=0.0,
        k_st=k_st,
        stiffness=stiffness,
    )


def home_state(dq=None, t: float = 0.0):
    return synthetic_state(MODEL, SPEC.q_home, np.zeros(7) if dq is None else np.asarray(dq, float), t)


def controller(safety: SafetyConfig | None = None, **kw):
    return build_controller(SPEC, ControllerConfig(**kw), safety or SafetyConfig())


# ------------------------------------------------------------------ twist


def test_twist_beyond_the_hard_limit_is_rejected_and_held():
    cfg = SafetyConfig()
    g = TargetGuard(cfg)
    p, q = HOME.position.tolist(), HOME.quaternion.tolist()
    assert g.check(p, q, [cfg.max_twist_linear * 0.99, 0, 0, 0, 0, 0], p, q) is Rejection.NONE
    assert g.check(p, q, [0, cfg.max_twist_linear * 1.01, 0, 0, 0, 0], p, q) is Rejection.TWIST
    assert g.check(p, q, [0, 0, 0, 0, 0, cfg.max_twist_angular * 1.01], p, q) is Rejection.TWIST
    ctl = controller()
    ok = target(0.01)
    ctl.compute(home_state(), ok, Wrench(), DT)
    for speed in (1.0, 10.0, 100.0):
        ctl.compute(home_state(), target(0.01, lin=(speed, 0.0, 0.0)), Wrench(), DT)
        assert ctl.holding and ctl.diagnostics().rejection == "TWIST"
        np.testing.assert_allclose(ctl.tick_buffer[kern.C_VD : kern.C_VD + 6], 0.0)  # no feed-forward while held
    ctl.compute(home_state(), target(0.01, ang=(0.0, 0.0, 100.0)), Wrench(), DT)
    c = ctl.counters
    assert c.target_twist == 4 and c.targets_rejected == 4
    np.testing.assert_allclose(ctl.desired_position, ok.pose.position)


def test_twist_between_clip_and_hard_limit_is_scaled_down_and_counted():
    safety = SafetyConfig(twist_clip_linear=0.2, twist_clip_angular=0.5)
    ctl = controller(safety)
    ctl.compute(home_state(), target(0.01, lin=(0.3, 0.4, 0.0), ang=(0.0, 0.0, 0.1)), Wrench(), DT)
    assert not ctl.holding and ctl.counters.twist_clipped == 1
    vd = ctl.tick_buffer[kern.C_VD : kern.C_VD + 6]
    np.testing.assert_allclose(vd[:3], [0.12, 0.16, 0.0])  # norm 0.5 -> 0.2, direction kept
    np.testing.assert_allclose(vd[3:], [0.0, 0.0, 0.1])  # under its clip: untouched
    ctl.compute(home_state(), target(0.01, lin=(0.1, 0.0, 0.0)), Wrench(), DT)
    assert ctl.counters.twist_clipped == 1


def test_legitimate_twist_is_applied_as_sent():
    ctl = controller()
    ctl.compute(home_state(), target(0.01, lin=(0.44, 0.0, 0.0), ang=(0.0, 1.9, 0.0)), Wrench(), DT)
    assert not ctl.holding and ctl.counters.twist_clipped == 0
    np.testing.assert_allclose(ctl.tick_buffer[kern.C_VD : kern.C_VD + 6], [0.44, 0, 0, 0, 1.9, 0])


# ------------------------------------------------------------------ full K


def test_full_stiffness_must_be_symmetric_psd():
    tol = SafetyConfig().symmetry_tolerance
    assert check_stiffness(np.diag([500.0] * 3 + [20.0] * 3), tol)
    asym = np.diag([500.0] * 6)
    asym[0, 1] = 10.0
    assert not check_stiffness(asym, tol)
    indefinite = np.diag([500.0, 500.0, -1.0, 20.0, 20.0, 20.0])
    assert not check_stiffness(indefinite, tol)
    ctl = controller(stiffness="learned")
    ctl.compute(home_state(), target(0.01), Wrench(), DT)
    for bad in (asym, indefinite):
        ctl.compute(home_state(), raw(0.01, stiffness=bad.ravel().tolist()), Wrench(), DT)
        assert ctl.holding and ctl.diagnostics().rejection == "STIFFNESS"
    c = ctl.counters
    assert c.target_stiffness == 2 and c.targets_rejected == 2


def test_absurd_finite_stiffness_is_rejected_not_raised():
    """Found by `impact bench safety`'s fuzz: entries near the float limit overflow K + K^T and
    LAPACK does not converge; that raised out of the control loop and stopped the node."""
    ctl = controller(stiffness="learned")
    ctl.compute(home_state(), target(0.01), Wrench(), DT)
    for bad in (np.full((6, 6), 1e300), np.eye(6) * 1e13):
        tau = ctl.compute(home_state(), raw(0.01, stiffness=bad.ravel().tolist()), Wrench(), DT)
        assert np.all(np.isfinite(tau)) and ctl.holding and ctl.diagnostics().rejection == "STIFFNESS"
    assert ctl.counters.target_stiffness == 2


def test_huge_stiffness_is_clamped_to_the_bounds_and_counted():
    ctl = controller(stiffness="learned")
    ctl.compute(home_state(), target(0.01, stiffness=1e9 * np.eye(6)), Wrench(), DT)
    d = ctl.diagnostics()
    assert not d.holding and d.counters.stiffness_clamped == 1 and not d.ignored_fields
    np.testing.assert_allclose(d.stiffness, np.diag([1000.0] * 3 + [30.0] * 3), rtol=1e-9)


def test_clamp_keeps_coupled_stiffness_psd_within_the_bounds():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.normal(size=(6, 6)) * rng.uniform(1.0, 1e5)
        k = a @ a.T
        out, changed = clamp_stiffness(k, 1000.0, 30.0)
        assert changed == (np.linalg.eigvalsh(k[:3, :3]).max() > 1000.0 or np.linalg.eigvalsh(k[3:, 3:]).max() > 30.0)
        assert np.allclose(out, out.T)
        assert np.linalg.eigvalsh(out).min() >= -1e-9 * max(1.0, np.abs(out).max())
        assert np.linalg.eigvalsh(out[:3, :3]).max() <= 1000.0 * (1 + 1e-9)
        assert np.linalg.eigvalsh(out[3:, 3:]).max() <= 30.0 * (1 + 1e-9)
    k = np.diag([300.0, 400.0, 500.0, 10.0, 20.0, 25.0])
    out, changed = clamp_stiffness(k, 1000.0, 30.0)
    assert not changed and np.array_equal(out, k)  # inside the bounds: as sent


# ------------------------------------------------------------------ ignored fields


@pytest.mark.parametrize("law", ["adaptive", "low", "high"])
def test_fields_a_law_ignores_are_counted_and_flagged(law):
    ctl = controller(stiffness=law)
    ctl.compute(home_state(), target(0.01, k_st=800.0), Wrench(), DT)
    d = ctl.diagnostics()
    assert d.ignored_fields and d.counters.ignored_fields == 1 and not d.holding
    ctl.compute(home_state(), target(0.01, stiffness=500.0 * np.eye(6)), Wrench(), DT)
    assert ctl.counters.ignored_fields == 2 and ctl.counters.stiffness_clamped == 0
    ctl.compute(home_state(), target(0.01), Wrench(), DT)
    assert not ctl.diagnostics().ignored_fields and ctl.counters.ignored_fields == 2


def test_learned_law_reads_both_fields():
    assert LearnedStiffness.uses_k_st and LearnedStiffness.uses_stiffness
    for cls in (SelfTuningStiffness, FixedStiffness):
        assert not cls.uses_k_st and not cls.uses_stiffness
    ctl = controller(stiffness="learned")
    ctl.compute(home_state(), target(0.01, k_st=800.0), Wrench(), DT)
    assert not ctl.diagnostics().ignored_fields and ctl.counters.ignored_fields == 0


# ------------------------------------------------------------------ resume rule


def test_hold_ends_only_on_a_target_within_the_jump_limits_of_the_held_pose():
    ctl = controller()
    first = target(0.0)
    ctl.compute(home_state(), first, Wrench(), DT)
    ctl.compute(home_state(), target(0.0, lin=(5.0, 0.0, 0.0)), Wrench(), DT)
    assert ctl.holding
    text = ctl.diagnostics().waiting_for
    x, y, z = first.pose.position
    assert f"within 0.100 m and 0.50 rad of the held pose ({x:.3f}, {y:.3f}, {z:.3f})" in text
    ctl.compute(home_state(), target(0.15), Wrench(), DT)  # the client moved on: 15 cm from the held pose
    assert ctl.holding and ctl.diagnostics().rejection == "JUMP"
    ctl.compute(home_state(), target(0.05), Wrench(), DT)
    assert not ctl.holding and ctl.diagnostics().waiting_for == ""


def _spin(ctl, tgt, dq, ticks):
    """`ticks` ticks at the home pose with joint speeds `dq` (synthetic), the same target object."""
    for i in range(ticks):
        ctl.compute(home_state(dq, i * DT), tgt, Wrench(), DT)


def test_joint_speed_reflex_holds_where_it_fired_and_latches():
    ctl = controller()
    tgt = target(0.03, lin=(0.2, 0.0, 0.0))
    ctl.compute(home_state(), tgt, Wrench(), DT)
    fast = np.zeros(7)
    fast[3] = 3.0  # the elbow above its 2.175 rad/s
    _spin(ctl, tgt, fast, 3)
    assert not ctl.holding  # low-passed: a few ticks are not a reflex yet
    _spin(ctl, tgt, fast, 40)
    d = ctl.diagnostics()
    assert d.holding and d.rejection == "JOINT_SPEED" and d.counters.joint_speed_reflex == 1
    np.testing.assert_allclose(ctl.desired_position, HOME.position)  # where it fired, not the target
    np.testing.assert_allclose(ctl.tick_buffer[kern.C_VD : kern.C_VD + 6], 0.0)
    assert ctl.tick_buffer[kern.C_BRAKE] == 1.0 and ctl.reflex_latched
    assert "all speeds below 10% of their limits for 0.20 s" in d.waiting_for
    during = target(0.01)
    ctl.compute(home_state(fast), during, Wrench(), DT)  # arrives while latched
    _spin(ctl, during, np.zeros(7), 300)  # at rest long enough: unlatched
    assert not ctl.reflex_latched and ctl.holding  # the target that came during the latch did not slip through
    assert ctl.tick_buffer[kern.C_BRAKE] == 1.0  # still braking while it holds
    ctl.compute(home_state(), target(0.01), Wrench(), DT)
    assert not ctl.holding and ctl.counters.joint_speed_reflex == 1
    assert ctl.tick_buffer[kern.C_BRAKE] == 0.0


def test_tcp_speed_reflex_and_reflexes_off():
    dq = np.linalg.pinv(MODEL.jacobian(SPEC.q_home))[:, 0] * 2.0  # TCP at 2 m/s along x
    ctl = controller(SafetyConfig(max_joint_speed_scale=0.0))
    tgt = target(0.01)
    _spin(ctl, tgt, dq, 60)
    assert ctl.holding and ctl.diagnostics().rejection == "SPEED" and ctl.counters.speed_reflex == 1
    off = controller(SafetyConfig(max_tcp_speed=0.0, max_joint_speed_scale=0.0))
    assert off.tick_buffer[kern.C_REFLEX] == 0.0
    _spin(off, tgt, dq * 5.0, 60)
    assert not off.holding


def test_reflex_brings_a_spinning_arm_to_rest_on_the_plant():
    plant = Plant(SPEC.q_home, friction=0.0)
    plant.dq[:] = [0.0, 0.0, 6.0, 0.0, 0.0, 0.0, 0.0]  # elbow self-motion far above its limit
    ctl = controller()
    peak = np.zeros(3)  # max |dq| in [0.1, 0.5), [0.5, 1.0), [1.0, 1.5) s
    for i in range(1500):
        st = plant.state()
        plant.step(ctl.compute(st, None, Wrench(), DT).copy())
        if i >= 100:
            w = (i - 500) // 500 + 1
            peak[w] = max(peak[w], float(np.abs(plant.dq).max()))
    assert ctl.counters.joint_speed_reflex == 1 and ctl.holding
    assert peak[0] < 2.175 and peak[1] < 0.2 and peak[2] < 0.1 and peak[2] < peak[1]  # braked: settling, no runaway


# ------------------------------------------------------------------ Algorithm 1's basis


def test_update_refuses_nonfinite_input_and_changes_nothing():
    law = SelfTuningStiffness()
    law.update((0.4, 0.0, 0.4), (0.0, 0.0, 0.0), Z6[:3], 0.0, DT)
    before = law.s.copy()
    for bad in ((math.inf, 0.0, 0.4), (math.nan, 0.0, 0.4)):
        with pytest.raises(ValueError, match="xd must be finite"):
            law.update(bad, (0.0, 0.0, 0.0), Z6[:3], 0.0, DT)
    with pytest.raises(ValueError, match="e must be finite"):
        law.update((0.4, 0.0, 0.4), (math.nan, 0.0, 0.0), Z6[:3], 0.0, DT)
    assert np.array_equal(law.s, before, equal_nan=True)


@pytest.mark.parametrize("cls", [SelfTuningStiffness, LearnedStiffness])
def test_reset_and_restart_reinitialise_a_nonfinite_basis(cls):
    for method in ("reset", "restart"):
        law = cls()
        law.s[kern.L_P : kern.L_P + 9] = math.nan
        law.reset() if method == "reset" else law.restart((0.4, 0.0, 0.4))
        np.testing.assert_array_equal(law.basis(), np.eye(3))


def test_compiled_step_ignores_a_nonfinite_target_and_error():
    law = SelfTuningStiffness()
    law.update((0.4, 0.0, 0.4), (0.0, 0.0, 0.0), Z6[:3], 0.0, DT)
    law.update((0.41, 0.0, 0.4), (0.06, 0.0, 0.0), Z6[:3], 0.0, DT)
    k, basis = law.k_st, law.basis()
    assert k > law.k_min
    law._compiled_update((math.inf, 0.0, 0.4), (0.0, 0.0, 0.0), Z6[:3], 0.0, DT)
    law._compiled_update((0.42, 0.0, 0.4), (math.nan, 0.0, 0.0), Z6[:3], 0.0, DT)
    law._compiled_update((0.43, 0.0, 0.4), (0.06, 0.0, 0.0), Z6[:3], math.inf, DT)
    np.testing.assert_allclose(law.basis(), basis)  # every step was along +x: the same, finite basis
    assert np.all(np.isfinite(law.s[kern.L_XDP : kern.L_XDP + 3]))
    assert law.k_st == k  # explicit guard: no NaN/inf input changes k_st
    learned = LearnedStiffness()
    learned.s[kern.L_KCMD] = math.nan
    learned.update((0.4, 0.0, 0.4), (0.0, 0.0, 0.0), Z6[:3], 0.0, DT)
    assert learned.k_st == learned.k_min


# ------------------------------------------------------------------ config


def test_envelope_config_keys_are_validated():
    cfg = parse_config({"safety": {"max_twist_linear": 0.6, "twist_clip_linear": 0.3, "max_tcp_speed": 1.0}})
    assert cfg.safety.max_twist_linear == 0.6 and cfg.safety.twist_clip_linear == 0.3
    with pytest.raises(ConfigError, match="must not exceed"):
        parse_config({"safety": {"twist_clip_linear": 2.0}})
    with pytest.raises(ConfigError, match="max_tcp_speed must be a finite number >= 0"):
        parse_config({"safety": {"max_tcp_speed": -1.0}})
    with pytest.raises(ConfigError, match="reflex_rest_fraction"):
        parse_config({"safety": {"reflex_rest_fraction": 0.0}})
    with pytest.raises(ConfigError, match=r"valid keys: .*max_twist_angular"):
        parse_config({"safety": {"max_twist": 1.0}})


# ------------------------------------------------------------------ MuJoCo


def _mujoco_attack(lin, stiffness=None, law="adaptive", shift=0.0, seconds=2.0):
    """Targets at 50 Hz on the held pose (+ shift in x), with twist `lin`; returns the max
    offset from the commanded pose and speed over the last second, and the controller."""
    from impact_hal.config import load_config
    from impact_hal.control import ControlLoop

    cfg = load_config("configs/mujoco_wipe.toml")
    from impact_hal.backends.mujoco import MujocoRobot

    robot = MujocoRobot(scene="wipe", cameras=(), render=False)
    with robot:
        robot.reset(0)
        ctl = build_controller(robot.spec, dataclasses.replace(cfg.controller, stiffness=law), cfg.safety)
        loop = ControlLoop(robot, ctl)
        s0 = robot.arm.read()
        loop.set_target(ImpedanceTarget(s0.tcp_pose, s0.stamp))
        loop.run(duration=0.5)
        goal = Pose(s0.tcp_pose.position + np.array([shift, 0.0, 0.0]), s0.tcp_pose.quaternion)

        def provider(st):
            if loop.ticks % 20:
                return None
            return ImpedanceTarget(goal, st.stamp, Twist(np.array(lin, float)), stiffness=stiffness)

        loop.target_provider = provider
        late = []
        n = round(seconds / DT)
        for i in range(n):
            loop.step()
            st = loop.last_state
            if i >= n - 1000:
                late.append(
                    (
                        float(np.linalg.norm(st.tcp_pose.position - goal.position)),
                        float(np.linalg.norm(st.tcp_twist.linear)),
                    )
                )
    a = np.array(late)
    return float(a[:, 0].max()), float(a[:, 1].max()), ctl


@pytest.mark.mujoco
@pytest.mark.parametrize("speed", [1.0, 100.0])
def test_sustained_twist_on_mujoco_ends_held_near_the_pose(speed):
    pytest.importorskip("mujoco")
    offset, v, ctl = _mujoco_attack((speed, 0.0, 0.0))
    assert ctl.holding and ctl.counters.target_twist > 50
    assert offset < 0.01 and v < 0.25


@pytest.mark.mujoco
def test_huge_full_stiffness_on_mujoco_is_clamped_and_stable():
    pytest.importorskip("mujoco")
    offset, v, ctl = _mujoco_attack((0.0, 0.0, 0.0), stiffness=1e9 * np.eye(6), law="learned", shift=0.05)
    assert not ctl.holding and ctl.counters.stiffness_clamped > 50 and ctl.counters.torque_saturated == 0
    assert offset < 0.01 and v < 0.25


@pytest.mark.slow
@pytest.mark.mujoco
def test_seed22_wipe_runaway_is_stopped_by_the_joint_speed_reflex():
    """The runaway found earlier (adaptive law, wipe, seed 22: 9 m/s, 49 rad/s, no check fired)."""
    pytest.importorskip("mujoco")
    from impact_hal.config import create_robot, load_config
    from impact_hal.tasks.episode import run_episode

    cfg = load_config("configs/tasks/wipe.toml")
    robot = create_robot(cfg)
    peak = {"v": 0.0, "dq": 0.0}

    def on_tick(ctl, st, f):
        peak["v"] = max(peak["v"], float(np.linalg.norm(st.tcp_twist.linear)))
        peak["dq"] = max(peak["dq"], float(np.abs(st.dq).max()))

    with robot:
        run_episode(robot, "adaptive", "wipe", 22, safety=cfg.safety, controller_config=cfg.controller, on_tick=on_tick)
    assert peak["v"] < 1.0 and peak["dq"] < 4.0


def test_a_target_that_breaks_a_check_is_refused_not_raised(monkeypatch: pytest.MonkeyPatch):
    """Belt and braces: any exception while checking a new target refuses it and holds."""
    import impact_hal.control.impedance as imp

    ctl = controller(stiffness="learned")
    ctl.compute(home_state(), target(0.01), Wrench(), DT)

    def broken(*_a, **_k):
        raise FloatingPointError("a check that fails on this input")

    monkeypatch.setattr(imp, "check_stiffness", broken)
    tau = ctl.compute(home_state(), raw(0.01, stiffness=np.eye(6).ravel().tolist()), Wrench(), DT)
    assert np.all(np.isfinite(tau)) and ctl.holding and ctl.diagnostics().rejection == "INVALID"
    assert ctl.counters.target_invalid == 1
    ctl.compute(home_state(), target(0.01), Wrench(), DT)  # the next good target resumes
    assert not ctl.holding
