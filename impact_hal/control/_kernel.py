"""The compiled per-tick code of the controller (numba, nopython): one call per 1 kHz tick.

Everything the controller does every tick after Pinocchio's `computeAllTerms` and
`getFrameJacobian` runs here, in one compiled call, on two records with named fields, the
structured dtypes below (float64 fields; vectors and matrices as sub-array fields):

- `LAW`, a stiffness law's state (`StiffnessLaw.s`): gains, basis U, Algorithm 1's memory, its
  parameters, the passivity tank, the opt-in variants' settings and memory (docs/stiffness.md)
  and the 6x12 [K_c | D_c] of non-modal laws;
- `CONTROLLER`, the controller's buffer (`CartesianImpedanceController._c`): gains and limits,
  the current target, the last tick's outputs (e, de, F_c, lambda, tau), the torque limiter's
  memory, the speed reflexes' limits, filters and brake (docs/safety.md) and a workspace for
  the two Cholesky factorisations.

Both are stored as flat float64 arrays (what `law.s` and `tick_buffer` are, and what crosses
into the compiled code: numba's dispatcher types a plain float64 array in ~100 ns less than a
structured one), and each compiled entry point takes a record view of them
(`c.view(CONTROLLER)[0]`, a pointer, no copy), so the code reads `ctl.xd`, `law.k_st`,
`law.kd[r, 6]`. The `C_*` / `L_*` constants are the fields' offsets in the flat views, derived
from the dtypes, for code that indexes those directly; `views` gives Python named views.

Why compiled: the same math as a chain of numpy calls or Python float arithmetic costs 30-50 us
per tick (each call ~1 us at this size); compiled it is ~1 us, so a tick is dominated by
Pinocchio. The functions are the only implementation of Algorithm 1, the tank and the torque
limiter: the Python classes (`SelfTuningStiffness.update`, `EnergyTank.guard`,
`TorqueLimiter.apply`) call them too, so tests of those classes test the code that runs.

No fastmath (NaN must propagate to the non-finite checks) and error_model="numpy" (a division by
zero gives inf/NaN, which the torque check then catches, instead of raising in the 1 kHz loop).
The GIL is kept (no nogil): a call takes ~2 us, and releasing the GIL for it would let another
thread of the process (camera renders, publishing) take it, so the tick would wait up to a
whole switch interval to get it back.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
from numba import njit

NMAX = 16  # joints the controller buffer has room for


def _record(size: int, fields: dict[str, tuple[int, tuple[int, ...]]]) -> np.dtype:
    """A record of float64 fields, each at its offset (in float64s) with its shape (() a scalar,
    (3,) a vector, (6, 12) a row-major matrix), `size` float64s long; a `numpy.record` type, so
    that a record view reads `rec.field` in interpreted Python too (NUMBA_DISABLE_JIT)."""
    formats = [(np.float64, shape) if shape else np.float64 for _, shape in fields.values()]
    offsets = [8 * offset for offset, _ in fields.values()]
    layout = np.dtype({"names": list(fields), "formats": formats, "offsets": offsets, "itemsize": 8 * size})
    return np.dtype((np.record, layout))


# ---------------------------------------------------------------- a stiffness law's state
LAW = _record(
    120,
    {
        "kind": (0, ()),  # LAW_FIXED, LAW_ADAPTIVE, LAW_LEARNED, LAW_EXTERNAL (a Python law: no compiled step)
        "modal": (1, ()),  # 1.0: the modal gains below (k_par, k_perp, d_par, d_perp, k_rot, d_rot, p); 0.0: kd
        "k_st": (2, ()),  # the stiffness along the motion direction
        "k_par": (3, ()),  # Sigma_k = diag(k_par, k_perp, k_perp), Sigma_d likewise, in the basis U = [p, u2, u3]
        "k_perp": (4, ()),
        "d_par": (5, ()),
        "d_perp": (6, ()),
        "k_rot": (7, ()),
        "d_rot": (8, ()),
        "p": (9, (3,)),  # the motion direction P / |P| (U's first column)
        "u2": (12, (3,)),
        "u3": (15, (3,)),
        "xd_prev": (18, (3,)),  # X_d(t-1)
        "has_xd_prev": (21, ()),
        "f_prev": (22, ()),  # ||F_ext_trans(t-1)|| (filtered, if a filter is on)
        "has_f_prev": (23, ()),
        "f_dot": (24, ()),  # the force drop rate F_dot of the last tick
        "x_err": (25, ()),  # the error the law compared with X_err_th last tick (||X_err||, or |p . X_err|)
        "k_cmd": (26, ()),  # learned law: the commanded (clamped) k_st
        "k_min": (27, ()),
        "k_max": (28, ()),
        "alpha": (29, ()),
        "x_err_th": (30, ()),
        "f_dot_th": (31, ()),
        "min_step": (32, ()),  # |P| (m) below which the last direction is kept
        "two_zeta": (33, ()),  # d_par = 2 zeta sqrt(k_st)
        "f_hz": (34, ()),  # force low-pass cut-off (Hz); 0: off
        "d_min": (35, ()),
        "has_tank": (36, ()),
        "tank": (37, (4,)),  # the passivity tank's state, laid out as TANK_* below
        # variants of Algorithm 1 (docs/stiffness.md); err_mode = dir_mode = tang_th = 0: the paper's law
        "err_mode": (41, ()),  # ERR_FULL: ||X_err|| (paper); ERR_ALONG: |p . X_err|
        "dir_mode": (42, ()),  # DIR_STEP: P = X_d(t) - X_d(t-1) (paper); DIR_WINDOW: the leaky sum of the steps
        "dir_t": (43, ()),  # DIR_WINDOW's time constant T (s)
        "tang_th": (44, ()),  # > 0: remove P's component along F_ext while ||F_ext_trans|| exceeds this (N); 0: off
        "window": (45, (3,)),  # DIR_WINDOW's windowed displacement W(t) = exp(-dT/T) W(t-1) + P(t)
        "kd": (48, (6, 12)),  # [K_c | D_c] of a non-modal law
    },
)

LAW_FIXED = 0
LAW_ADAPTIVE = 1
LAW_LEARNED = 2
LAW_EXTERNAL = 3

ERR_FULL = 0
ERR_ALONG = 1
DIR_STEP = 0
DIR_WINDOW = 1

# ---------------------------------------------------------------- tank state (offset o in its array)
TANK_ENERGY = 0
TANK_MAX = 1
TANK_INIT = 2
TANK_REFUSED = 3
TANK_SIZE = 4

# ---------------------------------------------------------------- the controller's buffer
CONTROLLER = _record(
    564,
    {
        "k_null": (0, ()),  # tau_0 = K_null (q_home - q) - D_null dq
        "d_null": (1, ()),
        "max_pos_err": (2, ()),  # error clip: position (m)
        "max_rot_err": (3, ()),  # error clip: orientation (rad)
        "clip_norm": (4, ()),  # 1.0: clip by norm; 0.0: per axis
        "tau_rate": (5, ()),  # torque rate limit (Nm/s)
        "mu": (6, ()),  # singular damping of Lambda
        "dt": (7, ()),
        "x_err": (8, ()),  # out: ||X_err|| before clipping
        "skip_law": (9, ()),  # 1.0: the law was updated in Python this tick (LAW_EXTERNAL)
        "reflex": (10, ()),  # 1.0: the speed reflex checks run (F_SPEED, F_JSPEED)
        "inv_v_max": (11, ()),  # 1 / the TCP speed limit (s/m); 0: that check off
        "inv_w_max": (12, ()),  # 1 / the TCP angular speed limit (s/rad); 0: off
        "speed": (13, ()),  # out: the TCP's speed / limit ratio (the larger of linear and angular), low-passed
        "joint_speed": (14, ()),  # out: the largest joint speed / limit ratio, low-passed
        "reflex_tau": (15, ()),  # the reflexes' low-pass time constant (s); 0: the raw ratios
        "xd": (16, (3,)),  # desired position x_d
        "qd": (19, (4,)),  # desired quaternion x y z w (unit)
        "vd": (23, (6,)),  # desired twist (xd, qd, vd contiguous: the controller writes them at once)
        "e": (32, (6,)),  # out: pose error (clipped)
        "de": (38, (6,)),  # out: twist error
        "f_c": (44, (6,)),  # out: F_c = K_c e + D_c de
        "lam": (50, (6,)),  # out: lambda = -Lambda J M^-1 tau_0
        "brake": (56, ()),  # 1.0 during a reflex hold: no C(q, dq) dq feed-forward, -D_brake dq instead
        "q_home": (64, (NMAX,)),
        "tau_max": (80, (NMAX,)),
        "tau_prev": (96, (NMAX,)),  # the limiter's last output
        "tau": (112, (NMAX,)),  # out: the command
        "tau0": (128, (NMAX,)),  # null-space posture torque tau_0
        "m_factor": (144, (NMAX, NMAX)),  # workspace: Cholesky factor of M
        "minv_jt": (400, (NMAX, 6)),  # workspace: X = M^-1 J^T
        "a_factor": (496, (6, 6)),  # workspace: A = J M^-1 J^T + mu I and its Cholesky factor
        "inv_qd_max": (532, (NMAX,)),  # 1 / the joint speed limits (s/rad); 0: that joint's check off
        "d_brake": (548, (NMAX,)),  # the joint damping of a reflex hold (Nms/rad)
    },
)


def offset(layout: np.dtype, name: str) -> int:
    """Where field `name` of `layout` starts in the flat float64 view (`law.s`, `tick_buffer`)."""
    return layout.fields[name][1] // 8


def views(buf: np.ndarray, layout: np.dtype) -> SimpleNamespace:
    """Numpy views of the fields of the flat float64 `buf`, by name: `v.xd` (3,), `v.kd` (6, 12),
    a scalar as a 1-element array (`v.dt[0] = x` writes through). Python code names the fields
    through these at the cost of a flat index (a `numpy.record`'s attribute costs microseconds)."""
    rec = buf.view(layout)
    return SimpleNamespace(**{name: rec[name][0] if rec.dtype[name].shape else rec[name] for name in layout.names})


LAW_SIZE = LAW.itemsize // 8
C_SIZE = CONTROLLER.itemsize // 8
# Flat offsets of the fields, for code that indexes the flat views (`law.s`, `tick_buffer`) directly.
L_KIND, L_MODAL, L_KST, L_KPAR, L_KPERP = (offset(LAW, f) for f in ("kind", "modal", "k_st", "k_par", "k_perp"))
L_DPAR, L_DPERP, L_KROT, L_DROT = (offset(LAW, f) for f in ("d_par", "d_perp", "k_rot", "d_rot"))
L_P, L_U2, L_U3, L_XDP, L_HAS_XDP = (offset(LAW, f) for f in ("p", "u2", "u3", "xd_prev", "has_xd_prev"))
L_FPREV, L_HAS_FPREV, L_FDOT, L_XERR = (offset(LAW, f) for f in ("f_prev", "has_f_prev", "f_dot", "x_err"))
L_KCMD, L_KMIN, L_KMAX, L_ALPHA = (offset(LAW, f) for f in ("k_cmd", "k_min", "k_max", "alpha"))
L_XTH, L_FTH, L_MINSTEP, L_TWOZETA = (offset(LAW, f) for f in ("x_err_th", "f_dot_th", "min_step", "two_zeta"))
L_FHZ, L_DMIN, L_HAS_TANK, L_TANK = (offset(LAW, f) for f in ("f_hz", "d_min", "has_tank", "tank"))
L_ERRMODE, L_DIRMODE, L_DIRT = (offset(LAW, f) for f in ("err_mode", "dir_mode", "dir_t"))
L_TANGTH, L_WIN, L_KD = (offset(LAW, f) for f in ("tang_th", "window", "kd"))
C_KNULL, C_DNULL, C_MAXP, C_MAXR = (offset(CONTROLLER, f) for f in ("k_null", "d_null", "max_pos_err", "max_rot_err"))
C_CLIPNORM, C_RATE, C_MU, C_DT = (offset(CONTROLLER, f) for f in ("clip_norm", "tau_rate", "mu", "dt"))
C_XERR, C_SKIPLAW, C_REFLEX = (offset(CONTROLLER, f) for f in ("x_err", "skip_law", "reflex"))
C_IVMAX, C_IWMAX, C_SPEED = (offset(CONTROLLER, f) for f in ("inv_v_max", "inv_w_max", "speed"))
C_JSPEED, C_RTAU, C_BRAKE = (offset(CONTROLLER, f) for f in ("joint_speed", "reflex_tau", "brake"))
C_XD, C_QD, C_VD, C_E, C_DE = (offset(CONTROLLER, f) for f in ("xd", "qd", "vd", "e", "de"))
C_F, C_LAM, C_QHOME, C_TAUMAX = (offset(CONTROLLER, f) for f in ("f_c", "lam", "q_home", "tau_max"))
C_PREV, C_TAU, C_TAU0, C_WL = (offset(CONTROLLER, f) for f in ("tau_prev", "tau", "tau0", "m_factor"))
C_WX, C_WA, C_IQDMAX, C_DBRAKE = (offset(CONTROLLER, f) for f in ("minv_jt", "a_factor", "inv_qd_max", "d_brake"))
assert C_QD == C_XD + 3, "the target block [x_d, q_d, v_d] is written at once"
assert C_VD == C_QD + 4, "the target block [x_d, q_d, v_d] is written at once"

# tick() flags
F_CLIPPED = 1
F_RATE = 2
F_SATURATED = 4
F_NONFINITE = 8
F_SPEED = 16  # the TCP speed (linear or angular) is above its limit
F_JSPEED = 32  # a joint speed is above its limit

_JIT = {"cache": True, "error_model": "numpy"}


# ---------------------------------------------------------------- stiffness laws


@njit(**_JIT)
def _basis_update(law: Any, p0: float, p1: float, p2: float) -> None:
    """Set p and complete it to [p, u2, u3], u2/u3 as close as possible to the previous ones
    (`stiffness` module docstring: continuity, no fixed reference axis)."""
    a0, a1, a2 = law.u2[0], law.u2[1], law.u2[2]
    d = a0 * p0 + a1 * p1 + a2 * p2
    a0, a1, a2 = a0 - d * p0, a1 - d * p1, a2 - d * p2
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if n >= 0.1:
        u20, u21, u22 = a0 / n, a1 / n, a2 / n
        u30, u31, u32 = p1 * u22 - p2 * u21, p2 * u20 - p0 * u22, p0 * u21 - p1 * u20
    else:  # the motion turned onto the old u2: carry u3 over instead
        b0, b1, b2 = law.u3[0], law.u3[1], law.u3[2]
        d = b0 * p0 + b1 * p1 + b2 * p2
        b0, b1, b2 = b0 - d * p0, b1 - d * p1, b2 - d * p2
        n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)  # >= ~0.99: u3 is ~orthogonal to p here
        u30, u31, u32 = b0 / n, b1 / n, b2 / n
        u20, u21, u22 = u31 * p2 - u32 * p1, u32 * p0 - u30 * p2, u30 * p1 - u31 * p0
    law.p[0], law.p[1], law.p[2] = p0, p1, p2
    law.u2[0], law.u2[1], law.u2[2] = u20, u21, u22
    law.u3[0], law.u3[1], law.u3[2] = u30, u31, u32


