"""The compiled per-tick code of the controller (numba, nopython): one call per 1 kHz tick.

Everything the controller does every tick after Pinocchio's `computeAllTerms` and
`getFrameJacobian` runs here, in one compiled call, on flat float64 arrays whose layouts are the
constants below:

- `ls`, a stiffness law's state (`StiffnessLaw.s`): gains, basis U, Algorithm 1's memory, its
  parameters, the passivity tank, the opt-in variants' settings and memory (docs/stiffness.md)
  and the 6x12 [K_c | D_c] of non-modal laws;
- `c`, the controller's buffer (`CartesianImpedanceController._c`): gains and limits, the current
  target, the last tick's outputs (e, de, F_c, lambda, tau), the torque limiter's memory, the
  speed reflexes' limits, filters and brake (docs/safety.md) and a workspace for the two
  Cholesky factorisations.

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

import numpy as np
from numba import njit

# ---------------------------------------------------------------- law state `ls`
L_KIND = 0  # LAW_FIXED, LAW_ADAPTIVE, LAW_LEARNED, LAW_EXTERNAL (a Python law: no compiled update)
L_MODAL = 1  # 1.0: modal gains (k_par, k_perp, d_par, d_perp, k_rot, d_rot, p); 0.0: the kd block
L_KST = 2
L_KPAR = 3
L_KPERP = 4
L_DPAR = 5
L_DPERP = 6
L_KROT = 7
L_DROT = 8
L_P = 9  # 3: motion direction p (U's first column)
L_U2 = 12  # 3
L_U3 = 15  # 3
L_XDP = 18  # 3: X_d(t-1)
L_HAS_XDP = 21
L_FPREV = 22  # ||F_ext_trans(t-1)|| (filtered, if a filter is on)
L_HAS_FPREV = 23
L_FDOT = 24
L_XERR = 25  # the error the law compared with X_err_th last tick (||X_err||, or |p . X_err|)
L_KCMD = 26  # learned law: the commanded (clamped) k_st
L_KMIN = 27
L_KMAX = 28
L_ALPHA = 29
L_XTH = 30
L_FTH = 31
L_MINSTEP = 32
L_TWOZETA = 33
L_FHZ = 34  # force low-pass cut-off (Hz); 0: off
L_DMIN = 35
L_HAS_TANK = 36
L_TANK = 37  # 4: the tank's state, laid out as TANK_* below
# variants of Algorithm 1 (docs/stiffness.md); L_ERRMODE = L_DIRMODE = L_TANGTH = 0: the paper's law
L_ERRMODE = 41  # ERR_FULL: ||X_err|| (paper); ERR_ALONG: |p . X_err|
L_DIRMODE = 42  # DIR_STEP: P = X_d(t) - X_d(t-1) (paper); DIR_WINDOW: the leaky sum of the steps below
L_DIRT = 43  # DIR_WINDOW's time constant T (s)
L_TANGTH = 44  # > 0: remove P's component along F_ext while ||F_ext_trans|| exceeds this (N); 0: off
L_WIN = 45  # 3: DIR_WINDOW's windowed displacement W(t) = exp(-dT/T) W(t-1) + P(t)
L_KD = 48  # 72: [K_c | D_c], 6x12 row-major
LAW_SIZE = L_KD + 72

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

# ---------------------------------------------------------------- controller buffer `c`
NMAX = 16  # joints the layout has room for
C_KNULL = 0
C_DNULL = 1
C_MAXP = 2  # error clip: position (m)
C_MAXR = 3  # error clip: orientation (rad)
C_CLIPNORM = 4  # 1.0: clip by norm; 0.0: per axis
C_RATE = 5  # torque rate limit (Nm/s)
C_MU = 6  # singular damping of Lambda
C_DT = 7
C_XERR = 8  # out: ||X_err|| before clipping
C_SKIPLAW = 9  # 1.0: the law was updated in Python this tick (LAW_EXTERNAL)
C_REFLEX = 10  # 1.0: the speed reflex checks run (F_SPEED, F_JSPEED)
C_IVMAX = 11  # 1 / the TCP speed limit (s/m); 0: that check off
C_IWMAX = 12  # 1 / the TCP angular speed limit (s/rad); 0: off
C_SPEED = 13  # out: the TCP's speed / limit ratio (the larger of linear and angular), low-passed
C_JSPEED = 14  # out: the largest joint speed / limit ratio, low-passed
C_RTAU = 15  # the reflexes' low-pass time constant (s); 0: the raw ratios
C_BRAKE = 56  # 1.0 during a reflex hold: no C(q, dq) dq feed-forward, joint damping -D_brake dq instead
C_XD = 16  # 3: desired position
C_QD = 19  # 4: desired quaternion x y z w (unit)
C_VD = 23  # 6: desired twist (C_XD, C_QD, C_VD contiguous: the controller writes them at once)
C_E = 32  # 6 out: pose error (clipped)
C_DE = 38  # 6 out: twist error
C_F = 44  # 6 out: F_c
C_LAM = 50  # 6 out: lambda = -Lambda J M^-1 tau_0
C_QHOME = 64
C_TAUMAX = C_QHOME + NMAX
C_PREV = C_TAUMAX + NMAX  # the limiter's last output
C_TAU = C_PREV + NMAX  # out: the command
C_TAU0 = C_TAU + NMAX  # null-space posture torque
C_WL = C_TAU0 + NMAX  # workspace: Cholesky factor of M (NMAX x NMAX)
C_WX = C_WL + NMAX * NMAX  # workspace: X = M^-1 J^T (NMAX x 6)
C_WA = C_WX + NMAX * 6  # workspace: A = J M^-1 J^T + mu I (6 x 6) and its factor
C_IQDMAX = C_WA + 36  # 1 / the joint speed limits (s/rad); 0: that joint's check off
C_DBRAKE = C_IQDMAX + NMAX  # the joint damping of a reflex hold (Nms/rad)
C_SIZE = C_DBRAKE + NMAX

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
def basis_update(ls: np.ndarray, p0: float, p1: float, p2: float) -> None:
    """Set p and complete it to [p, u2, u3], u2/u3 as close as possible to the previous ones
    (`stiffness` module docstring: continuity, no fixed reference axis)."""
    a0, a1, a2 = ls[L_U2], ls[L_U2 + 1], ls[L_U2 + 2]
    d = a0 * p0 + a1 * p1 + a2 * p2
    a0, a1, a2 = a0 - d * p0, a1 - d * p1, a2 - d * p2
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if n >= 0.1:
        u20, u21, u22 = a0 / n, a1 / n, a2 / n
        u30, u31, u32 = p1 * u22 - p2 * u21, p2 * u20 - p0 * u22, p0 * u21 - p1 * u20
    else:  # the motion turned onto the old u2: carry u3 over instead
        b0, b1, b2 = ls[L_U3], ls[L_U3 + 1], ls[L_U3 + 2]
        d = b0 * p0 + b1 * p1 + b2 * p2
        b0, b1, b2 = b0 - d * p0, b1 - d * p1, b2 - d * p2
        n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)  # >= ~0.99: u3 is ~orthogonal to p here
        u30, u31, u32 = b0 / n, b1 / n, b2 / n
        u20, u21, u22 = u31 * p2 - u32 * p1, u32 * p0 - u30 * p2, u30 * p1 - u31 * p0
    ls[L_P], ls[L_P + 1], ls[L_P + 2] = p0, p1, p2
    ls[L_U2], ls[L_U2 + 1], ls[L_U2 + 2] = u20, u21, u22
    ls[L_U3], ls[L_U3 + 1], ls[L_U3 + 2] = u30, u31, u32


@njit(**_JIT)
def _track_direction(ls: np.ndarray, x0: float, x1: float, x2: float) -> None:
    """Algorithm 1's P = X_d(t) - X_d(t-1) and its basis; keeps the last direction when |P| ~ 0."""
    if not math.isfinite(x0 + x1 + x2):  # a non-finite X_d never becomes X_d(t-1) nor the basis
        return
    had = ls[L_HAS_XDP] != 0.0
    px, py, pz = x0 - ls[L_XDP], x1 - ls[L_XDP + 1], x2 - ls[L_XDP + 2]
    ls[L_XDP], ls[L_XDP + 1], ls[L_XDP + 2] = x0, x1, x2
    ls[L_HAS_XDP] = 1.0
    if not had:
        return
    n = math.sqrt(px * px + py * py + pz * pz)
    if not n > ls[L_MINSTEP]:  # also False for NaN: keep the last direction
        return
    basis_update(ls, px / n, py / n, pz / n)


