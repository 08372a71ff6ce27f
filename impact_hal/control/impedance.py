"""Cartesian impedance controller (paper eqs. 1-3) with the stiffness law as a strategy.

    F_c   = K_c e + D_c de,                e = [x_d - x_a; log(R_d R_a^T)],  de = twist_d - twist_a
    tau   = J^T F_c + N^T tau_0 + C(q, dq) dq,  N^T = I - J^T Jbar^T,  Jbar = M^-1 J^T Lambda,
    tau_0 = K_null (q_home - q) - D_null dq,    Lambda = (J M^-1 J^T)^-1 (dynamically consistent)

with D_null = 2 sqrt(K_null) (K_null = `ControllerConfig.nullspace_stiffness`),

all in the base frame, J LOCAL_WORLD_ALIGNED at the TCP. Gravity is not included: FCI and the
simulated backends add g(q). The actual pose and twist are the `ArmState`'s (what the backend
measures, and what the recorder stores); J, M and C come from the Pinocchio model.

Hot path (one `compute` per 1 kHz tick): two Pinocchio calls and one compiled call.
`computeAllTerms` on a zero-gravity copy of the model gives M, C dq (its `nle`, since g = 0) and
the joint Jacobians, `getFrameJacobian` the TCP Jacobian; then `_kernel.tick` (numba) does the
rest on the controller's buffer and the law's state, records with named fields
(`_kernel.CONTROLLER`, `_kernel.LAW`; here `self._buf.xd`, `self._buf.dt`, ... name the same
memory): the pose and twist errors, the stiffness law's step (Algorithm 1 for the built-in
laws), error clipping, F_c, the posture torque, the null-space projection from Cholesky
factorisations of M and J M^-1 J^T + mu I (`mu` = `singular_damping` regularises Lambda near
singularities), J^T (F_c + lambda) and the torque limiter, into preallocated buffers. `data.M`
and `data.nle` are read through live views (eigenpy maps the Eigen storage), never copied; the
state goes in as the ArmState's own block when the backend built it with `ArmState._from_engine`
(one copy otherwise). Only a new target object (50 Hz, not 1 kHz) runs Python checks
(`TargetGuard`). Nothing per tick builds a dataclass: `diagnostics()` builds the frozen snapshot
on demand, at the publishing rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from impact_hal import geometry
from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import _kernel as kern
from impact_hal.control.safety import (
    Counters,
    Rejection,
    SafetyCounters,
    TargetGuard,
    check_stiffness,
    clamp_stiffness,
    clip_error,
    clip_twist,
    count_torque_flags,
)
from impact_hal.control.stiffness import FixedStiffness, StiffnessLaw
from impact_hal.model import RobotModel
from impact_hal.types import ArmState, ImpedanceTarget, RobotSpec, Wrench

__all__ = ["CartesianImpedanceController", "ControlDiagnostics", "orientation_error_quat"]


@dataclass(frozen=True, slots=True)
class ControlDiagnostics:
    """What the controller did on its last tick, for the monitor and the recorder.

    `stiffness`/`damping` are K_c and D_c (6x6), `basis` U (3x3, columns p, u2, u3), `error`
    the (clipped) pose error e that drives F_c, `wrench` F_c = K_c e + D_c de (base frame),
    `torque` the command sent. `holding` is True while the controller holds the last safe
    target at k_min (or, after a speed reflex, the pose where it fired); `rejection` says why the
    last rejected target was refused or the last hold began; `waiting_for` says what ends the
    hold (docs/safety.md). `ignored_fields`: the last accepted target carried a k_st or a full K
    that the active law does not read.
    """

    stamp: float
    law: str
    k_st: float
    stiffness: np.ndarray
    damping: np.ndarray
    basis: np.ndarray
    error: np.ndarray
    wrench: np.ndarray
    torque: np.ndarray
    x_err: float
    holding: bool
    rejection: str
    counters: SafetyCounters
    tank_energy: float | None = None
    ignored_fields: bool = False  # the last accepted target carried k_st or K that the active law ignores
    waiting_for: str = ""  # while holding: what ends the hold, in one sentence; "" while tracking


def orientation_error_quat(qd: tuple[float, ...] | list[float], qa: tuple[float, ...] | list[float]) -> list[float]:
    """log(R_d R_a^T) as a base-frame rotation vector, from (x, y, z, w) quaternions: the
    compiled tick's map (`_kernel.quat_error`), the same as `geometry.orientation_error`."""
    x1, y1, z1, w1 = (float(v) for v in qd)
    x2, y2, z2, w2 = (float(v) for v in qa)
    return list(kern.quat_error(x1, y1, z1, w1, x2, y2, z2, w2))