@njit(**_JIT)
def basis_update(ls: np.ndarray, p0: float, p1: float, p2: float) -> None:
    """`_basis_update` on the law state `ls` (flat, layout LAW)."""
    _basis_update(ls.view(LAW)[0], p0, p1, p2)


@njit(**_JIT)
def _track_direction(law: Any, x0: float, x1: float, x2: float) -> None:
    """Algorithm 1's P = X_d(t) - X_d(t-1) and its basis; keeps the last direction when |P| ~ 0."""
    if not math.isfinite(x0 + x1 + x2):  # a non-finite X_d never becomes X_d(t-1) nor the basis
        return
    had = law.has_xd_prev != 0.0
    xp = law.xd_prev
    px, py, pz = x0 - xp[0], x1 - xp[1], x2 - xp[2]
    xp[0], xp[1], xp[2] = x0, x1, x2
    law.has_xd_prev = 1.0
    if not had:
        return
    n = math.sqrt(px * px + py * py + pz * pz)
    if not n > law.min_step:  # also False for NaN: keep the last direction
        return
    _basis_update(law, px / n, py / n, pz / n)


@njit(**_JIT)
def _track_direction_variant(
    law: Any, x0: float, x1: float, x2: float, f0: float, f1: float, f2: float, dt: float
) -> None:
    """`_track_direction` with the direction variants (docs/stiffness.md): DIR_WINDOW replaces
    P by the windowed displacement W; a tangential threshold removes the component along
    F_ext = (f0, f1, f2). The direction still changes only on ticks where the target moved
    (|P| > min_step), and only to a candidate longer than min_step; else the last one is kept.
    A separate function, so the paper's path stays as short as it was."""
    if not math.isfinite(x0 + x1 + x2):  # a non-finite X_d never becomes X_d(t-1) nor the basis
        return
    had = law.has_xd_prev != 0.0
    xp = law.xd_prev
    px, py, pz = x0 - xp[0], x1 - xp[1], x2 - xp[2]
    xp[0], xp[1], xp[2] = x0, x1, x2
    law.has_xd_prev = 1.0
    if not had:
        return
    n = math.sqrt(px * px + py * py + pz * pz)
    if law.dir_mode != DIR_STEP:  # W(t) = exp(-dT/T) W(t-1) + P(t), every tick
        if not math.isfinite(n):
            return  # a non-finite step never enters W (it would stay there)
        lam = math.exp(-dt / law.dir_t)
        w = law.window
        px = lam * w[0] + px
        py = lam * w[1] + py
        pz = lam * w[2] + pz
        w[0], w[1], w[2] = px, py, pz
        if not n > law.min_step:
            return
        n = math.sqrt(px * px + py * py + pz * pz)
    elif not n > law.min_step:  # also False for NaN: keep the last direction
        return
    th = law.tang_th
    if th > 0.0:
        ff = f0 * f0 + f1 * f1 + f2 * f2
        if ff > th * th:  # in contact: the force direction is the surface normal (low friction)
            fn = math.sqrt(ff)
            n0, n1, n2 = f0 / fn, f1 / fn, f2 / fn
            d = px * n0 + py * n1 + pz * n2
            px, py, pz = px - d * n0, py - d * n1, pz - d * n2
            n = math.sqrt(px * px + py * py + pz * pz)
            if not n > law.min_step:  # a pure press along the normal: keep the last direction
                return
    _basis_update(law, px / n, py / n, pz / n)


