"""Stiffness laws: the strategy that decides K_c and D_c every control tick.

Three laws, picked by `ControllerConfig.stiffness` through `make_stiffness`:

- `SelfTuningStiffness` ("adaptive"): the paper's Algorithm 1, exactly as written.
- `FixedStiffness` ("low" / "high"): the paper's baselines diag(200,200,200,30,30,30) and
  diag(1000,1000,1000,30,30,30), D = 2 zeta sqrt(K) elementwise.
- `LearnedStiffness` ("learned"): a policy's predicted `k_st` (carried by the target) mapped
  through the same U Sigma U^T path (eqs. 5-8).

Hot-path contract. A law's state is the float64 array `s`, a record with named fields (layout
`_kernel.LAW`; `state` names them: `law.state.k_st`, `law.state.kd`); the built-in
laws' per-tick step (`_kernel.law_step`) runs inside the controller's compiled tick, and their
`update(xd, e, de, f_norm, dt)` runs the same step from Python. The tick then reads the
*modal* gains when `modal` is True:

    K_trans = k_perp I + (k_par - k_perp) p p^T,   D_trans = d_perp I + (d_par - d_perp) p p^T,
    K_rot = k_rot I,                               D_rot = d_rot I,

which is U Sigma U^T written out for U = [p, u2, u3] and Sigma = diag(k_par, k_perp, k_perp)
(an identity, not an approximation: u2 u2^T + u3 u3^T = I - p p^T). A law that is not of that
form (an anisotropic fixed diagonal, a full 6x6 target stiffness) sets `modal = False` and
keeps `kd`, the 6x12 matrix [K_c | D_c], current instead. `matrices()` returns the 6x6 K_c and
D_c, for modal laws built literally as U Sigma U^T (for the diagnostics and the tests; not per
tick).

Basis choice (u2, u3). U's first column is P/|P| (Algorithm 1). The other two are chosen for
continuity, not from a fixed reference axis, so they never jump between ticks: u2 is the
previous u2 projected onto the plane orthogonal to the new p and renormalised (Gram-Schmidt);
if the motion turned onto the old u2 (projection norm < 0.1), u3 is carried over the same way
and u2 = u3 x p instead. u3 = p x u2 always, so U is a right-handed rotation. The initial basis
is the base frame's axes (p = x); it is irrelevant while k_st = k_min, as Sigma_k is then
k_min I. When |P| <= `min_step` (1 um by default: the target did not move this tick, which is
most ticks, as targets arrive at 50-72 Hz and the controller runs at 1 kHz) the last
direction is kept: no NaN, no basis flip.

Variants (docs/stiffness.md; all off by default, so the default is Algorithm 1 exactly):
`x_err_norm="along_motion"` compares |p . X_err| instead of ||X_err|| with X_err_th (the
adaptive law); `direction="window"` takes p from the windowed displacement
W(t) = exp(-dT/T) W(t-1) + P(t) instead of the last step P(t); `tangential_force` removes the
component of the candidate direction along F_ext while ||F_ext_trans|| exceeds it (both
directional laws). The direction still changes only on ticks where the target moved.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from impact_hal.config import ControllerConfig
from impact_hal.control import _kernel as kern

if TYPE_CHECKING:
    from impact_hal.control.passivity import EnergyTank

__all__ = [
    "DIRECTION_MODES",
    "STIFFNESS_LAWS",
    "X_ERR_MODES",
    "FixedStiffness",
    "LearnedStiffness",
    "SelfTuningStiffness",
    "StiffnessLaw",
    "damping_from_stiffness",
    "make_stiffness",
    "orthonormal_basis",
]

Vec3 = Sequence[float]

X_ERR_MODES: dict[str, int] = {"full": kern.ERR_FULL, "along_motion": kern.ERR_ALONG}
DIRECTION_MODES: dict[str, int] = {"step": kern.DIR_STEP, "window": kern.DIR_WINDOW}


def _mode(table: dict[str, int], what: str, value: str) -> int:
    """The kernel code of a variant's name; a wrong name is one ValueError listing the valid ones."""
    try:
        return table[value]
    except (KeyError, TypeError):
        raise ValueError(f"{what} must be one of {list(table)}, got {value!r}") from None


