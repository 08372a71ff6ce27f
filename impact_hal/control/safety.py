"""Safety, enforced inside the controller before any torque leaves it.

- `TargetGuard`: a target with NaN/inf anywhere (checked on the raw numbers, since targets can
  arrive as raw arrays or decoded wire messages that never went through `ImpedanceTarget`'s
  validation), a non-unit quaternion, a jump beyond `max_target_jump` / `max_target_rotation_jump`
  from the last accepted target (or the held pose), a position outside the workspace box, or a
  feed-forward twist beyond `max_twist_linear` / `max_twist_angular` is rejected; the
  controller then holds the last safe target at k_min.
- `clip_twist`: an accepted twist above `twist_clip_*` is scaled down to it (by norm).
- `check_stiffness` / `clamp_stiffness`: a target's full 6x6 K must be symmetric positive
  semi-definite (else rejected); eigenvalues above the translational / rotational bounds are
  clamped (congruence, so the result stays PSD).
- Speed reflexes: the compiled tick compares the measured TCP twist and joint speeds with
  their limits (`_kernel.F_SPEED`, `F_JSPEED`); the controller then holds (docs/safety.md).
- `clip_error`: SERL-style Cartesian error clipping, by norm (default, keeps the direction) or
  per axis.
- `TorqueLimiter`: libfranka-style torque-rate limit (1 Nm per ms by default) then saturation
  at `RobotSpec.tau_max`; a non-finite torque is never output (the previous command is ramped
  toward zero at the rate limit instead).

Every event is counted in `SafetyCounters`. The per-tick parts (error clipping, the torque
limiter) run inside the controller's compiled tick (`_kernel.tick`); `clip_error` here is the
plain reference the tests compare it with, and `TorqueLimiter` calls the compiled limiter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np

from impact_hal.config import SafetyConfig
from impact_hal.control import _kernel as kern

__all__ = [
    "Rejection",
    "SafetyCounters",
    "TargetGuard",
    "TorqueLimiter",
    "check_stiffness",
    "clamp_stiffness",
    "clip_error",
    "clip_twist",
]

QUAT_TOL = 1e-3  # |norm - 1| accepted on raw quaternions (renormalised); beyond: rejected


class Rejection(IntEnum):
    """Why a target was not applied."""

    NONE = 0
    NONFINITE = 1
    JUMP = 2
    WORKSPACE = 3
    STALE = 4
    INVALID = 5
    NONFINITE_TORQUE = 6  # the computed torque itself was NaN/inf
    TWIST = 7  # the feed-forward twist exceeds the hard limit (SafetyConfig.max_twist_*)
    STIFFNESS = 8  # a full K (or D) that is not finite, symmetric and positive semi-definite
    SPEED = 9  # the TCP speed reflex fired (SafetyConfig.max_tcp_*_speed)
    JOINT_SPEED = 10  # the joint speed reflex fired (SafetyConfig.max_joint_speed)


_NONE, _NONFINITE, _JUMP, _WORKSPACE, _INVALID, _TWIST = (
    Rejection.NONE,
    Rejection.NONFINITE,
    Rejection.JUMP,
    Rejection.WORKSPACE,
    Rejection.INVALID,
    Rejection.TWIST,
)  # module constants: enum attribute lookups are slow on the per-target path


@dataclass(frozen=True, slots=True)
class SafetyCounters:
    """Event counts since the controller's last reset (ticks, or targets for target_*)."""

    torque_saturated: int = 0  # ticks with at least one joint clipped to tau_max
    torque_rate_limited: int = 0  # ticks with at least one joint rate limited
    torque_nonfinite: int = 0  # ticks whose computed torque was NaN/inf (never output)
    error_clipped: int = 0  # ticks whose Cartesian error was clipped
    target_nonfinite: int = 0  # targets rejected for NaN/inf
    target_invalid: int = 0  # targets rejected as malformed (shape, non-unit quaternion, bad k_st)
    target_jump: int = 0  # targets rejected for a jump from the last accepted one
    target_workspace: int = 0  # targets rejected for leaving the workspace box
    target_stale: int = 0  # ticks on which the target was older than the timeout
    hold_ticks: int = 0  # ticks spent holding the last safe target at k_min
    twist_clipped: int = 0  # accepted targets whose feed-forward twist was clipped to the clip limit
    target_twist: int = 0  # targets rejected for a twist beyond the hard limit
    stiffness_clamped: int = 0  # accepted targets whose full K had eigenvalues clamped to the bounds
    target_stiffness: int = 0  # targets rejected for a full K/D not finite, symmetric and PSD
    speed_reflex: int = 0  # TCP speed reflex events (each starts a hold)
    joint_speed_reflex: int = 0  # joint speed reflex events (each starts a hold)
    ignored_fields: int = 0  # accepted targets carrying k_st or K that the active law ignores

    @property
    def targets_rejected(self) -> int:
        return (
            self.target_nonfinite
            + self.target_invalid
            + self.target_jump
            + self.target_workspace
            + self.target_twist
            + self.target_stiffness
        )