@njit(**_JIT)
def tank_guard(
    ts: np.ndarray,
    o: int,
    k_old: float,
    po0: float,
    po1: float,
    po2: float,
    k_new: float,
    pn0: float,
    pn1: float,
    pn2: float,
    k_min: float,
    e0: float,
    e1: float,
    e2: float,
) -> float:
    """The k_st to apply instead of `k_new`: the largest <= k_new the tank (`ts[o:o+4]`) can pay
    for (`passivity` module docstring)."""
    pe_old = po0 * e0 + po1 * e1 + po2 * e2
    pe_new = pn0 * e0 + pn1 * e1 + pn2 * e2
    v_old = (k_old - k_min) * pe_old * pe_old
    s_new = pe_new * pe_new
    injected = 0.5 * ((k_new - k_min) * s_new - v_old)
    energy = ts[o + TANK_ENERGY]
    budget = energy if energy > 0.0 else 0.0
    if injected > budget:
        ts[o + TANK_REFUSED] += 1.0
        k_new = min(k_new, k_min + (v_old + 2.0 * budget) / s_new)  # s_new > 0 here
        injected = budget
    energy = energy - injected
    cap = ts[o + TANK_MAX]
    ts[o + TANK_ENERGY] = energy if energy < cap else cap
    return k_new