@njit(**_JIT)
def _track_direction_variant(
    ls: np.ndarray, x0: float, x1: float, x2: float, f0: float, f1: float, f2: float, dt: float
) -> None:
    """`_track_direction` with the direction variants (docs/stiffness.md): DIR_WINDOW replaces
    P by the windowed displacement W; a tangential threshold removes the component along
    F_ext = (f0, f1, f2). The direction still changes only on ticks where the target moved
    (|P| > min_step), and only to a candidate longer than min_step; else the last one is kept.
    A separate function, so the paper's path stays as short as it was."""
    if not math.isfinite(x0 + x1 + x2):  # a non-finite X_d never becomes X_d(t-1) nor the basis
        return
    had = ls[L_HAS_XDP] != 0.0
    px, py, pz = x0 - ls[L_XDP], x1 - ls[L_XDP + 1], x2 - ls[L_XDP + 2]
    ls[L_XDP], ls[L_XDP + 1], ls[L_XDP + 2] = x0, x1, x2
    ls[L_HAS_XDP] = 1.0
    if not had:
        return
    n = math.sqrt(px * px + py * py + pz * pz)
    if ls[L_DIRMODE] != DIR_STEP:  # W(t) = exp(-dT/T) W(t-1) + P(t), every tick
        if not math.isfinite(n):
            return  # a non-finite step never enters W (it would stay there)
        lam = math.exp(-dt / ls[L_DIRT])
        px = lam * ls[L_WIN] + px
        py = lam * ls[L_WIN + 1] + py
        pz = lam * ls[L_WIN + 2] + pz
        ls[L_WIN], ls[L_WIN + 1], ls[L_WIN + 2] = px, py, pz
        if not n > ls[L_MINSTEP]:
            return
        n = math.sqrt(px * px + py * py + pz * pz)
    elif not n > ls[L_MINSTEP]:  # also False for NaN: keep the last direction
        return
    th = ls[L_TANGTH]
    if th > 0.0:
        ff = f0 * f0 + f1 * f1 + f2 * f2
        if ff > th * th:  # in contact: the force direction is the surface normal (low friction)
            fn = math.sqrt(ff)
            n0, n1, n2 = f0 / fn, f1 / fn, f2 / fn
            d = px * n0 + py * n1 + pz * n2
            px, py, pz = px - d * n0, py - d * n1, pz - d * n2
            n = math.sqrt(px * px + py * py + pz * pz)
            if not n > ls[L_MINSTEP]:  # a pure press along the normal: keep the last direction
                return
    basis_update(ls, px / n, py / n, pz / n)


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
    """One tick of the built-in law in `ls` (desired position x, translational error e, twist
    error de, ||F_ext_trans|| f_norm and F_ext_trans f0..f2, which only the tangential direction
    variant reads): Algorithm 1, the learned law, or nothing (fixed)."""
    kind = int(ls[L_KIND])
    if kind != LAW_ADAPTIVE and kind != LAW_LEARNED:
        return
    po0, po1, po2 = ls[L_P], ls[L_P + 1], ls[L_P + 2]
    if ls[L_DIRMODE] == DIR_STEP and ls[L_TANGTH] == 0.0:  # the paper's P
        _track_direction(ls, x0, x1, x2)
    else:
        _track_direction_variant(ls, x0, x1, x2, f0, f1, f2, dt)
    tank = ls[L_HAS_TANK] != 0.0
    if kind == LAW_ADAPTIVE:
        if ls[L_HAS_FPREV] == 0.0:
            f_prev = f_norm
        else:
            f_prev = ls[L_FPREV]
            hz = ls[L_FHZ]
            if hz > 0.0:
                a = dt / (dt + 1.0 / (2.0 * math.pi * hz))
                f_norm = f_prev + a * (f_norm - f_prev)
        ls[L_FPREV] = f_norm
        ls[L_HAS_FPREV] = 1.0
        f_dot = (f_prev - f_norm) / dt
        if ls[L_ERRMODE] == ERR_FULL:
            x_err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        else:  # ERR_ALONG: the tracking error along the direction k_st acts on
            x_err = abs(ls[L_P] * e0 + ls[L_P + 1] * e1 + ls[L_P + 2] * e2)
        ls[L_FDOT] = f_dot
        ls[L_XERR] = x_err
        k = ls[L_KST]
        if not math.isfinite(x_err + f_dot + dt):  # explicit: k_st never depends on a NaN/inf input
            pass
        elif x_err > ls[L_XTH]:  # increase stiffness
            k = min(ls[L_KMAX], k + ls[L_ALPHA] * x_err * dt)
        elif f_dot > ls[L_FTH]:  # decrease stiffness
            k = max(ls[L_KMIN], k - ls[L_ALPHA] * 1e-2 * f_dot * dt)
    else:
        k = ls[L_KCMD]
        if not (ls[L_KMIN] <= k <= ls[L_KMAX]):  # explicit: a NaN or out-of-range command is never applied
            return
        if k == ls[L_KST] and not tank:
            return
    if tank:
        k = tank_guard(
            ls, L_TANK, ls[L_KST], po0, po1, po2, k, ls[L_P], ls[L_P + 1], ls[L_P + 2], ls[L_KMIN], e0, e1, e2
        )
        tank_dissipate(ls, L_TANK, ls[L_DPAR], ls[L_DPERP], ls[L_P], ls[L_P + 1], ls[L_P + 2], de0, de1, de2, dt)
    if k != ls[L_KST]:
        ls[L_KST] = k
        ls[L_KPAR] = k
        ls[L_DPAR] = ls[L_TWOZETA] * math.sqrt(k)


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
def _cholesky(a: np.ndarray, ao: int, lda: int, n: int) -> None:
    """In-place lower Cholesky factor of the symmetric n x n matrix whose lower triangle is at
    `a[ao:]` (row stride `lda`). A matrix that is not positive definite gives NaN (sqrt of a
    negative), which the torque check catches."""
    for j in range(n):
        rj = ao + j * lda
        s = a[rj + j]
        for k in range(j):
            v = a[rj + k]
            s -= v * v
        d = math.sqrt(s)
        a[rj + j] = d
        for i in range(j + 1, n):
            ri = ao + i * lda
            s = a[ri + j]
            for k in range(j):
                s -= a[ri + k] * a[rj + k]
            a[ri + j] = s / d