class Counters:
    """The mutable counters the hot path increments; `snapshot()` freezes them."""

    __slots__ = tuple(SafetyCounters.__dataclass_fields__)

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def snapshot(self) -> SafetyCounters:
        return SafetyCounters(*(getattr(self, n) for n in self.__slots__))


def _finite(values: Sequence[float]) -> bool:
    # sum() propagates NaN and inf (inf - inf = NaN); only absurd finite values could overflow.
    return math.isfinite(sum(values))


class TargetGuard:
    """Checks a candidate target's raw numbers against the last accepted one (see module doc)."""

    def __init__(self, config: SafetyConfig) -> None:
        self.max_jump = config.max_target_jump
        self.max_rot_jump = config.max_target_rotation_jump
        self._cos_half_rot_jump = math.cos(0.5 * min(self.max_rot_jump, math.pi))
        self.lo = tuple(float(v) for v in config.workspace_min)
        self.hi = tuple(float(v) for v in config.workspace_max)
        self.max_twist_linear = float(config.max_twist_linear)
        self.max_twist_angular = float(config.max_twist_angular)

    def check(
        self,
        position: Sequence[float],
        quaternion: Sequence[float],
        twist: Sequence[float],
        ref_position: Sequence[float],
        ref_quaternion: Sequence[float],
        k_st: float | None = None,
        stiffness: Sequence[float] | None = None,
    ) -> Rejection:
        """`Rejection.NONE` if the target (position 3, quaternion x,y,z,w 4, twist 6) may be applied."""
        if len(position) != 3 or len(quaternion) != 4 or len(twist) != 6:
            return _INVALID
        if not math.isfinite(sum(position) + sum(quaternion) + sum(twist)):  # NaN/inf propagate through sum
            return _NONFINITE
        if k_st is not None:
            if not math.isfinite(k_st):
                return _NONFINITE
            if k_st <= 0.0:
                return _INVALID
        if stiffness is not None and not _finite(stiffness):
            return _NONFINITE
        qx, qy, qz, qw = quaternion
        qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(qn - 1.0) > QUAT_TOL:
            return _INVALID
        x, y, z = position
        lo, hi = self.lo, self.hi
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            return _WORKSPACE
        dx, dy, dz = x - ref_position[0], y - ref_position[1], z - ref_position[2]
        if dx * dx + dy * dy + dz * dz > self.max_jump * self.max_jump:
            return _JUMP
        rx, ry, rz, rw = ref_quaternion  # unit (accepted before): cos(angle / 2) = |<q, ref>| / |q|
        d = abs(qx * rx + qy * ry + qz * rz + qw * rw) / qn
        if d < self._cos_half_rot_jump:
            return _JUMP
        v0, v1, v2, w0, w1, w2 = twist
        vl, wl = self.max_twist_linear, self.max_twist_angular
        if v0 * v0 + v1 * v1 + v2 * v2 > vl * vl or w0 * w0 + w1 * w1 + w2 * w2 > wl * wl:
            return _TWIST
        return _NONE


def clip_twist(twist: list[float], max_linear: float, max_angular: float) -> bool:
    """Scale the linear and the angular part of `twist` (6, in place) down to their limits by
    norm (direction kept); True if anything was clipped."""
    return clip_error(twist, max_linear, max_angular, "norm")


MAX_STIFFNESS_ENTRY = 1e12  # |K_ij| above this is no physical stiffness (steel contact is ~1e9 N/m): rejected


def check_stiffness(k: np.ndarray, tol: float) -> bool:
    """True if the 6x6 `k` (finite) is symmetric (max |K - K^T| <= tol max(1, max |K|)) and
    positive semi-definite (smallest eigenvalue >= -tol max(1, max |K|)), with no entry beyond
    `MAX_STIFFNESS_ENTRY`. Entries near the float limit would overflow K + K^T, and LAPACK may
    not converge on them: such a K is refused, never allowed to raise into the control loop."""
    peak = float(np.abs(k).max())
    if not peak <= MAX_STIFFNESS_ENTRY:
        return False
    scale = tol * max(1.0, peak)
    if float(np.abs(k - k.T).max()) > scale:
        return False
    try:
        return float(np.linalg.eigvalsh(0.5 * (k + k.T)).min()) >= -scale
    except np.linalg.LinAlgError:
        return False