@njit(**_JIT)
def tank_dissipate(
    ts: np.ndarray,
    o: int,
    d_par: float,
    d_perp: float,
    p0: float,
    p1: float,
    p2: float,
    de0: float,
    de1: float,
    de2: float,
    dt: float,
) -> None:
    """Add the power dissipated by D_trans = d_perp I + (d_par - d_perp) p p^T over `dt`."""
    pd = p0 * de0 + p1 * de1 + p2 * de2
    power = d_perp * (de0 * de0 + de1 * de1 + de2 * de2) + (d_par - d_perp) * pd * pd
    energy = ts[o + TANK_ENERGY] + power * dt
    cap = ts[o + TANK_MAX]
    ts[o + TANK_ENERGY] = energy if energy < cap else cap


@njit(**_JIT)
def _law_step(
    law: Any,
    x0: float,
    x1: float,
    x2: float,
    e0: float,
    e1: float,
    e2: float,
    de0: float,
    de1: float,
    de2: float,
    f_norm: float,
    f0: float,
    f1: float,
    f2: float,
    dt: float,
) -> None:
    """One tick of the built-in law `law` (a LAW record; desired position x, translational error
    e, twist error de, ||F_ext_trans|| f_norm and F_ext_trans f0..f2, which only the tangential
    direction variant reads): Algorithm 1, the learned law, or nothing (fixed)."""
    kind = int(law.kind)
    if kind != LAW_ADAPTIVE and kind != LAW_LEARNED:
        return
    p = law.p
    po0, po1, po2 = p[0], p[1], p[2]  # U(t-1)'s direction, for the tank
    if law.dir_mode == DIR_STEP and law.tang_th == 0.0:  # the paper's P
        _track_direction(law, x0, x1, x2)
    else:
        _track_direction_variant(law, x0, x1, x2, f0, f1, f2, dt)
    tank = law.has_tank != 0.0
    if kind == LAW_ADAPTIVE:
        if law.has_f_prev == 0.0:
            f_prev = f_norm
        else:
            f_prev = law.f_prev
            hz = law.f_hz
            if hz > 0.0:
                a = dt / (dt + 1.0 / (2.0 * math.pi * hz))
                f_norm = f_prev + a * (f_norm - f_prev)
        law.f_prev = f_norm
        law.has_f_prev = 1.0
        f_dot = (f_prev - f_norm) / dt
        if law.err_mode == ERR_FULL:
            x_err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        else:  # ERR_ALONG: the tracking error along the direction k_st acts on
            x_err = abs(p[0] * e0 + p[1] * e1 + p[2] * e2)
        law.f_dot = f_dot
        law.x_err = x_err
        k = law.k_st
        if math.isfinite(x_err + f_dot + dt):  # explicit: k_st never depends on a NaN/inf input
            if x_err > law.x_err_th:  # increase stiffness
                k = min(law.k_max, k + law.alpha * x_err * dt)
            elif f_dot > law.f_dot_th:  # decrease stiffness
                k = max(law.k_min, k - law.alpha * 1e-2 * f_dot * dt)
    else:
        k = law.k_cmd
        if not (law.k_min <= k <= law.k_max):  # explicit: a NaN or out-of-range command is never applied
            return
        if k == law.k_st and not tank:
            return
    if tank:
        k = tank_guard(law.tank, 0, law.k_st, po0, po1, po2, k, p[0], p[1], p[2], law.k_min, e0, e1, e2)
        tank_dissipate(law.tank, 0, law.d_par, law.d_perp, p[0], p[1], p[2], de0, de1, de2, dt)
    if k != law.k_st:
        law.k_st = k
        law.k_par = k
        law.d_par = law.two_zeta * math.sqrt(k)