def orthonormal_basis(p: Vec3, u2_prev: Vec3, u3_prev: Vec3) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(u2, u3) completing the unit vector `p` to a right-handed orthonormal basis [p, u2, u3],
    chosen as close as possible to the previous (u2, u3), so the basis moves continuously."""
    ls = np.zeros(kern.LAW_SIZE)
    law = kern.views(ls, kern.LAW)
    law.u2[:] = u2_prev
    law.u3[:] = u3_prev
    kern.basis_update(ls, float(p[0]), float(p[1]), float(p[2]))
    return tuple(law.u2.tolist()), tuple(law.u3.tolist())


def damping_from_stiffness(k: np.ndarray, zeta: float) -> np.ndarray:
    """D = 2 zeta sqrt(K) for a symmetric PSD K, by eigen-decomposition (shares K's eigenvectors)."""
    w, v = np.linalg.eigh(np.asarray(k, dtype=np.float64))
    return (v * (2.0 * zeta * np.sqrt(np.clip(w, 0.0, None)))) @ v.T


def _scalar(name: str, doc: str) -> Any:
    """A property for the scalar field `name` of the law's state (`_kernel.LAW`)."""
    i = kern.offset(kern.LAW, name)

    def get(self: StiffnessLaw) -> float:
        return float(self.s[i])

    def set_(self: StiffnessLaw, value: float) -> None:
        self.s[i] = value

    return property(get, set_, doc=doc)


def _vec3(name: str, doc: str) -> Any:
    """A property for the 3-vector field `name` of the law's state (`_kernel.LAW`), as a tuple."""
    i = kern.offset(kern.LAW, name)

    def get(self: StiffnessLaw) -> tuple[float, ...]:
        return tuple(self.s[i : i + 3].tolist())

    def set_(self: StiffnessLaw, value: Vec3) -> None:
        self.s[i : i + 3] = value

    return property(get, set_, doc=doc)


class StiffnessLaw(abc.ABC):
    """Strategy interface (see the module docstring for the hot-path contract).

    A law's state lives in `s`, a flat float64 array in the record layout `_kernel.LAW`, which the
    compiled tick reads and, for the built-in laws, updates; `state` holds numpy views of its
    fields by name (`state.k_st[0]`, `state.p`, `state.kd`), and the attributes below read and
    write the same fields. A law written in Python (a subclass that implements `update` and sets
    these attributes) keeps `kernel_kind = LAW_EXTERNAL`: the controller then calls its `update`
    every tick before the compiled rest of the tick.
    """

    name: ClassVar[str] = "law"
    kernel_kind: ClassVar[int] = kern.LAW_EXTERNAL
    uses_k_st: ClassVar[bool] = False  # reads a target's k_st (else a k_st it carries is counted as ignored)
    uses_stiffness: ClassVar[bool] = False  # reads a target's full 6x6 K (else counted as ignored)

    k_st = _scalar("k_st", "the stiffness along the motion direction (N/m)")
    k_par = _scalar("k_par", "modal gain along p (N/m)")
    k_perp = _scalar("k_perp", "modal gain orthogonal to p (N/m)")
    d_par = _scalar("d_par", "modal damping along p (Ns/m)")
    d_perp = _scalar("d_perp", "modal damping orthogonal to p (Ns/m)")
    k_rot = _scalar("k_rot", "rotational stiffness (Nm/rad)")
    d_rot = _scalar("d_rot", "rotational damping (Nms/rad)")
    p = _vec3("p", "the motion direction, U's first column")
    u2 = _vec3("u2", "U's second column")
    u3 = _vec3("u3", "U's third column")

    def __init__(self, k_min: float, k_rot: float, zeta: float) -> None:
        self.s = np.zeros(kern.LAW_SIZE)
        self.state = kern.views(self.s, kern.LAW)
        self.state.kind[0] = self.kernel_kind
        self.state.modal[0] = 1.0
        self.k_min = float(k_min)
        self.zeta = float(zeta)
        self.state.two_zeta[0] = 2.0 * zeta
        self.k_rot = float(k_rot)
        self.d_rot = 2.0 * zeta * math.sqrt(k_rot)
        self.d_min = 2.0 * zeta * math.sqrt(k_min)
        self.p = (1.0, 0.0, 0.0)
        self.u2 = (0.0, 1.0, 0.0)
        self.u3 = (0.0, 0.0, 1.0)

    k_min = _scalar("k_min", "the lower stiffness bound (N/m)")
    d_min = _scalar("d_min", "the damping at k_min")

    @property
    def modal(self) -> bool:
        """True: the gains are the modal ones; False: `kd` holds [K_c | D_c]."""
        return bool(self.state.modal[0])

    @modal.setter
    def modal(self, value: bool) -> None:
        self.state.modal[0] = 1.0 if value else 0.0

    @property
    def kd(self) -> np.ndarray:
        """[K_c | D_c] (6x12), current when `modal` is False: a writable view of `s`."""
        return self.state.kd

    @abc.abstractmethod
    def reset(self) -> None:
        """Back to the initial state (Algorithm 1's initialization)."""

    def restart(self, xd_prev: Vec3 | None) -> None:
        """`reset`, remembering `xd_prev` as X_d(t-1) (the pose held before), so the first
        target after a hold already defines the motion direction P."""
        self.reset()

    def on_target(self, position: Vec3, k_st: float | None, stiffness: np.ndarray | None) -> None:  # noqa: B027
        """Called once per newly accepted target (not per tick). Default: ignore target stiffness."""

    @abc.abstractmethod
    def update(self, xd: Vec3, e: Vec3, de: Vec3, f_norm: float, dt: float, force: Vec3 | None = None) -> None:
        """One tick: desired TCP position `xd`, translational pose error `e` = X_d - X_a and
        twist error `de`, translational F_ext magnitude `f_norm` (N), period `dt` (s), and
        optionally F_ext's force vector `force` (N, base frame; None: unknown, read as zero),
        which only the tangential direction variant uses. The controller's compiled tick
        passes both; a Python law (LAW_EXTERNAL) is called without `force`."""

    def basis(self) -> np.ndarray:
        """U = [p, u2, u3] as a 3x3 matrix (columns)."""
        st = self.state
        return np.stack((st.p, st.u2, st.u3), axis=1)

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """K_c and D_c (6x6). Modal laws: translational blocks U Sigma_k U^T and U Sigma_d U^T."""
        if not self.modal:
            return self.kd[:, :6].copy(), self.kd[:, 6:].copy()
        u = self.basis()
        k = np.zeros((6, 6))
        d = np.zeros((6, 6))
        k[:3, :3] = (u * np.array([self.k_par, self.k_perp, self.k_perp])) @ u.T
        d[:3, :3] = (u * np.array([self.d_par, self.d_perp, self.d_perp])) @ u.T
        k[3:, 3:] = self.k_rot * np.eye(3)
        d[3:, 3:] = self.d_rot * np.eye(3)
        return k, d

    def _compiled_update(
        self, xd: Vec3, e: Vec3, de: Vec3, f_norm: float, dt: float, force: Vec3 | None = None
    ) -> None:
        """The built-in laws' `update`: the same compiled step the controller's tick runs."""
        f = (0.0, 0.0, 0.0) if force is None else force
        kern.law_step(
            self.s,
            float(xd[0]),
            float(xd[1]),
            float(xd[2]),
            float(e[0]),
            float(e[1]),
            float(e[2]),
            float(de[0]),
            float(de[1]),
            float(de[2]),
            float(f_norm),
            float(f[0]),
            float(f[1]),
            float(f[2]),
            float(dt),
        )


class _DirectionalLaw(StiffnessLaw):
    """Shared by the self-tuning and learned laws: P = X_d(t) - X_d(t-1) sets U; k_st sets Sigma.

    Direction variants (default off: the paper's P): `direction="window"` with time constant
    `direction_window` (s), and `tangential_force` (N, None: off); module docstring and
    docs/stiffness.md.

    An optional `EnergyTank` (passivity guard) may veto the energy a stiffness change injects;
    its state then lives inside this law's `s` (the tank is bound to a view of it).
    """

    k_max = _scalar("k_max", "the upper stiffness bound (N/m)")
    min_step = _scalar("min_step", "|P| (m) below which the last direction is kept")
    window = _vec3("window", "direction='window': the windowed displacement W (m)")

    def __init__(
        self,
        k_min: float,
        k_max: float,
        k_rot: float,
        zeta: float,
        min_step: float = 1e-6,
        tank: EnergyTank | None = None,
        direction: str = "step",
        direction_window: float = 0.3,
        tangential_force: float | None = None,
    ) -> None:
        super().__init__(k_min, k_rot, zeta)
        if not 0.0 < k_min <= k_max:
            raise ValueError(f"need 0 < k_min <= k_max, got {k_min}, {k_max}")
        if not 0.0 < direction_window < math.inf:
            raise ValueError(f"direction_window must be a finite number > 0 (s), got {direction_window!r}")
        if tangential_force is not None and not 0.0 < tangential_force < math.inf:
            raise ValueError(f"tangential_force must be a finite number > 0 (N) or None, got {tangential_force!r}")
        st = self.state
        st.dir_mode[0] = _mode(DIRECTION_MODES, "direction", direction)
        self.direction = direction
        self.direction_window = float(direction_window)
        st.dir_t[0] = self.direction_window
        self.tangential_force = None if tangential_force is None else float(tangential_force)
        st.tang_th[0] = 0.0 if tangential_force is None else float(tangential_force)
        self.k_max = float(k_max)
        self.min_step = float(min_step)
        self.tank = tank
        if tank is not None:
            tank.bind(self.s, kern.offset(kern.LAW, "tank"))
            st.has_tank[0] = 1.0
        self.reset()

    def reset(self) -> None:
        st = self.state
        st.k_st[0] = st.k_par[0] = st.k_perp[0] = st.k_min[0]
        st.d_par[0] = st.d_perp[0] = st.d_min[0]
        st.has_xd_prev[0] = 0.0
        if not (np.isfinite(st.p).all() and np.isfinite(st.u2).all() and np.isfinite(st.u3).all()):
            self.p, self.u2, self.u3 = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)  # a corrupted basis
        st.window[:] = 0.0
        if self.tank is not None:
            self.tank.reset()

    def restart(self, xd_prev: Vec3 | None) -> None:
        # the tank keeps its energy: holds must not become a way to refill it
        energy = None if self.tank is None else self.tank.energy
        self.reset()
        if self.tank is not None and energy is not None:
            self.tank.energy = energy
        if xd_prev is not None:
            self.state.xd_prev[:] = xd_prev
            self.state.has_xd_prev[0] = 1.0

    def update(self, xd: Vec3, e: Vec3, de: Vec3, f_norm: float, dt: float, force: Vec3 | None = None) -> None:
        """The public Python path: non-finite input raises ValueError and changes nothing (the
        controller's compiled tick gets only targets its safety checks accepted)."""
        for name, value in (("xd", xd), ("e", e), ("de", de), ("f_norm", f_norm), ("dt", dt), ("force", force)):
            if value is not None and not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
                raise ValueError(f"{type(self).__name__}.update: {name} must be finite, got {value!r}")
        if not dt > 0.0:
            raise ValueError(f"{type(self).__name__}.update: dt must be > 0 s, got {dt!r}")
        self._compiled_update(xd, e, de, f_norm, dt, force)


