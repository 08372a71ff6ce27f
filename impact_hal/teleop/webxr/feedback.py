"""What the teleop page shows, computed on the server: the paper's force gauge (below / within /
above a band), the haptic pulse above the band, the F_ext arrow and the stiffness ellipsoid, all
in the headset's frame through a `Calibration` of that frame to the robot base.

Pure functions over numpy arrays (no I/O, no transport types), so the page only draws what it
is sent and everything it draws is tested here.

Frames: the headset reports poses in its WebXR ``local-floor`` reference space (x right, y up,
z toward the operator at session start). The robot base frame is ``panda_link0``. A calibration
is the rigid map ``p_robot = R p_xr + t``: `R` is the clutch mapping's ``device_to_robot``
(`ClutchConfig`, `OPENXR_TO_ROBOT` for an operator facing the robot's +x), `t` is measured by
touching the gripper's fingertips with the controller (`Calibration.fit`). Until then the page
draws the arrow at the hand, not at the TCP (it cannot know where the robot is).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "ELLIPSOID_M_PER_N_PER_M",
    "HAPTIC_MIN",
    "Calibration",
    "Ellipsoid",
    "ForceBand",
    "ellipsoid",
]

ELLIPSOID_M_PER_N_PER_M = 1e-4  # semi-axis per N/m at the hand: 200 N/m -> 2 cm, 1000 N/m -> 10 cm
HAPTIC_MIN = 0.2  # pulse intensity just above the band (a weaker buzz is hard to feel)


@dataclass(frozen=True)
class ForceBand:
    """The gauge's band on |F_ext| (N): the paper's cue says whether the force is below, within
    or above it (the task operator's `impact_hal.tasks.GaugeBand` by default)."""

    low: float = 12.0
    high: float = 36.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0.0 <= self.low < self.high):
            raise ValueError(f"force band needs 0 <= low < high (N), got [{self.low}, {self.high}]")

    def read(self, force: float) -> str:
        """``below``, ``within`` or ``above`` (the band's edges are within)."""
        if force < self.low:
            return "below"
        return "above" if force > self.high else "within"

    def haptic(self, force: float) -> float:
        """Pulse intensity in [0, 1]: 0 up to the band's top, then from `HAPTIC_MIN` growing
        linearly with the excess, saturating one band width above it."""
        excess = force - self.high
        if not excess > 0.0:
            return 0.0
        return min(1.0, HAPTIC_MIN + (1.0 - HAPTIC_MIN) * excess / (self.high - self.low))


def _points(value: Sequence[Sequence[float]] | np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: expected finite (N, 3) points, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class Calibration:
    """``p_robot = rotation @ p_xr + translation`` (module doc). `translation` is None until
    measured; `points` touch points were used, with `residual` (m, RMS) left over."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray | None = None
    points: int = 0
    residual: float = 0.0

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0.0:
            raise ValueError("calibration rotation must be a 3x3 rotation matrix")
        r.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        if self.translation is not None:
            t = np.array(self.translation, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(t)):
                raise ValueError("calibration translation must be finite")
            t.setflags(write=False)
            object.__setattr__(self, "translation", t)

    @property
    def calibrated(self) -> bool:
        return self.translation is not None

    def fit(self, xr_points: Sequence[Sequence[float]], robot_points: Sequence[Sequence[float]]) -> Calibration:
        """The translation that best maps the controller positions `xr_points` onto the TCP
        positions `robot_points` (least squares with this rotation: the mean offset), and the
        RMS residual. A residual that grows with the spread of the points means the rotation is
        off (the session did not start facing the robot's +x)."""
        xr, rb = _points(xr_points, "xr_points"), _points(robot_points, "robot_points")
        if len(xr) != len(rb) or len(xr) == 0:
            raise ValueError(f"calibration needs matching, non-empty point lists, got {len(xr)} and {len(rb)}")
        mapped = xr @ self.rotation.T
        t = np.mean(rb - mapped, axis=0)
        residual = float(np.sqrt(np.mean(np.sum((mapped + t - rb) ** 2, axis=1))))
        return Calibration(self.rotation, t, len(xr), residual)

    def to_xr_point(self, p_robot: np.ndarray) -> np.ndarray:
        """A base-frame point in the headset frame (needs `calibrated`)."""
        if self.translation is None:
            raise ValueError("not calibrated: no translation between the headset and the robot base yet")
        return self.rotation.T @ (np.asarray(p_robot, dtype=np.float64) - self.translation)

    def to_xr_vector(self, v_robot: np.ndarray) -> np.ndarray:
        """A base-frame vector (force, axis) in the headset frame."""
        return self.rotation.T @ np.asarray(v_robot, dtype=np.float64)

    def as_dict(self) -> dict[str, Any]:
        return {"calibrated": self.calibrated, "points": self.points, "residual": round(self.residual, 4)}


@dataclass(frozen=True)
class Ellipsoid:
    """The translational stiffness ellipsoid: principal stiffnesses (N/m, ascending), their axes
    as the rows of `axes` (unit vectors in the frame asked for, right-handed) and the semi-axes
    (m, `ELLIPSOID_M_PER_N_PER_M` per N/m)."""

    stiffness: np.ndarray
    axes: np.ndarray
    radii: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        return {
            "stiffness": [round(float(k), 2) for k in self.stiffness],
            "axes": [[round(float(x), 5) for x in row] for row in self.axes],
            "radii": [round(float(r), 5) for r in self.radii],
        }


def ellipsoid(k_trans: np.ndarray, rotation: np.ndarray | None = None) -> Ellipsoid:
    """The ellipsoid of the 3x3 translational block of K (base frame), its axes expressed in the
    headset frame when `rotation` (robot_from_xr) is given."""
    k = np.asarray(k_trans, dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise ValueError(f"stiffness must be a finite 3x3 matrix, got shape {k.shape}")
    eig, vec = np.linalg.eigh(0.5 * (k + k.T))
    if np.linalg.det(vec) < 0.0:
        vec[:, 2] = -vec[:, 2]
    if rotation is not None:
        vec = np.asarray(rotation, dtype=np.float64).T @ vec
    eig = np.clip(eig, 0.0, None)
    return Ellipsoid(eig, vec.T.copy(), eig * ELLIPSOID_M_PER_N_PER_M)
