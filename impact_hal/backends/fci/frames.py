"""Frame helpers shared by the FCI devices: transforms from config, libfranka's column-major
matrices, wrench reference-point shifts, and the arm kinematics other devices read."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from impact_hal import geometry
from impact_hal.types import Pose

__all__ = [
    "GRAVITY",
    "KinematicsSource",
    "LatestSlot",
    "ToolKinematics",
    "column_major",
    "cross3",
    "flange_to_tcp",
    "from_column_major",
    "inverse_transform",
    "parse_transform",
    "shift_torque",
]

GRAVITY = np.array([0.0, 0.0, -9.81])  # base frame; libfranka's O_ddP_O is hard-coded to the same


def parse_transform(value: Any, where: str = "transform") -> np.ndarray:
    """A 4x4 homogeneous transform from a `Pose`, a 4x4 nested list, or a 7-vector
    ``[x, y, z, qx, qy, qz, qw]`` (quaternion scalar-last, normalised here)."""
    if isinstance(value, Pose):
        return value.matrix()
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (4, 4):
        r = arr[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.allclose(arr[3], [0, 0, 0, 1]):
            raise ValueError(f"{where}: 4x4 matrix is not a rigid transform")
        return arr.copy()
    if arr.shape == (7,):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: contains NaN or inf")
        return geometry.transform(arr[:3], geometry.quat_to_matrix(geometry.quat_normalize(arr[3:])))
    raise ValueError(f"{where}: expected [x, y, z, qx, qy, qz, qw] or a 4x4 matrix, got shape {arr.shape}")


def inverse_transform(t: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform (R^T, -R^T p), exact where `np.linalg.inv` rounds."""
    r, p = t[:3, :3], t[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ p
    return out


def flange_to_tcp(f_t_ee: np.ndarray, ee_to_tcp: np.ndarray) -> np.ndarray:
    """The TCP in the flange frame, ``F_T_EE * EE_T_TCP``: the TCP the arm reports
    (`impact_hal.backends.fci.arm`, "One TCP")."""
    return np.asarray(f_t_ee, dtype=np.float64) @ np.asarray(ee_to_tcp, dtype=np.float64)


def from_column_major(values: Sequence[float], rows: int, cols: int) -> np.ndarray:
    """A libfranka ``std::array`` (column-major) as a rows x cols matrix."""
    return np.asarray(values, dtype=np.float64).reshape((cols, rows)).T


def column_major(matrix: np.ndarray) -> list[float]:
    """A matrix as libfranka's column-major flat list."""
    return [float(v) for v in np.asarray(matrix, dtype=np.float64).T.reshape(-1)]


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross is slow on tiny arrays, and this runs every 1 ms tick)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def shift_torque(torque: np.ndarray, force: np.ndarray, p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
    """Torque about `p_to` of a wrench given as (`force`, `torque` about `p_from`), all in one frame:
    ``m_to = m_from + (p_from - p_to) x f``."""
    return np.asarray(torque, dtype=np.float64) + cross3(np.asarray(p_from) - np.asarray(p_to), force)


@dataclass(frozen=True, slots=True)
class ToolKinematics:
    """Where the arm's frames are, from the latest robot state: flange (F), end effector (EE),
    stiffness frame (K) and TCP, each a 4x4 transform in the base frame; `stamp` in robot time."""

    o_t_flange: np.ndarray
    o_t_ee: np.ndarray
    o_t_k: np.ndarray
    o_t_tcp: np.ndarray
    stamp: float

    @classmethod
    def fixed(cls, o_t_flange: np.ndarray, f_t_tcp: np.ndarray) -> ToolKinematics:
        """A static stand-in (bench use without an arm): EE = K = TCP."""
        tcp = o_t_flange @ f_t_tcp
        return cls(o_t_flange, tcp, tcp, tcp, 0.0)

    @classmethod
    def from_tcp(cls, o_t_tcp: np.ndarray, f_t_ee: np.ndarray, ee_to_tcp: np.ndarray, stamp: float) -> ToolKinematics:
        """The frames of an arm whose TCP is at `o_t_tcp` (what the wire's `ArmState.tcp_pose`
        says), away from the arm: flange = TCP * (F_T_EE * EE_T_TCP)^-1, EE = flange * F_T_EE,
        and K = EE (Desk's default EE_T_K; only the robot's state knows another one)."""
        o_t_f = np.asarray(o_t_tcp, dtype=np.float64) @ inverse_transform(flange_to_tcp(f_t_ee, ee_to_tcp))
        o_t_ee = o_t_f @ f_t_ee
        return cls(o_t_f, o_t_ee, o_t_ee, np.asarray(o_t_tcp, dtype=np.float64).copy(), float(stamp))


KinematicsSource = Callable[[], ToolKinematics | None]

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A one-element mailbox: `put` replaces any value not yet taken (the latest wins)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None

    def put(self, value: T) -> None:
        with self._cond:
            self._value = value
            self._cond.notify_all()

    def take(self, timeout: float | None = None) -> T | None:
        """The pending value (removing it), waiting up to `timeout` s; None if none came."""
        with self._cond:
            if self._value is None and timeout:
                self._cond.wait(timeout)
            value, self._value = self._value, None
            return value

    def pending(self) -> bool:
        with self._cond:
            return self._value is not None

    def peek(self) -> T | None:
        """The pending value, left in place."""
        with self._cond:
            return self._value

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()