_ZERO6 = (0.0,) * 6
_OK = Rejection.NONE
_REFLEX_FLAGS = kern.F_SPEED | kern.F_JSPEED


def _floats(value: Any, n: int) -> list[float]:
    """`n` floats from an array-like (raises ValueError on a wrong size)."""
    if type(value) is np.ndarray and value.ndim == 1 and value.dtype.kind == "f":
        out = value.tolist()  # the common case (validated messages): no conversion
        if len(out) != n:
            raise ValueError(f"expected {n} numbers, got {len(out)}")
        return out
    a = np.asarray(value, dtype=np.float64).ravel()
    if a.shape != (n,):
        raise ValueError(f"expected {n} numbers, got shape {a.shape}")
    return a.tolist()


class CartesianImpedanceController:
    """tau = J^T (K_c e + D_c de) + N^T tau_0 + C dq, with safety; see the module docstring.

    `compute(state, target, f_ext, dt)` returns the joint torque command (gravity excluded) in
    an internal buffer that is overwritten by the next call: copy it to keep it. `target` is an
    `ImpedanceTarget` or any object with the same attributes (raw, unvalidated messages are
    checked number by number); None holds the pose of the first tick. A new target object is
    checked once, when it first arrives; a rejected one makes the controller hold the last safe
    target at k_min (a `FixedStiffness` diag(k_min x3, k_rot x3)) until a target passes again,
    after which the stiffness law starts over from its initial state. A speed reflex (the TCP or
    a joint faster than its limit, checked inside the compiled tick) holds at k_min where it
    fired, with no feed-forward twist, braking (joint damping in place of the C dq feed-forward)
    until a target ends it; it latches until every speed has stayed below
    `reflex_rest_fraction` of its limit for `reflex_rest_time`, and only a target that arrives
    after that may end it. The envelope: docs/safety.md.
    """

    def __init__(
        self,
        model: RobotModel,
        spec: RobotSpec,
        stiffness: StiffnessLaw,
        config: ControllerConfig | None = None,
        safety: SafetyConfig | None = None,
        *,
        error_clip: Literal["norm", "axis"] = "norm",
        target_timeout: float | None = None,
        singular_damping: float = 1e-6,
    ) -> None:
        import pinocchio as pin  # the model's dependency; imported lazily as in impact_hal.model

        config = config or ControllerConfig()
        safety = safety or SafetyConfig()
        if model.nq != spec.dof:
            raise ValueError(f"model has {model.nq} joints, spec {spec.dof}")
        if error_clip not in ("norm", "axis"):
            raise ValueError(f"error_clip must be 'norm' or 'axis', got {error_clip!r}")
        self._pin = pin
        self._pmodel = pin.Model(model.model)
        self._pmodel.gravity = pin.Motion.Zero()  # so nle = C(q, dq) dq: gravity is the backend's job
        self._pdata = self._pmodel.createData()
        self._fid = self._pmodel.getFrameId(model.tcp_frame)
        self._lwa = pin.LOCAL_WORLD_ALIGNED
        self.spec = spec
        self.config = config
        self.safety = safety
        self.law = stiffness
        self.hold_law = FixedStiffness.isotropic(config.k_min, config.k_rot, config.zeta)
        self.error_clip = error_clip
        self.target_timeout = target_timeout
        self.singular_damping = float(singular_damping)
        self._max_pos_err = safety.max_position_error
        self._max_rot_err = safety.max_orientation_error
        self._guard = TargetGuard(safety)
        self._twist_clip = (float(safety.twist_clip_linear), float(safety.twist_clip_angular))
        self._k_bounds = (float(config.k_max), float(safety.max_rotational_stiffness))
        self._sym_tol = float(safety.symmetry_tolerance)
        self._rest_fraction = float(safety.reflex_rest_fraction)
        self._rest_time = float(safety.reflex_rest_time)
        self._counters = Counters()
        self._k_null = float(config.nullspace_stiffness)
        self._d_null = 2.0 * math.sqrt(self._k_null)
        n = spec.dof
        if n > kern.NMAX:
            raise ValueError(f"the compiled controller supports up to {kern.NMAX} joints, spec has {n}")
        self._n = n
        tau_max = np.asarray(spec.tau_max, dtype=np.float64)
        if tau_max.shape != (n,) or not np.all(tau_max > 0.0):
            raise ValueError("tau_max must be positive, one per joint")
        if not safety.torque_rate_limit > 0.0:
            raise ValueError(f"torque_rate_limit must be > 0, got {safety.torque_rate_limit}")
        self._c = np.zeros(kern.C_SIZE)  # the compiled tick's buffer (layout `_kernel.CONTROLLER`)
        self._c_view = self._c.view()
        self._c_view.flags.writeable = False
        c = self._buf = kern.views(self._c, kern.CONTROLLER)  # its fields by name (numpy views)
        c.k_null[0] = self._k_null
        c.d_null[0] = self._d_null
        c.max_pos_err[0] = self._max_pos_err
        c.max_rot_err[0] = self._max_rot_err
        c.clip_norm[0] = 1.0 if error_clip == "norm" else 0.0
        c.tau_rate[0] = safety.torque_rate_limit
        c.mu[0] = self.singular_damping
        c.q_home[:n] = spec.q_home
        c.tau_max[:n] = tau_max
        qd_max = np.asarray(spec.dq_max, dtype=np.float64) * safety.max_joint_speed_scale
        c.inv_v_max[0] = 1.0 / safety.max_tcp_speed if safety.max_tcp_speed > 0.0 else 0.0
        c.inv_w_max[0] = 1.0 / safety.max_tcp_angular_speed if safety.max_tcp_angular_speed > 0.0 else 0.0
        if safety.max_joint_speed_scale > 0.0:
            c.inv_qd_max[:n] = 1.0 / qd_max
        c.reflex_tau[0] = safety.reflex_filter_time
        c.d_brake[:n] = safety.reflex_brake_scale * tau_max / np.asarray(spec.dq_max)
        c.reflex[0] = 1.0 if c.inv_v_max[0] or c.inv_w_max[0] or safety.max_joint_speed_scale > 0.0 else 0.0
        self._tau = c.tau[:n]  # the command: a view, overwritten every tick
        self._target_block = self._c[kern.C_XD : kern.C_VD + 6]  # [x_d, q_d, v_d]: contiguous, written at once
        self._dt = math.nan
        self._law_skipped = False  # mirrors c[C_SKIPLAW], so the tick need not read it back
        self._nblk = 3 * n + 13
        self._stage = np.zeros(self._nblk)  # the state block of an ArmState not built by a backend
        self._stage_ro = self._stage.view()
        self._stage_ro.setflags(write=False)
        self._zero3 = np.zeros(3)
        self._zero3.setflags(write=False)
        self._tick = kern.tick
        # Live views of Pinocchio's data.M and data.nle (eigenpy returns arrays that map the Eigen
        # storage; neither is reallocated while the sizes stay the same): no copy per tick.
        pin.computeAllTerms(self._pmodel, self._pdata, spec.q_home, np.zeros(n))
        self._m = self._pdata.M
        self._nle = self._pdata.nle
        self._warm_up()
        self.reset()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache: ~0.5 s) the kernels now, on scratch buffers, so
        that the first tick does not take that long: on FCI it would break the 1 kHz deadline."""
        n, st = self._n, self._stage
        st[:] = 0.0
        st[:n] = self.spec.q_home
        st[3 * n + 6] = 1.0  # a unit quaternion
        jac = self._pin.getFrameJacobian(self._pmodel, self._pdata, self._fid, self._lwa)
        c = self._c.copy()
        named = kern.views(c, kern.CONTROLLER)
        named.qd[3] = 1.0
        named.dt[0] = 1e-3
        law = self.law.s.copy()
        kind = kern.LAW_ADAPTIVE if self.law.kernel_kind == kern.LAW_EXTERNAL else self.law.kernel_kind
        kern.views(law, kern.LAW).kind[0] = kind
        kern.tick(self._stage_ro, self._m, self._nle, jac, self._zero3, c, law)
        if self.law.kernel_kind == kern.LAW_EXTERNAL:
            kern.errors(self._stage_ro, self._zero3, c)

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget targets, counters and the last command; the next tick holds its current pose."""
        self.law.reset()
        c = self._buf
        c.tau_prev[: self._n] = 0.0  # the limiter ramps from zero
        self._counters.reset()
        self._target_obj: object = None
        self._xd: tuple[float, ...] | None = None  # desired position (tuple: its identity marks a new P)
        self._qd: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)
        self._vd: tuple[float, ...] = (0.0,) * 6
        self._active: StiffnessLaw = self.hold_law
        self._holding = False
        self._idle = True  # no target accepted yet
        self._tstamp = 0.0  # stamp of the accepted target (for target_timeout)
        self._rejection = Rejection.NONE
        self._reflex = False  # a speed reflex hold is latched (no target may end it yet)
        self._rest = 0.0  # s the speeds have stayed below the rest fraction during a reflex hold
        self._ignored = False  # the last accepted target carried a field the active law ignores
        c.speed[0] = c.joint_speed[0] = c.brake[0] = 0.0
        for v in (c.xd, c.qd, c.vd, c.e, c.de, c.f_c, c.lam):
            v[:] = 0.0
        c.qd[3] = 1.0
        c.x_err[0] = 0.0
        self._stamp = 0.0
        self._tau[:] = 0.0

    @property
    def holding(self) -> bool:
        """True while a rejected (or stale) target or a speed reflex makes the controller hold at k_min."""
        return self._holding

    @property
    def reflex_latched(self) -> bool:
        """True while a speed reflex hold cannot end yet (the speeds have not rested long enough)."""
        return self._reflex

    @property
    def waiting_for(self) -> str:
        """While holding: one sentence saying what ends the hold; "" while tracking."""
        if not self._holding or self._xd is None:
            return ""
        x, y, z = self._xd
        g = self._guard
        text = (
            f"a new target within {g.max_jump:.3f} m and {g.max_rot_jump:.2f} rad of the held pose "
            f"({x:.3f}, {y:.3f}, {z:.3f}), inside the workspace, with a twist of at most "
            f"{g.max_twist_linear:.2f} m/s and {g.max_twist_angular:.2f} rad/s"
        )
        if self._reflex:
            ratio = float(max(self._buf.speed[0], self._buf.joint_speed[0]))
            text = (
                f"all speeds below {self._rest_fraction:.0%} of their limits for {self._rest_time:.2f} s "
                f"(now {ratio:.2f} of a limit, {self._rest:.2f} s so far), then {text}"
            )
        return text

    @property
    def k_st(self) -> float:
        return self._active.k_st

    @property
    def active_law(self) -> StiffnessLaw:
        """The law the last tick applied: the configured one, or the k_min hold law while holding."""
        return self._active

    @property
    def tick_buffer(self) -> np.ndarray:
        """A read-only view of the compiled tick's buffer, flat float64 in the layout
        `_kernel.CONTROLLER` (the target block, ||X_err||, ...: `kern.views(buffer, kern.CONTROLLER)`
        names its fields, the `_kernel.C_*` offsets index it), for per-tick observers such as the
        telemetry recorder."""
        return self._c_view

    @property
    def x_err(self) -> float:
        """||X_err|| (m) of the last tick, before clipping: what the stiffness law saw."""
        return float(self._buf.x_err[0])

    @property
    def counters(self) -> SafetyCounters:
        return self._counters.snapshot()

    @property
    def desired_position(self) -> tuple[float, ...] | None:
        return self._xd

    # ---------------------------------------------------------------- targets

    def _set_target(self, xd: tuple[float, ...], qd: tuple[float, ...], vd: tuple[float, ...]) -> None:
        """The target the tick tracks (Python copies for the checks, the kernel's x_d, q_d, v_d)."""
        self._xd, self._qd, self._vd = xd, qd, vd
        self._target_block[:] = xd + qd + vd  # contiguous in the layout: one conversion

    def _hold(self, why: Rejection) -> None:
        self._rejection = why
        self._holding = True
        self._active = self.hold_law
        self._vd = (0.0,) * 6
        self._buf.vd[:] = 0.0

    def _new_target(self, target: Any, pa: list[float], qa: list[float]) -> None:
        """Check a newly arrived target once; accept it or hold (rare path, not every tick)."""
        self._target_obj = target
        if target is None:
            return
        c = self._counters
        try:
            if type(target) is ImpedanceTarget:  # validated shapes and dtypes (values still checked)
                pose, tw = target.pose, target.twist
                pos, quat = pose.position.tolist(), pose.quaternion.tolist()
                twist = tw.linear.tolist() + tw.angular.tolist()
                k_st, stiff = target.k_st, target.stiffness
            else:  # anything duck-typed: raw arrays, lists, decoded wire messages
                pose = target.pose
                pos = _floats(pose.position, 3)
                quat = _floats(pose.quaternion, 4)
                tw = getattr(target, "twist", None)
                twist = _ZERO6 if tw is None else _floats(tw.linear, 3) + _floats(tw.angular, 3)
                k_st = getattr(target, "k_st", None)
                stiff = getattr(target, "stiffness", None)
            if k_st is not None:
                k_st = float(k_st)
            stiff_l = None if stiff is None else _floats(stiff, 36)
        except (AttributeError, TypeError, ValueError):
            c.target_invalid += 1
            self._hold(Rejection.INVALID)
            return
        ref_p = self._xd if self._xd is not None else pa
        ref_q = self._qd if self._xd is not None else qa
        if self._reflex:  # a latched speed reflex: no target ends it, not even one that arrived during it
            return
        why = self._guard.check(pos, quat, twist, ref_p, ref_q, k_st, stiff_l)
        k_full = None
        if why is _OK and stiff_l is not None:
            k_full = np.array(stiff_l).reshape(6, 6)
            if not check_stiffness(k_full, self._sym_tol):
                why = Rejection.STIFFNESS
        if why is not _OK:
            if why is Rejection.NONFINITE:
                c.target_nonfinite += 1
            elif why is Rejection.JUMP:
                c.target_jump += 1
            elif why is Rejection.WORKSPACE:
                c.target_workspace += 1
            elif why is Rejection.TWIST:
                c.target_twist += 1
            elif why is Rejection.STIFFNESS:
                c.target_stiffness += 1
            else:
                c.target_invalid += 1
            if self._xd is None:  # nothing accepted yet: hold where the arm is
                self._set_target(tuple(pa), tuple(qa), self._vd)
            self._hold(why)
            return
        stamp = getattr(target, "stamp", None)
        if self.target_timeout is not None and (stamp is None or not math.isfinite(stamp)):
            c.target_invalid += 1  # freshness cannot be checked
            self._hold(Rejection.INVALID)
            return
        self._tstamp = 0.0 if stamp is None else float(stamp)
        qx, qy, qz, qw = quat
        qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        xd_prev = self._xd if self._xd is not None else tuple(pa)  # before any target: where the arm is
        twist = list(twist)
        if clip_twist(twist, *self._twist_clip):
            c.twist_clipped += 1
        law = self.law
        self._ignored = (k_st is not None and not law.uses_k_st) or (k_full is not None and not law.uses_stiffness)
        if self._ignored:
            c.ignored_fields += 1
        if k_full is not None and law.uses_stiffness:
            k_full, clamped = clamp_stiffness(k_full, *self._k_bounds)
            if clamped:
                c.stiffness_clamped += 1
        self._set_target(tuple(pos), (qx / qn, qy / qn, qz / qn, qw / qn), tuple(twist))
        if self._holding or self._idle:
            law.restart(xd_prev)  # from the law's initial state (k_min), after a hold or at start
        self._holding = False
        self._idle = False
        self._buf.brake[0] = 0.0
        self._active = law
        law.on_target(self._xd, k_st, k_full)

    # ---------------------------------------------------------------- hot path

    def compute(self, state: ArmState, target: Any, f_ext: Wrench | None, dt: float) -> np.ndarray:
        """One control tick: the torque command (gravity excluded) for `state` and `target`."""
        if target is not self._target_obj:
            pose = state.tcp_pose
            try:
                self._new_target(target, pose.position.tolist(), pose.quaternion.tolist())
            except Exception:  # whatever a target holds, a check that fails on it refuses it: never the loop
                self._target_obj = target
                self._counters.target_invalid += 1
                if self._xd is None:
                    self._set_target(tuple(pose.position.tolist()), tuple(pose.quaternion.tolist()), self._vd)
                self._hold(Rejection.INVALID)
        if self._xd is None:  # no target yet: hold the first pose seen
            pose = state.tcp_pose
            self._set_target(tuple(pose.position.tolist()), tuple(pose.quaternion.tolist()), self._vd)
        c = self._counters
        if self._holding:
            c.hold_ticks += 1
        elif self.target_timeout is not None and not self._idle and state.stamp - self._tstamp > self.target_timeout:
            c.target_stale += 1
            self._hold(Rejection.STALE)
        law = self._active
        q = state.q
        dq = state.dq
        pin = self._pin
        pm, pd = self._pmodel, self._pdata
        pin.computeAllTerms(pm, pd, q, dq)
        jac = pin.getFrameJacobian(pm, pd, self._fid, self._lwa)
        blk = q.base
        if blk is None or blk.shape[0] != self._nblk or dq.base is not blk or state.tcp_twist.angular.base is not blk:
            blk = self._staged(state)
        force = self._zero3 if f_ext is None else f_ext.force
        if dt != self._dt:
            self._buf.dt[0] = self._dt = dt
        if law.kernel_kind == kern.LAW_EXTERNAL:
            self._python_law_step(law, blk, force, dt)
        elif self._law_skipped:  # the last tick ran a Python law: the compiled step runs again
            self._buf.skip_law[0] = 0.0
            self._law_skipped = False
        flags = self._tick(blk, self._m, self._nle, jac, force, self._c, law.s)
        if flags:
            count_torque_flags(c, flags)
            if flags & kern.F_NONFINITE and not self._holding:
                self._hold(Rejection.NONFINITE_TORQUE)
            if flags & _REFLEX_FLAGS and not self._reflex:
                self._fire_reflex(state, flags)
        if self._reflex:
            self._reflex_rest(dt)
        self._stamp = state.stamp
        return self._tau

    def _fire_reflex(self, state: ArmState, flags: int) -> None:
        """A speed above its limit: hold at k_min, no feed-forward twist, at the pose where it
        fired (not the last target: that may be where the runaway pulls, e.g. pressed 10 cm
        into a surface; at the current pose the hold's spring injects no energy and its damping
        takes the motion out), latched until the speeds rest (`_reflex_rest`)."""
        c = self._counters
        if flags & kern.F_SPEED:
            c.speed_reflex += 1
            why = Rejection.SPEED
        else:
            c.joint_speed_reflex += 1
            why = Rejection.JOINT_SPEED
        pose = state.tcp_pose
        qx, qy, qz, qw = pose.quaternion.tolist()
        qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        self._set_target(tuple(pose.position.tolist()), (qx / qn, qy / qn, qz / qn, qw / qn), _ZERO6)
        self._hold(why)
        self._reflex = True
        self._rest = 0.0
        self._buf.brake[0] = 1.0

    def _reflex_rest(self, dt: float) -> None:
        """Unlatch the reflex once every speed has stayed below the rest fraction for the rest time."""
        if max(self._buf.speed[0], self._buf.joint_speed[0]) < self._rest_fraction:
            self._rest += dt
            if self._rest >= self._rest_time:
                self._reflex = False  # the brake stays on until a target ends the hold
        else:
            self._rest = 0.0

    def _staged(self, state: ArmState) -> np.ndarray:
        """The state block of an ArmState whose arrays are not views of one engine block."""
        n, st = self._n, self._stage
        st[:n] = state.q
        st[n : 2 * n] = state.dq
        st[2 * n : 3 * n] = state.tau
        i = 3 * n
        st[i : i + 3] = state.tcp_pose.position
        st[i + 3 : i + 7] = state.tcp_pose.quaternion
        st[i + 7 : i + 10] = state.tcp_twist.linear
        st[i + 10 : i + 13] = state.tcp_twist.angular
        return self._stage_ro

    def _python_law_step(self, law: StiffnessLaw, blk: np.ndarray, force: np.ndarray, dt: float) -> None:
        """A law without a compiled step: its Python `update`, on this tick's errors."""
        f_norm = kern.errors(blk, force, self._c)
        c = self._buf
        e = c.e.tolist()
        de = c.de.tolist()
        assert self._xd is not None
        law.update(self._xd, e, de, f_norm, dt)
        c.skip_law[0] = 1.0
        self._law_skipped = True

    # ------------------------------------------------------------ diagnostics

    def diagnostics(self) -> ControlDiagnostics:
        """A frozen snapshot of the last tick (builds K_c, D_c, U: call at the publishing rate)."""
        law = self._active
        k, d = law.matrices()
        tank = getattr(law, "tank", None)
        c = self._buf
        arrays = [
            k,
            d,
            law.basis(),
            c.e.copy(),
            c.f_c.copy(),
            self._tau.copy(),
        ]
        for a in arrays:
            a.flags.writeable = False
        k, d, u, e, f, tau = arrays
        return ControlDiagnostics(
            stamp=self._stamp,
            law=law.name if law is not self.hold_law else "hold",
            k_st=float(law.k_st),
            stiffness=k,
            damping=d,
            basis=u,
            error=e,
            wrench=f,
            torque=tau,
            x_err=self.x_err,
            holding=self._holding,
            rejection=self._rejection.name,
            counters=self._counters.snapshot(),
            tank_energy=None if tank is None else float(tank.energy),
            ignored_fields=self._ignored,
            waiting_for=self.waiting_for,
        )

    def reference_torque(self, state: ArmState, f_ext: Wrench | None = None) -> np.ndarray:
        """The same law written out with dense numpy (M^-1, Lambda, Jbar, N), no safety stage,
        for tests: uses the current target and gains without advancing the stiffness law."""
        model = self._pmodel
        data = model.createData()
        pin = self._pin
        q, dq = state.q, state.dq
        pin.computeAllTerms(model, data, q, dq)
        jac = pin.getFrameJacobian(model, data, self._fid, self._lwa)
        m = np.triu(data.M) + np.triu(data.M, 1).T
        minv = np.linalg.inv(m)
        lam = np.linalg.inv(jac @ minv @ jac.T + self.singular_damping * np.eye(6))
        jbar = minv @ jac.T @ lam
        null = np.eye(self.spec.dof) - jac.T @ jbar.T
        xd = np.array(self._xd if self._xd is not None else state.tcp_pose.position)
        rd = geometry.quat_to_matrix(np.array(self._qd))
        e = np.concatenate([xd - state.tcp_pose.position, geometry.orientation_error(rd, state.tcp_pose.rotation())])
        clip_l = e.tolist()
        clip_error(clip_l, self._max_pos_err, self._max_rot_err, self.error_clip)
        e = np.array(clip_l)
        de = np.array(self._vd) - state.tcp_twist.vector()
        k, d = self._active.matrices()
        f = k @ e + d @ de
        tau0 = self._k_null * (self.spec.q_home - q) - self._d_null * dq
        return jac.T @ f + null @ tau0 + np.array(data.nle)