class SelfTuningStiffness(_DirectionalLaw):
    """Algorithm 1 of the paper, exactly (`_kernel.law_step`), unless a variant is chosen.

    Per tick: if ||X_err|| > X_err_th, k_st = min(k_max, k_st + alpha ||X_err|| dT); elif
    F_dot > F_dot_th, k_st = max(k_min, k_st - alpha 1e-2 F_dot dT), with the force drop rate
    F_dot = (||F_ext_trans(t-1)|| - ||F_ext_trans(t)||) / dT (positive when the force drops; 0
    on the first tick). k_st(0) = k_min.

    The raw drop rate of a 1 kHz F/T signal is noisy (0.1 N of noise reads as 100 N/s). The
    law is implemented as written; `force_filter_hz` (default None: off) adds an optional
    first-order low-pass on ||F_ext_trans|| before differencing.

    `x_err_norm="along_motion"` (default "full": the paper) puts |p . X_err|, the tracking
    error along the direction k_st acts on (p after this tick's update), in place of
    ||X_err|| in both branches' conditions and in the increase; the direction variants are
    `_DirectionalLaw`'s. docs/stiffness.md says why.
    """

    name = "adaptive"
    kernel_kind = kern.LAW_ADAPTIVE

    alpha = _scalar("alpha", "Algorithm 1's alpha")
    x_err_th = _scalar("x_err_th", "Algorithm 1's X_err_th (m)")
    f_dot_th = _scalar("f_dot_th", "Algorithm 1's F_dot_th (N/s)")
    f_dot = _scalar("f_dot", "the last tick's force drop rate (N/s)")
    x_err = _scalar("x_err", "the last tick's ||X_err|| (m), or |p . X_err| with x_err_norm='along_motion'")

    def __init__(
        self,
        k_min: float = 200.0,
        k_max: float = 1000.0,
        k_rot: float = 30.0,
        zeta: float = 0.7,
        alpha: float = 1000.0,
        x_err_th: float = 0.05,
        f_dot_th: float = 2.0,
        min_step: float = 1e-6,
        force_filter_hz: float | None = None,
        tank: EnergyTank | None = None,
        x_err_norm: str = "full",
        direction: str = "step",
        direction_window: float = 0.3,
        tangential_force: float | None = None,
    ) -> None:
        if force_filter_hz is not None and force_filter_hz <= 0.0:
            raise ValueError(f"force_filter_hz must be > 0 or None, got {force_filter_hz}")
        err_mode = _mode(X_ERR_MODES, "x_err_norm", x_err_norm)
        super().__init__(k_min, k_max, k_rot, zeta, min_step, tank, direction, direction_window, tangential_force)
        self.x_err_norm = x_err_norm
        self.state.err_mode[0] = err_mode
        self.alpha = float(alpha)
        self.x_err_th = float(x_err_th)
        self.f_dot_th = float(f_dot_th)
        self.force_filter_hz = force_filter_hz
        self.state.f_hz[0] = 0.0 if force_filter_hz is None else float(force_filter_hz)

    def reset(self) -> None:
        super().reset()
        st = self.state
        st.has_f_prev[0] = 0.0
        st.f_dot[0] = 0.0
        st.x_err[0] = 0.0