def clamp_stiffness(k: np.ndarray, k_trans_max: float, k_rot_max: float) -> tuple[np.ndarray, bool]:
    """K with the eigenvalues of its translational block clipped to [0, k_trans_max] and of its
    rotational block to [0, k_rot_max], and whether anything changed.

    K' = T K T with T = blockdiag(T_t, T_r), T_b = V diag(sqrt(min(w, max) / w)) V^T from each
    block's eigen-decomposition A = V diag(w) V^T: T_b A T_b = V diag(min(w, max)) V^T is the
    clipped block, and a congruence keeps K' symmetric PSD (a clipped diagonal with the coupling
    blocks left as sent could lose that)."""
    k = 0.5 * (k + k.T)
    t = np.eye(6)
    changed = False
    for i0, bound in ((0, k_trans_max), (3, k_rot_max)):
        w, v = np.linalg.eigh(k[i0 : i0 + 3, i0 : i0 + 3])
        w = np.clip(w, 0.0, None)
        if float(w.max()) > bound:
            scale = np.where(w > bound, np.sqrt(bound / np.where(w > 0.0, w, 1.0)), 1.0)
            t[i0 : i0 + 3, i0 : i0 + 3] = (v * scale) @ v.T
            changed = True
    if not changed:
        return k, False
    out = t @ k @ t
    return 0.5 * (out + out.T), True


def clip_error(
    e: list[float], max_position: float, max_orientation: float, mode: Literal["norm", "axis"] = "norm"
) -> bool:
    """Clip the 6-D pose error [position; rotation vector] in place; True if anything was clipped.

    "norm" scales each 3-vector down to its limit (direction kept); "axis" clips every
    component to +/- the limit (SERL's franka impedance controller).
    """
    clipped = False
    if mode == "norm":
        for i0, lim in ((0, max_position), (3, max_orientation)):
            a, b, c = e[i0], e[i0 + 1], e[i0 + 2]
            n = math.sqrt(a * a + b * b + c * c)
            if n > lim:
                s = lim / n
                e[i0], e[i0 + 1], e[i0 + 2] = a * s, b * s, c * s
                clipped = True
        return clipped
    for i in range(6):
        lim = max_position if i < 3 else max_orientation
        v = e[i]
        if v > lim:
            e[i] = lim
            clipped = True
        elif v < -lim:
            e[i] = -lim
            clipped = True
    return clipped


class TorqueLimiter:
    """Rate limit (|tau - tau_prev| <= rate * dt, as libfranka's limitRate) then saturation at
    +/- tau_max. Since tau_prev is itself within the limits, the result satisfies both.

    The rule is `_kernel.limit_torque`, the same compiled function the controller's tick ends with.
    """

    def __init__(self, tau_max: Sequence[float], rate_limit: float) -> None:
        self.tau_max = [float(v) for v in tau_max]
        if not all(v > 0.0 for v in self.tau_max):
            raise ValueError("tau_max must be positive")
        if not rate_limit > 0.0:
            raise ValueError(f"rate_limit must be > 0, got {rate_limit}")
        self.rate_limit = float(rate_limit)
        self._tau_max = np.array(self.tau_max)
        self._prev = np.zeros(len(self.tau_max))
        self.nonfinite = False  # the last requested torque was NaN/inf

    @property
    def prev(self) -> list[float]:
        """The last command output (the next one is rate limited around it)."""
        return self._prev.tolist()

    def reset(self, tau: Sequence[float] | None = None) -> None:
        """Forget the last command (the next one ramps from `tau`, default zero)."""
        if tau is None:
            self._prev[:] = 0.0
        else:
            self._prev[:] = np.clip(np.asarray(tau, dtype=np.float64), -self._tau_max, self._tau_max)

    def apply(self, tau: list[float], dt: float, counters: Counters, offset: list[float] | None = None) -> list[float]:
        """The command to send for the requested `tau` (+ `offset`, if given): lists of floats in,
        a new list out."""
        n = len(self.tau_max)
        if len(tau) != n or (offset is not None and len(offset) != n):
            raise ValueError(f"expected {n} torques, got {len(tau)}" + ("" if offset is None else f" + {len(offset)}"))
        buf = np.array(tau, dtype=np.float64)
        if offset is not None:
            buf += np.asarray(offset, dtype=np.float64)
        flags = kern.limit_torque(buf, self._prev, self._tau_max, self.rate_limit * dt, n)
        count_torque_flags(counters, flags)
        self.nonfinite = bool(flags & kern.F_NONFINITE)
        return buf.tolist()


def count_torque_flags(counters: Counters, flags: int) -> None:
    """Count the events `_kernel.limit_torque` / `_kernel.tick` reported in `flags`."""
    if flags & kern.F_NONFINITE:
        counters.torque_nonfinite += 1
    if flags & kern.F_RATE:
        counters.torque_rate_limited += 1
    if flags & kern.F_SATURATED:
        counters.torque_saturated += 1
    if flags & kern.F_CLIPPED:
        counters.error_clipped += 1