@njit(**_JIT)
def law_step(
    ls: np.ndarray,
    x0: float,
    x1: float,
    x2: float,
    e0: float,
    e1: float,
    e2: float,
    de0: float,
    de1: float,
    de2: float,
    f_norm: float,
    f0: float,
    f1: float,
    f2: float,
    dt: float,
) -> None:
    """`_law_step` on the law state `ls` (flat, layout LAW): what `StiffnessLaw.update` calls."""
    _law_step(ls.view(LAW)[0], x0, x1, x2, e0, e1, e2, de0, de1, de2, f_norm, f0, f1, f2, dt)


# ---------------------------------------------------------------- torque limiter


@njit(**_JIT)
def limit_torque(tau: np.ndarray, prev: np.ndarray, tau_max: np.ndarray, step: float, n: int) -> int:
    """libfranka-style limit, in place on `tau[:n]`: rate (|tau - prev| <= step) then saturation at
    +/- tau_max; `prev[:n]` becomes the output. A non-finite request is never output: `prev` is
    ramped toward zero at the rate limit instead. Returns F_RATE | F_SATURATED | F_NONFINITE."""
    s = 0.0
    for i in range(n):
        s += tau[i]
    if not math.isfinite(s):
        for i in range(n):
            p = prev[i]
            if p > step:
                p -= step
            elif p < -step:
                p += step
            else:
                p = 0.0
            tau[i] = p
            prev[i] = p
        return F_NONFINITE
    flags = 0
    for i in range(n):
        x = tau[i]
        p = prev[i]
        if x > p + step:
            x = p + step
            flags |= F_RATE
        elif x < p - step:
            x = p - step
            flags |= F_RATE
        m = tau_max[i]
        if x > m:
            x = m
            flags |= F_SATURATED
        elif x < -m:
            x = -m
            flags |= F_SATURATED
        tau[i] = x
        prev[i] = x
    return flags