class LearnedStiffness(_DirectionalLaw):
    """k_st predicted by a policy, carried by `ImpedanceTarget.k_st`, clamped to [k_min, k_max]
    and mapped through U Sigma U^T with U from the target motion direction P (eqs. 5-8).

    A target without `k_st` keeps the last one (k_min initially). A target carrying a full 6x6
    `stiffness` is applied as given, with D = 2 zeta sqrt(K) by eigen-decomposition, until a
    target without one arrives.
    """

    name = "learned"
    kernel_kind = kern.LAW_LEARNED
    uses_k_st = True
    uses_stiffness = True

    def __init__(
        self,
        k_min: float = 200.0,
        k_max: float = 1000.0,
        k_rot: float = 30.0,
        zeta: float = 0.7,
        min_step: float = 1e-6,
        tank: EnergyTank | None = None,
        direction: str = "step",
        direction_window: float = 0.3,
        tangential_force: float | None = None,
    ) -> None:
        super().__init__(k_min, k_max, k_rot, zeta, min_step, tank, direction, direction_window, tangential_force)

    def reset(self) -> None:
        super().reset()
        self.modal = True
        self.state.k_cmd[0] = self.state.k_min[0]

    def on_target(self, position: Vec3, k_st: float | None, stiffness: np.ndarray | None) -> None:
        if stiffness is not None:
            k = np.asarray(stiffness, dtype=np.float64)
            self.kd[:, :6] = k
            self.kd[:, 6:] = damping_from_stiffness(k, self.zeta)
            self.modal = False
            return
        self.modal = True
        if k_st is not None and math.isfinite(k_st):
            self.state.k_cmd[0] = min(self.k_max, max(self.k_min, float(k_st)))