@njit(**_JIT)
def _chol_solve(a: np.ndarray, ao: int, lda: int, b: np.ndarray, bo: int, bs: int, n: int) -> None:
    """Solve (L L^T) x = b in place, L at `a[ao:]` (row stride lda), b at `b[bo + i * bs]`."""
    for i in range(n):
        s = b[bo + i * bs]
        for k in range(i):
            s -= a[ao + i * lda + k] * b[bo + k * bs]
        b[bo + i * bs] = s / a[ao + i * lda + i]
    for i in range(n - 1, -1, -1):
        s = b[bo + i * bs]
        for k in range(i + 1, n):
            s -= a[ao + k * lda + i] * b[bo + k * bs]
        b[bo + i * bs] = s / a[ao + i * lda + i]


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
def _rotation_error(c: np.ndarray, st: np.ndarray, i0: int) -> tuple[float, float, float]:
    """quat_error of the target's quaternion (in `c`) and the state's (at `st[i0 + 3:]`)."""
    return quat_error(c[C_QD], c[C_QD + 1], c[C_QD + 2], c[C_QD + 3], st[i0 + 3], st[i0 + 4], st[i0 + 5], st[i0 + 6])


# ---------------------------------------------------------------- the tick


@njit(**_JIT)
def tick(
    st: np.ndarray, m: np.ndarray, nle: np.ndarray, jac: np.ndarray, force: np.ndarray, c: np.ndarray, ls: np.ndarray
) -> int:
    """One control tick. `st` is the ArmState block [q, dq, tau, position, quaternion x y z w,
    linear, angular velocity] (`ArmState._from_engine`), `m`/`nle` Pinocchio's M (upper
    triangle) and C dq for that state, `jac` the 6 x n TCP Jacobian (LOCAL_WORLD_ALIGNED),
    `force` F_ext's force (3). Writes e, de, F_c, lambda and the command tau (gravity excluded)
    into `c` and returns the safety flags (F_*).

        e = [x_d - x_a; log(R_d R_a^T)], de = v_d - v_a, (Algorithm 1 on e), e clipped,
        F_c = K_c e + D_c de, tau_0 = K_null (q_home - q) - D_null dq,
        lambda = -(J M^-1 J^T + mu I)^-1 J M^-1 tau_0,
        tau = J^T (F_c + lambda) + tau_0 + C dq, then rate limit and saturation.

    With C_REFLEX set, the measured TCP speed (linear, angular) and joint speeds are divided by
    their limits, low-passed (C_RTAU) into C_SPEED / C_JSPEED, and F_SPEED / F_JSPEED report a
    ratio above 1 (the controller then holds). With C_BRAKE set (a reflex hold), C dq is left
    out and -D_brake dq added instead.
    """
    n = (st.shape[0] - 13) // 3
    i0 = 3 * n
    # pose error: position, and the rotation vector of q_d * conj(q_a) (shortest arc)
    pa0, pa1, pa2 = st[i0], st[i0 + 1], st[i0 + 2]
    xd0, xd1, xd2 = c[C_XD], c[C_XD + 1], c[C_XD + 2]
    e0, e1, e2 = xd0 - pa0, xd1 - pa1, xd2 - pa2
    e3, e4, e5 = _rotation_error(c, st, i0)
    de0 = c[C_VD] - st[i0 + 7]
    de1 = c[C_VD + 1] - st[i0 + 8]
    de2 = c[C_VD + 2] - st[i0 + 9]
    de3 = c[C_VD + 3] - st[i0 + 10]
    de4 = c[C_VD + 4] - st[i0 + 11]
    de5 = c[C_VD + 5] - st[i0 + 12]
    f0, f1, f2 = force[0], force[1], force[2]
    dt = c[C_DT]
    if c[C_SKIPLAW] == 0.0:  # Algorithm 1 sees the true (unclipped) error
        f_norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        law_step(ls, xd0, xd1, xd2, e0, e1, e2, de0, de1, de2, f_norm, f0, f1, f2, dt)
    x_err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    c[C_XERR] = x_err
    flags = 0
    maxp, maxr = c[C_MAXP], c[C_MAXR]
    if c[C_CLIPNORM] != 0.0:
        if x_err > maxp:
            s = maxp / x_err
            e0, e1, e2 = e0 * s, e1 * s, e2 * s
            flags |= F_CLIPPED
        r = math.sqrt(e3 * e3 + e4 * e4 + e5 * e5)
        if r > maxr:
            s = maxr / r
            e3, e4, e5 = e3 * s, e4 * s, e5 * s
            flags |= F_CLIPPED
        c[C_E], c[C_E + 1], c[C_E + 2], c[C_E + 3], c[C_E + 4], c[C_E + 5] = e0, e1, e2, e3, e4, e5
    else:
        c[C_E], c[C_E + 1], c[C_E + 2], c[C_E + 3], c[C_E + 4], c[C_E + 5] = e0, e1, e2, e3, e4, e5
        for i in range(6):
            lim = maxp if i < 3 else maxr
            v = c[C_E + i]
            if v > lim:
                c[C_E + i] = lim
                flags |= F_CLIPPED
            elif v < -lim:
                c[C_E + i] = -lim
                flags |= F_CLIPPED
        e0, e1, e2, e3, e4, e5 = c[C_E], c[C_E + 1], c[C_E + 2], c[C_E + 3], c[C_E + 4], c[C_E + 5]
    c[C_DE], c[C_DE + 1], c[C_DE + 2], c[C_DE + 3], c[C_DE + 4], c[C_DE + 5] = de0, de1, de2, de3, de4, de5
    if c[C_REFLEX] != 0.0:  # speed reflexes: the measured TCP twist and joint speeds against their limits
        v0, v1, v2 = st[i0 + 7], st[i0 + 8], st[i0 + 9]
        w0, w1, w2 = st[i0 + 10], st[i0 + 11], st[i0 + 12]
        r = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) * c[C_IVMAX]
        rw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2) * c[C_IWMAX]
        if rw > r:
            r = rw
        rj = 0.0
        for i in range(n):
            a = abs(st[n + i]) * c[C_IQDMAX + i]
            if a > rj:
                rj = a
        a = dt / (dt + c[C_RTAU])  # first-order low-pass: a one-sample spike is not a runaway
        r = c[C_SPEED] + a * (r - c[C_SPEED])
        rj = c[C_JSPEED] + a * (rj - c[C_JSPEED])
        if math.isfinite(r + rj):  # a NaN state never poisons the filters (its torque is caught below)
            c[C_SPEED] = r
            c[C_JSPEED] = rj
        if r > 1.0:
            flags |= F_SPEED
        if rj > 1.0:
            flags |= F_JSPEED

    # F_c = K_c e + D_c de
    if ls[L_MODAL] != 0.0:
        p0, p1, p2 = ls[L_P], ls[L_P + 1], ls[L_P + 2]
        kp, dp = ls[L_KPERP], ls[L_DPERP]
        sp = (ls[L_KPAR] - kp) * (p0 * e0 + p1 * e1 + p2 * e2) + (ls[L_DPAR] - dp) * (p0 * de0 + p1 * de1 + p2 * de2)
        kr, dr = ls[L_KROT], ls[L_DROT]
        c[C_F] = kp * e0 + dp * de0 + sp * p0
        c[C_F + 1] = kp * e1 + dp * de1 + sp * p1
        c[C_F + 2] = kp * e2 + dp * de2 + sp * p2
        c[C_F + 3] = kr * e3 + dr * de3
        c[C_F + 4] = kr * e4 + dr * de4
        c[C_F + 5] = kr * e5 + dr * de5
    else:
        for r in range(6):
            o = L_KD + 12 * r
            c[C_F + r] = (
                ls[o] * e0
                + ls[o + 1] * e1
                + ls[o + 2] * e2
                + ls[o + 3] * e3
                + ls[o + 4] * e4
                + ls[o + 5] * e5
                + ls[o + 6] * de0
                + ls[o + 7] * de1
                + ls[o + 8] * de2
                + ls[o + 9] * de3
                + ls[o + 10] * de4
                + ls[o + 11] * de5
            )

    # tau_0 and the dynamically consistent null-space term lambda
    kn, dn = c[C_KNULL], c[C_DNULL]
    for i in range(n):
        c[C_TAU0 + i] = kn * (c[C_QHOME + i] - st[i]) - dn * st[n + i]
    for i in range(n):  # M's upper triangle (Pinocchio's crba) as the factor's lower one
        for j in range(i + 1):
            c[C_WL + i * NMAX + j] = m[j, i]
    _cholesky(c, C_WL, NMAX, n)
    for k in range(6):  # X[:, k] = M^-1 J[k, :]^T
        for i in range(n):
            c[C_WX + i * 6 + k] = jac[k, i]
        _chol_solve(c, C_WL, NMAX, c, C_WX + k, 6, n)
    mu = c[C_MU]
    for r in range(6):  # A = J X + mu I (lower triangle), and y = X^T tau_0 = J M^-1 tau_0
        for k in range(r + 1):
            s = 0.0
            for i in range(n):
                s += jac[r, i] * c[C_WX + i * 6 + k]
            c[C_WA + r * 6 + k] = s + (mu if r == k else 0.0)
        s = 0.0
        for i in range(n):
            s += c[C_WX + i * 6 + r] * c[C_TAU0 + i]
        c[C_LAM + r] = s
    _cholesky(c, C_WA, 6, 6)
    _chol_solve(c, C_WA, 6, c, C_LAM, 1, 6)
    for r in range(6):
        c[C_LAM + r] = -c[C_LAM + r]
    # tau = J^T (F_c + lambda) + tau_0 + C dq; braking (reflex hold): - D_brake dq in place of C dq
    brake = c[C_BRAKE] != 0.0
    for i in range(n):
        s = c[C_TAU0 + i] - c[C_DBRAKE + i] * st[n + i] if brake else c[C_TAU0 + i] + nle[i]
        for r in range(6):
            s += jac[r, i] * (c[C_F + r] + c[C_LAM + r])
        c[C_TAU + i] = s
    flags |= limit_torque(c[C_TAU : C_TAU + n], c[C_PREV : C_PREV + n], c[C_TAUMAX : C_TAUMAX + n], c[C_RATE] * dt, n)
    return flags


@njit(**_JIT)
def errors(st: np.ndarray, force: np.ndarray, c: np.ndarray) -> float:
    """The unclipped pose and twist errors into c[C_E], c[C_DE] (for a Python law's `update`,
    which runs before `tick`); returns ||F_ext_trans||."""
    n = (st.shape[0] - 13) // 3
    i0 = 3 * n
    for i in range(3):
        c[C_E + i] = c[C_XD + i] - st[i0 + i]
    c[C_E + 3], c[C_E + 4], c[C_E + 5] = _rotation_error(c, st, i0)
    for i in range(6):
        c[C_DE + i] = c[C_VD + i] - st[i0 + 7 + i]
    return math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