# ---------------------------------------------------------------- linear algebra (small, dense)


@njit(**_JIT)
def _cholesky(a: np.ndarray, n: int) -> None:
    """In-place lower Cholesky factor of the symmetric n x n matrix whose lower triangle is in
    `a[:n, :n]`. A matrix that is not positive definite gives NaN (sqrt of a negative), which the
    torque check catches."""
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            v = a[j, k]
            s -= v * v
        d = math.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d


@njit(**_JIT)
def _chol_solve(a: np.ndarray, b: np.ndarray, n: int) -> None:
    """Solve (L L^T) x = b in place on `b[:n]`, L the lower triangle of `a[:n, :n]`."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= a[i, k] * b[k]
        b[i] = s / a[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= a[k, i] * b[k]
        b[i] = s / a[i, i]


# ---------------------------------------------------------------- errors


@njit(**_JIT)
def quat_error(
    x1: float, y1: float, z1: float, w1: float, x2: float, y2: float, z2: float, w2: float
) -> tuple[float, float, float]:
    """log(R_d R_a^T) as a base-frame rotation vector, from the (x, y, z, w) quaternions q_d
    (x1..w1) and q_a (x2..w2), via q_err = q_d * conj(q_a) (shortest arc)."""
    x = x1 * w2 - w1 * x2 - y1 * z2 + z1 * y2
    y = y1 * w2 - w1 * y2 + x1 * z2 - z1 * x2
    z = z1 * w2 - w1 * z2 - x1 * y2 + y1 * x2
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    sn = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(sn, w) / sn if sn > 1e-12 else 2.0 / w
    return k * x, k * y, k * z


@njit(**_JIT)
def _rotation_error(c: Any, st: np.ndarray, i0: int) -> tuple[float, float, float]:
    """quat_error of the target's quaternion q_d and the state's (at `st[i0 + 3:]`)."""
    qd = c.qd
    return quat_error(qd[0], qd[1], qd[2], qd[3], st[i0 + 3], st[i0 + 4], st[i0 + 5], st[i0 + 6])


# ---------------------------------------------------------------- the tick


@njit(**_JIT)
def tick(
    st: np.ndarray, m: np.ndarray, nle: np.ndarray, jac: np.ndarray, force: np.ndarray, c: np.ndarray, ls: np.ndarray
) -> int:
    """One control tick. `st` is the ArmState block [q, dq, tau, position, quaternion x y z w,
    linear, angular velocity] (`ArmState._from_engine`), `m`/`nle` Pinocchio's M (upper
    triangle) and C dq for that state, `jac` the 6 x n TCP Jacobian (LOCAL_WORLD_ALIGNED),
    `force` F_ext's force (3), `c` the controller's buffer (flat, layout CONTROLLER) and `ls`
    the law's state (flat, layout LAW). Writes e, de, F_c, lambda and the command tau (gravity
    excluded) into `c` and returns the safety flags (F_*).

        e = [x_d - x_a; log(R_d R_a^T)], de = v_d - v_a, (Algorithm 1 on e), e clipped,
        F_c = K_c e + D_c de, tau_0 = K_null (q_home - q) - D_null dq,
        lambda = -(J M^-1 J^T + mu I)^-1 J M^-1 tau_0,
        tau = J^T (F_c + lambda) + tau_0 + C dq, then rate limit and saturation.

    With `reflex` set, the measured TCP speed (linear, angular) and joint speeds are divided by
    their limits, low-passed (`reflex_tau`) into `speed` / `joint_speed`, and F_SPEED / F_JSPEED
    report a ratio above 1 (the controller then holds). With `brake` set (a reflex hold), C dq is
    left out and -D_brake dq added instead.
    """
    ctl = c.view(CONTROLLER)[0]
    law = ls.view(LAW)[0]
    n = (st.shape[0] - 13) // 3
    i0 = 3 * n
    # pose error: position, and the rotation vector of q_d * conj(q_a) (shortest arc)
    xd, vd, e, de = ctl.xd, ctl.vd, ctl.e, ctl.de
    pa0, pa1, pa2 = st[i0], st[i0 + 1], st[i0 + 2]
    xd0, xd1, xd2 = xd[0], xd[1], xd[2]
    e0, e1, e2 = xd0 - pa0, xd1 - pa1, xd2 - pa2
    e3, e4, e5 = _rotation_error(ctl, st, i0)
    de0 = vd[0] - st[i0 + 7]
    de1 = vd[1] - st[i0 + 8]
    de2 = vd[2] - st[i0 + 9]
    de3 = vd[3] - st[i0 + 10]
    de4 = vd[4] - st[i0 + 11]
    de5 = vd[5] - st[i0 + 12]
    f0, f1, f2 = force[0], force[1], force[2]
    dt = ctl.dt
    if ctl.skip_law == 0.0:  # Algorithm 1 sees the true (unclipped) error
        f_norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        _law_step(law, xd0, xd1, xd2, e0, e1, e2, de0, de1, de2, f_norm, f0, f1, f2, dt)
    x_err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    ctl.x_err = x_err
    flags = 0
    maxp, maxr = ctl.max_pos_err, ctl.max_rot_err
    if ctl.clip_norm != 0.0:
        if x_err > maxp:
            s = maxp / x_err
            e0, e1, e2 = e0 * s, e1 * s, e2 * s
            flags |= F_CLIPPED
        r = math.sqrt(e3 * e3 + e4 * e4 + e5 * e5)
        if r > maxr:
            s = maxr / r
            e3, e4, e5 = e3 * s, e4 * s, e5 * s
            flags |= F_CLIPPED
        e[0], e[1], e[2], e[3], e[4], e[5] = e0, e1, e2, e3, e4, e5
    else:
        e[0], e[1], e[2], e[3], e[4], e[5] = e0, e1, e2, e3, e4, e5
        for i in range(6):
            lim = maxp if i < 3 else maxr
            v = e[i]
            if v > lim:
                e[i] = lim
                flags |= F_CLIPPED
            elif v < -lim:
                e[i] = -lim
                flags |= F_CLIPPED
        e0, e1, e2, e3, e4, e5 = e[0], e[1], e[2], e[3], e[4], e[5]
    de[0], de[1], de[2], de[3], de[4], de[5] = de0, de1, de2, de3, de4, de5
    if ctl.reflex != 0.0:  # speed reflexes: the measured TCP twist and joint speeds against their limits
        v0, v1, v2 = st[i0 + 7], st[i0 + 8], st[i0 + 9]
        w0, w1, w2 = st[i0 + 10], st[i0 + 11], st[i0 + 12]
        r = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) * ctl.inv_v_max
        rw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2) * ctl.inv_w_max
        if rw > r:
            r = rw
        rj = 0.0
        inv_qd_max = ctl.inv_qd_max
        for i in range(n):
            a = abs(st[n + i]) * inv_qd_max[i]
            if a > rj:
                rj = a
        a = dt / (dt + ctl.reflex_tau)  # first-order low-pass: a one-sample spike is not a runaway
        r = ctl.speed + a * (r - ctl.speed)
        rj = ctl.joint_speed + a * (rj - ctl.joint_speed)
        if math.isfinite(r + rj):  # a NaN state never poisons the filters (its torque is caught below)
            ctl.speed = r
            ctl.joint_speed = rj
        if r > 1.0:
            flags |= F_SPEED
        if rj > 1.0:
            flags |= F_JSPEED

    # F_c = K_c e + D_c de
    f_c = ctl.f_c
    if law.modal != 0.0:
        p0, p1, p2 = law.p[0], law.p[1], law.p[2]
        kp, dp = law.k_perp, law.d_perp
        sp = (law.k_par - kp) * (p0 * e0 + p1 * e1 + p2 * e2) + (law.d_par - dp) * (p0 * de0 + p1 * de1 + p2 * de2)
        kr, dr = law.k_rot, law.d_rot
        f_c[0] = kp * e0 + dp * de0 + sp * p0
        f_c[1] = kp * e1 + dp * de1 + sp * p1
        f_c[2] = kp * e2 + dp * de2 + sp * p2
        f_c[3] = kr * e3 + dr * de3
        f_c[4] = kr * e4 + dr * de4
        f_c[5] = kr * e5 + dr * de5
    else:
        kd = law.kd
        for r in range(6):
            f_c[r] = (
                kd[r, 0] * e0
                + kd[r, 1] * e1
                + kd[r, 2] * e2
                + kd[r, 3] * e3
                + kd[r, 4] * e4
                + kd[r, 5] * e5
                + kd[r, 6] * de0
                + kd[r, 7] * de1
                + kd[r, 8] * de2
                + kd[r, 9] * de3
                + kd[r, 10] * de4
                + kd[r, 11] * de5
            )

    # tau_0 and the dynamically consistent null-space term lambda
    kn, dn = ctl.k_null, ctl.d_null
    tau0, q_home, lam = ctl.tau0, ctl.q_home, ctl.lam
    for i in range(n):
        tau0[i] = kn * (q_home[i] - st[i]) - dn * st[n + i]
    chol_m, x, a = ctl.m_factor, ctl.minv_jt, ctl.a_factor
    for i in range(n):  # M's upper triangle (Pinocchio's crba) as the factor's lower one
        for j in range(i + 1):
            chol_m[i, j] = m[j, i]
    _cholesky(chol_m, n)
    for k in range(6):  # X[:, k] = M^-1 J[k, :]^T
        for i in range(n):
            x[i, k] = jac[k, i]
        _chol_solve(chol_m, x[:, k], n)
    mu = ctl.mu
    for r in range(6):  # A = J X + mu I (lower triangle), and y = X^T tau_0 = J M^-1 tau_0
        for k in range(r + 1):
            s = 0.0
            for i in range(n):
                s += jac[r, i] * x[i, k]
            a[r, k] = s + (mu if r == k else 0.0)
        s = 0.0
        for i in range(n):
            s += x[i, r] * tau0[i]
        lam[r] = s
    _cholesky(a, 6)
    _chol_solve(a, lam, 6)
    for r in range(6):
        lam[r] = -lam[r]
    # tau = J^T (F_c + lambda) + tau_0 + C dq; braking (reflex hold): - D_brake dq in place of C dq
    brake = ctl.brake != 0.0
    tau, d_brake = ctl.tau, ctl.d_brake
    for i in range(n):
        s = tau0[i] - d_brake[i] * st[n + i] if brake else tau0[i] + nle[i]
        for r in range(6):
            s += jac[r, i] * (f_c[r] + lam[r])
        tau[i] = s
    flags |= limit_torque(tau, ctl.tau_prev, ctl.tau_max, ctl.tau_rate * dt, n)
    return flags


@njit(**_JIT)
def errors(st: np.ndarray, force: np.ndarray, c: np.ndarray) -> float:
    """The unclipped pose and twist errors into the buffer `c`'s e and de (for a Python law's
    `update`, which runs before `tick`); returns ||F_ext_trans||."""
    ctl = c.view(CONTROLLER)[0]
    n = (st.shape[0] - 13) // 3
    i0 = 3 * n
    e, de = ctl.e, ctl.de
    for i in range(3):
        e[i] = ctl.xd[i] - st[i0 + i]
    e[3], e[4], e[5] = _rotation_error(ctl, st, i0)
    for i in range(6):
        de[i] = ctl.vd[i] - st[i0 + 7 + i]
    return math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