class FixedStiffness(StiffnessLaw):
    """Constant diagonal K_c = diag(k), D_c = 2 zeta sqrt(K_c) elementwise (the paper's baselines).

    Translationally and rotationally isotropic diagonals (the paper's) run on the modal path.
    """

    name = "fixed"
    kernel_kind = kern.LAW_FIXED

    def __init__(self, diagonal: Sequence[float], zeta: float = 0.7) -> None:
        k = np.asarray(diagonal, dtype=np.float64)
        if k.shape != (6,) or not np.all(np.isfinite(k)) or np.any(k < 0.0):
            raise ValueError(f"FixedStiffness needs 6 finite non-negative numbers, got {diagonal!r}")
        super().__init__(float(k[0]), float(k[3]), zeta)
        self.diagonal = k
        d = 2.0 * zeta * np.sqrt(k)
        self.kd[:, :6] = np.diag(k)
        self.kd[:, 6:] = np.diag(d)
        self.modal = bool(np.all(k[:3] == k[0]) and np.all(k[3:] == k[3]))
        self.k_st = float(k[0])
        self.k_par = self.k_perp = float(k[0])
        self.d_par = self.d_perp = float(d[0])
        self.k_rot = float(k[3])
        self.d_rot = float(d[3])

    @classmethod
    def isotropic(cls, k_trans: float, k_rot: float, zeta: float = 0.7) -> FixedStiffness:
        """diag(k_trans x3, k_rot x3), e.g. the paper's low (200, 30) and high (1000, 30)."""
        return cls((k_trans,) * 3 + (k_rot,) * 3, zeta)

    def reset(self) -> None:
        """Nothing to reset: the law has no state."""

    def update(self, xd: Vec3, e: Vec3, de: Vec3, f_norm: float, dt: float, force: Vec3 | None = None) -> None:
        """Constant gains: nothing to do."""


def _tank(config: ControllerConfig) -> EnergyTank | None:
    if not config.passivity_guard:
        return None
    from impact_hal.control.passivity import EnergyTank

    return EnergyTank(config.tank_energy_max)


def _direction(config: ControllerConfig) -> dict[str, Any]:
    """The direction variant's keyword arguments of the directional laws."""
    return {
        "direction": config.direction,
        "direction_window": config.direction_window,
        "tangential_force": config.tangential_force_th if config.direction_tangential else None,
    }


def _adaptive(config: ControllerConfig) -> StiffnessLaw:
    return SelfTuningStiffness(
        k_min=config.k_min,
        k_max=config.k_max,
        k_rot=config.k_rot,
        zeta=config.zeta,
        alpha=config.alpha,
        x_err_th=config.x_err_th,
        f_dot_th=config.f_dot_th,
        min_step=config.min_step,
        force_filter_hz=config.force_filter_hz or None,
        tank=_tank(config),
        x_err_norm=config.x_err_norm,
        **_direction(config),
    )


def _low(config: ControllerConfig) -> StiffnessLaw:
    return FixedStiffness.isotropic(config.k_min, config.k_rot, config.zeta)


def _high(config: ControllerConfig) -> StiffnessLaw:
    return FixedStiffness.isotropic(config.k_max, config.k_rot, config.zeta)


def _learned(config: ControllerConfig) -> StiffnessLaw:
    return LearnedStiffness(
        config.k_min,
        config.k_max,
        config.k_rot,
        config.zeta,
        min_step=config.min_step,
        tank=_tank(config),
        **_direction(config),
    )


STIFFNESS_LAWS: dict[str, Callable[[ControllerConfig], StiffnessLaw]] = {
    "adaptive": _adaptive,
    "low": _low,
    "high": _high,
    "learned": _learned,
}


def make_stiffness(config: ControllerConfig) -> StiffnessLaw:
    """The stiffness law named by `config.stiffness` ("adaptive", "low", "high", "learned")."""
    try:
        factory = STIFFNESS_LAWS[config.stiffness]
    except KeyError:
        raise ValueError(f"unknown stiffness law {config.stiffness!r}; valid: {sorted(STIFFNESS_LAWS)}") from None
    return factory(config)
