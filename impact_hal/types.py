"""The message types: frozen dataclasses with numpy fields, validated on construction.

These are the only types that cross module, process and wire boundaries. Every array field is
converted to a read-only float64 (or uint8) array of a checked shape; non-finite values and
non-unit quaternions are rejected with `ValidationError`, so a malformed message can never
reach the controller. Units are SI; quaternions are scalar-last ``(x, y, z, w)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from impact_hal import geometry
from impact_hal.errors import ValidationError

__all__ = [
    "ArmState",
    "CameraFrame",
    "CameraSpec",
    "GripperCommand",
    "GripperSpec",
    "GripperState",
    "ImpedanceTarget",
    "Pose",
    "RobotSpec",
    "SceneSnapshot",
    "TeleopSample",
    "Twist",
    "Wrench",
]

QUAT_NORM_TOL = 1e-6


def _array(owner: object, name: str, value: Any, shape: tuple[int, ...] | None, dtype: type = np.float64) -> np.ndarray:
    """Validate and freeze one array field in place on a frozen dataclass."""
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{type(owner).__name__}.{name}: not convertible to {dtype.__name__}: {exc}") from None
    if shape is not None and arr.shape != shape:
        raise ValidationError(f"{type(owner).__name__}.{name}: expected shape {shape}, got {arr.shape}")
    # One reduction instead of isfinite().all() (3-5x cheaper on the 1 kHz path): a NaN or inf
    # anywhere makes it non-finite. Magnitudes above ~1e150 also fail, and are no valid quantity.
    if arr.dtype.kind == "f" and not math.isfinite(arr.dot(arr) if arr.ndim == 1 else arr.sum()):
        raise ValidationError(f"{type(owner).__name__}.{name}: contains NaN or inf (or overflows): {arr!r}")
    arr.setflags(write=False)
    object.__setattr__(owner, name, arr)
    return arr


def _finite(owner: object, name: str, value: Any, *, low: float | None = None, high: float | None = None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{type(owner).__name__}.{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValidationError(f"{type(owner).__name__}.{name}: must be finite, got {v}")
    if low is not None and v < low:
        raise ValidationError(f"{type(owner).__name__}.{name}: must be >= {low}, got {v}")
    if high is not None and v > high:
        raise ValidationError(f"{type(owner).__name__}.{name}: must be <= {high}, got {v}")
    object.__setattr__(owner, name, v)
    return v


def _vector(n: int) -> np.ndarray:
    return np.zeros(n)


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid transform: position (m) and unit quaternion (x, y, z, w), in the base frame."""

    position: np.ndarray
    quaternion: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        _array(self, "position", self.position, (3,))
        q = _array(self, "quaternion", self.quaternion, (4,))
        norm = math.sqrt(q.dot(q))  # not np.linalg.norm: a plain dot is ~4x cheaper on 4 numbers
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ValidationError(f"Pose.quaternion: must be unit norm (x, y, z, w), got norm {norm:.9f}")

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.zeros(3))

    @classmethod
    def from_matrix(cls, t: np.ndarray) -> Pose:
        """From a 4x4 homogeneous transform."""
        t = np.asarray(t, dtype=np.float64)
        return cls(t[:3, 3], geometry.matrix_to_quat(t[:3, :3]))

    @classmethod
    def from_rotation(cls, position: np.ndarray, rotation: np.ndarray) -> Pose:
        return cls(position, geometry.matrix_to_quat(rotation))

    def rotation(self) -> np.ndarray:
        """3x3 rotation matrix."""
        return geometry.quat_to_matrix(self.quaternion)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform."""
        return geometry.transform(self.position, self.rotation())

    def rot6d(self) -> np.ndarray:
        """The paper's 6D orientation: first two rows of the rotation matrix."""
        return geometry.rot6d_from_matrix(self.rotation())

    def compose(self, other: Pose) -> Pose:
        """self * other."""
        return Pose.from_matrix(self.matrix() @ other.matrix())

    def inverse(self) -> Pose:
        r = self.rotation()
        return Pose.from_rotation(-r.T @ self.position, r.T)


@dataclass(frozen=True, slots=True)
class Twist:
    """Linear (m/s) and angular (rad/s) velocity, in the base frame."""

    linear: np.ndarray = field(default_factory=lambda: _vector(3))
    angular: np.ndarray = field(default_factory=lambda: _vector(3))

    def __post_init__(self) -> None:
        _array(self, "linear", self.linear, (3,))
        _array(self, "angular", self.angular, (3,))

    def vector(self) -> np.ndarray:
        return np.concatenate([self.linear, self.angular])


@dataclass(frozen=True, slots=True)
class Wrench:
    """Force (N) and torque (Nm). As `F_ext`: applied by the environment on the TCP, base frame,
    torque about the TCP; pressing the tool down onto a table reads ``force[2] > 0``."""

    force: np.ndarray = field(default_factory=lambda: _vector(3))
    torque: np.ndarray = field(default_factory=lambda: _vector(3))
    stamp: float = 0.0

    def __post_init__(self) -> None:
        _array(self, "force", self.force, (3,))
        _array(self, "torque", self.torque, (3,))
        _finite(self, "stamp", self.stamp)

    @classmethod
    def _from_engine(cls, values: list[float], stamp: float) -> Wrench:
        """Internal fast constructor for backend-produced wrenches (the 1 kHz F/T read; not for users).

        `values` are the six Python floats (force x, y, z, torque x, y, z) a backend just computed,
        `stamp` its clock. Validating two arrays one by one (a copy, a shape check, a reduction
        and a setflags each) costs several us per message on the 1 kHz path; here the six floats
        are checked once (their sum of squares is finite, as in the public constructor: no NaN or
        inf, no absurd magnitude), then one read-only
        float64 array is built and `force` and `torque` are views of it. The result is what
        `Wrench(force, torque, stamp)` gives for those values: frozen, read-only float64 (3,)
        arrays, and `ValidationError` for a non-finite value.
        """
        if len(values) != 6:
            raise ValidationError(f"Wrench: expected 6 values, got {len(values)}")
        f0, f1, f2, t0, t1, t2 = values
        # the sum of squares, as the public constructor's dot: NaN/inf anywhere, or an absurd magnitude
        if not math.isfinite(f0 * f0 + f1 * f1 + f2 * f2 + t0 * t0 + t1 * t1 + t2 * t2):
            raise ValidationError(f"Wrench: contains NaN or inf (or overflows): {values!r}")
        if not math.isfinite(stamp):
            raise ValidationError(f"Wrench.stamp: must be finite, got {stamp}")
        block = np.array(values, dtype=np.float64)
        block.setflags(write=False)
        w = _new(cls)
        _WRENCH_FORCE(w, block[0:3])
        _WRENCH_TORQUE(w, block[3:6])
        _WRENCH_STAMP(w, float(stamp))
        return w

    def vector(self) -> np.ndarray:
        return np.concatenate([self.force, self.torque])


@dataclass(frozen=True, slots=True)
class ArmState:
    """One reading of the arm: joints, measured joint torque, TCP pose and twist, backend stamp (s)."""

    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    tcp_pose: Pose
    tcp_twist: Twist
    stamp: float

    def __post_init__(self) -> None:
        q = _array(self, "q", self.q, None)
        if q.ndim != 1 or q.size == 0:
            raise ValidationError(f"ArmState.q: expected a 1-D joint vector, got shape {q.shape}")
        _array(self, "dq", self.dq, q.shape)
        _array(self, "tau", self.tau, q.shape)
        if not isinstance(self.tcp_pose, Pose):
            raise ValidationError(f"ArmState.tcp_pose: expected Pose, got {type(self.tcp_pose).__name__}")
        if not isinstance(self.tcp_twist, Twist):
            raise ValidationError(f"ArmState.tcp_twist: expected Twist, got {type(self.tcp_twist).__name__}")
        _finite(self, "stamp", self.stamp)

    @classmethod
    def _from_engine(cls, block: np.ndarray, n: int, stamp: float) -> ArmState:
        """Internal fast constructor for backend-produced states (the 1 kHz arm read; not for users).

        `block` is a fresh float64 1-D array of 3 n + 13 values that the caller hands over (nothing
        else may keep a writable reference to it):

            [q (n), dq (n), tau (n), tcp position (3), tcp quaternion x, y, z, w (4),
             tcp linear velocity (3), tcp angular velocity (3)]

        Validating the seven arrays one by one (a copy, a shape check, a reduction and a setflags
        each, plus the nested Pose and Twist) costs tens of us per message on the 1 kHz path.
        Here the whole block is checked once: its sum of squares (one dot product) is finite, as
        in the public constructor (NaN or inf anywhere, or an absurd magnitude, fails), the
        quaternion is unit within QUAT_NORM_TOL and the stamp is finite; then the block is frozen
        and every array field is a read-only view of it (a view of a read-only array cannot be
        made writable). The result
        is what `ArmState(q, dq, tau, Pose(...), Twist(...), stamp)` gives for those values
        (frozen dataclasses, read-only float64 arrays of the checked shapes, `ValidationError`
        for non-finite values or a non-unit quaternion). Public construction (users, the wire
        decoder) keeps the full per-field validation.
        """
        if block.dtype.char != "d" or block.ndim != 1:
            raise ValidationError(f"ArmState: expected a 1-D float64 block, got {block.dtype} {block.shape}")
        return cls._build(block, n, stamp)

    @classmethod
    def _from_floats(cls, values: list[float], n: int, stamp: float) -> ArmState:
        """`_from_engine` for a backend whose numbers are Python floats already (PyBullet): `values`
        in the same layout; the block is built from them with one `np.array`."""
        return cls._build(np.array(values, dtype=np.float64), n, stamp)

    @classmethod
    def _build(cls, block: np.ndarray, n: int, stamp: float) -> ArmState:
        """The checks and construction shared by `_from_engine` and `_from_floats`."""
        i = 3 * n
        if block.shape[0] != i + 13 or n < 1:
            raise ValidationError(f"ArmState: expected {i + 13} values for {n} joints, got {block.shape[0]}")
        if not math.isfinite(block.dot(block)):
            raise ValidationError(f"ArmState: contains NaN or inf (or overflows): {block!r}")
        if not math.isfinite(stamp):
            raise ValidationError(f"ArmState.stamp: must be finite, got {stamp}")
        block.setflags(write=False)
        quat = block[i + 3 : i + 7]
        x, y, z, w = quat.tolist()
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ValidationError(f"Pose.quaternion: must be unit norm (x, y, z, w), got norm {norm:.9f}")
        pose = _new(Pose)
        _POSE_POSITION(pose, block[i : i + 3])
        _POSE_QUATERNION(pose, quat)
        twist = _new(Twist)
        _TWIST_LINEAR(twist, block[i + 7 : i + 10])
        _TWIST_ANGULAR(twist, block[i + 10 : i + 13])
        s = _new(cls)
        _ARM_Q(s, block[0:n])
        _ARM_DQ(s, block[n : 2 * n])
        _ARM_TAU(s, block[2 * n : i])
        _ARM_POSE(s, pose)
        _ARM_TWIST(s, twist)
        _ARM_STAMP(s, float(stamp))
        return s

    @property
    def dof(self) -> int:
        return int(self.q.shape[0])


# Slot setters for the `_from_engine` fast constructors: a frozen slots dataclass's fields are
# member descriptors, and their bound `__set__` (which bypasses the frozen `__setattr__`, as
# `object.__setattr__` does in `__post_init__`) is the cheapest way to fill a fresh instance.
_new = object.__new__
_POSE_POSITION = Pose.__dict__["position"].__set__
_POSE_QUATERNION = Pose.__dict__["quaternion"].__set__
_TWIST_LINEAR = Twist.__dict__["linear"].__set__
_TWIST_ANGULAR = Twist.__dict__["angular"].__set__
_WRENCH_FORCE = Wrench.__dict__["force"].__set__
_WRENCH_TORQUE = Wrench.__dict__["torque"].__set__
_WRENCH_STAMP = Wrench.__dict__["stamp"].__set__
_ARM_Q = ArmState.__dict__["q"].__set__
_ARM_DQ = ArmState.__dict__["dq"].__set__
_ARM_TAU = ArmState.__dict__["tau"].__set__
_ARM_POSE = ArmState.__dict__["tcp_pose"].__set__
_ARM_TWIST = ArmState.__dict__["tcp_twist"].__set__
_ARM_STAMP = ArmState.__dict__["stamp"].__set__


@dataclass(frozen=True, slots=True)
class GripperState:
    """Gripper reading. `force` (N) is the motor-current proxy for grasp force."""

    width: float
    velocity: float
    force: float
    object_detected: bool
    stamp: float

    def __post_init__(self) -> None:
        _finite(self, "width", self.width, low=0.0)
        _finite(self, "velocity", self.velocity)
        _finite(self, "force", self.force)
        if not isinstance(self.object_detected, (bool, np.bool_)):
            raise ValidationError(f"GripperState.object_detected: expected bool, got {self.object_detected!r}")
        object.__setattr__(self, "object_detected", bool(self.object_detected))
        _finite(self, "stamp", self.stamp)


@dataclass(frozen=True, slots=True)
class GripperCommand:
    """Move the fingers to `width` (m, opening between fingertips) at `speed` (m/s), with at most
    `force` (N) of grasp force."""

    width: float
    speed: float = 0.1
    force: float = 40.0

    def __post_init__(self) -> None:
        _finite(self, "width", self.width, low=0.0)
        _finite(self, "speed", self.speed, low=0.0)
        _finite(self, "force", self.force, low=0.0)


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One RGB image. `intrinsics` is the 3x3 pinhole matrix K; `extrinsics` is the 4x4 pose of the
    camera (OpenCV axes: x right, y down, z forward) in the base frame."""

    name: str
    rgb: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    stamp: float

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValidationError(f"CameraFrame.name: expected a non-empty str, got {self.name!r}")
        arr = np.asarray(self.rgb)
        if arr.dtype != np.uint8:
            raise ValidationError(f"CameraFrame.rgb: expected uint8, got {arr.dtype}")
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
            raise ValidationError(f"CameraFrame.rgb: expected shape (H, W, 3), got {arr.shape}")
        _array(self, "rgb", arr, arr.shape, np.uint8)
        _array(self, "intrinsics", self.intrinsics, (3, 3))
        _array(self, "extrinsics", self.extrinsics, (4, 4))
        _finite(self, "stamp", self.stamp)

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass(frozen=True, slots=True)
class TeleopSample:
    """What a teleop device reports: its 6-DoF pose in its own frame, and its buttons.

    `clutch` engages relative control; `trigger` in [0, 1] sets the gripper aperture (0 open,
    1 closed); `retain` / `discard` end the episode and keep or drop it.
    """

    pose: Pose
    clutch: bool
    trigger: float
    stamp: float
    retain: bool = False
    discard: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.pose, Pose):
            raise ValidationError(f"TeleopSample.pose: expected Pose, got {type(self.pose).__name__}")
        for name in ("clutch", "retain", "discard"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise ValidationError(f"TeleopSample.{name}: expected bool, got {v!r}")
            object.__setattr__(self, name, bool(v))
        _finite(self, "trigger", self.trigger, low=0.0, high=1.0)
        _finite(self, "stamp", self.stamp)


@dataclass(frozen=True, slots=True)
class ImpedanceTarget:
    """What the controller tracks: an equilibrium pose and twist, an optional gripper command, and
    optionally the stiffness.

    Stiffness is either `k_st` (N/m along the motion direction, mapped through U Sigma U^T as in
    the paper) or a full symmetric positive semi-definite 6x6 `stiffness`; never both. They are
    applied by the controller's `learned` stiffness law (how a policy's k_st drives the robot);
    the `adaptive`, `low` and `high` laws choose their own stiffness and ignore them.
    """

    pose: Pose
    stamp: float
    twist: Twist = field(default_factory=Twist)
    gripper: GripperCommand | None = None
    k_st: float | None = None
    stiffness: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.pose, Pose):
            raise ValidationError(f"ImpedanceTarget.pose: expected Pose, got {type(self.pose).__name__}")
        if not isinstance(self.twist, Twist):
            raise ValidationError(f"ImpedanceTarget.twist: expected Twist, got {type(self.twist).__name__}")
        if self.gripper is not None and not isinstance(self.gripper, GripperCommand):
            raise ValidationError("ImpedanceTarget.gripper: expected GripperCommand or None")
        _finite(self, "stamp", self.stamp)
        if self.k_st is not None and self.stiffness is not None:
            raise ValidationError("ImpedanceTarget: give either k_st or a 6x6 stiffness, not both")
        if self.k_st is not None:
            _finite(self, "k_st", self.k_st, low=0.0)
            if self.k_st <= 0.0:
                raise ValidationError(f"ImpedanceTarget.k_st: must be > 0, got {self.k_st}")
        if self.stiffness is not None:
            k = _array(self, "stiffness", self.stiffness, (6, 6))
            if not np.allclose(k, k.T, atol=1e-9 * max(1.0, float(np.abs(k).max()))):
                raise ValidationError("ImpedanceTarget.stiffness: must be symmetric")
            if float(np.linalg.eigvalsh(k).min()) < -1e-9 * max(1.0, float(np.abs(k).max())):
                raise ValidationError("ImpedanceTarget.stiffness: must be positive semi-definite")


@dataclass(frozen=True, slots=True)
class SceneSnapshot:
    """What a renderer needs to draw a simulated scene at one instant, engine-neutral: the
    backend time, the task variation (`seed`), the arm and finger joints (`joints`, arm then
    fingers, rad and m), the pose of each free scene body (`bodies`, rows of x y z qx qy qz qw in
    the order of the scene's free bodies) and which wipe-mark cells are erased (`erased`).

    The controller publishes it at the camera rate so that camera processes render the same
    instant the physics reached; in-process tools hand it to render workers."""

    stamp: float
    seed: int
    joints: np.ndarray
    bodies: np.ndarray
    erased: np.ndarray

    def __post_init__(self) -> None:
        _finite(self, "stamp", self.stamp)
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not -(2**63) <= seed < 2**63:
            raise ValidationError(f"SceneSnapshot.seed: expected a 64-bit int, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        joints = _array(self, "joints", self.joints, None)
        if joints.ndim != 1 or joints.size == 0:
            raise ValidationError(f"SceneSnapshot.joints: expected a non-empty vector, got shape {joints.shape}")
        bodies = np.asarray(self.bodies, dtype=np.float64)
        _array(self, "bodies", bodies.reshape(-1, 7) if bodies.size == 0 else bodies, None)
        if self.bodies.ndim != 2 or self.bodies.shape[1] != 7:
            raise ValidationError(f"SceneSnapshot.bodies: expected shape (n, 7), got {self.bodies.shape}")
        _array(self, "erased", self.erased, None, np.bool_)
        if self.erased.ndim != 1:
            raise ValidationError(f"SceneSnapshot.erased: expected a vector, got shape {self.erased.shape}")


@dataclass(frozen=True, slots=True)
class CameraSpec:
    """A camera a robot carries: its name, image size and nominal frame rate."""

    name: str
    height: int = 240
    width: int = 320
    fps: float = 30.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValidationError(f"CameraSpec.name: expected a non-empty str, got {self.name!r}")
        for key in ("height", "width"):
            v = getattr(self, key)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 8 <= v <= 4096:
                raise ValidationError(f"CameraSpec.{key}: expected an int in [8, 4096], got {v!r}")
            object.__setattr__(self, key, int(v))
        _finite(self, "fps", self.fps, low=1e-3)


@dataclass(frozen=True, slots=True)
class GripperSpec:
    """Gripper limits: maximum opening (m) and grasp force (N)."""

    name: str = "franka_hand"
    max_width: float = 0.08
    max_force: float = 70.0
    max_speed: float = 0.1

    def __post_init__(self) -> None:
        _finite(self, "max_width", self.max_width, low=1e-3)
        _finite(self, "max_force", self.max_force, low=0.0)
        _finite(self, "max_speed", self.max_speed, low=1e-4)


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """Static description of a robot, available before connecting."""

    name: str
    joint_names: tuple[str, ...]
    q_lower: np.ndarray
    q_upper: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    q_home: np.ndarray
    control_period: float = 1e-3
    base_frame: str = "panda_link0"
    flange_frame: str = "panda_link8"
    tcp_frame: str = "panda_hand_tcp"
    cameras: tuple[CameraSpec, ...] = ()
    gripper: GripperSpec | None = None

    def __post_init__(self) -> None:
        names = tuple(self.joint_names)
        if not names or not all(isinstance(n, str) and n for n in names):
            raise ValidationError("RobotSpec.joint_names: expected a non-empty tuple of names")
        object.__setattr__(self, "joint_names", names)
        shape = (len(names),)
        lo = _array(self, "q_lower", self.q_lower, shape)
        hi = _array(self, "q_upper", self.q_upper, shape)
        if np.any(lo >= hi):
            raise ValidationError("RobotSpec: q_lower must be below q_upper for every joint")
        if np.any(_array(self, "dq_max", self.dq_max, shape) <= 0.0):
            raise ValidationError("RobotSpec.dq_max: must be positive")
        if np.any(_array(self, "tau_max", self.tau_max, shape) <= 0.0):
            raise ValidationError("RobotSpec.tau_max: must be positive")
        home = _array(self, "q_home", self.q_home, shape)
        if np.any(home < lo) or np.any(home > hi):
            raise ValidationError("RobotSpec.q_home: outside the joint limits")
        _finite(self, "control_period", self.control_period, low=1e-5)
        cams = tuple(self.cameras)
        if not all(isinstance(c, CameraSpec) for c in cams):
            raise ValidationError("RobotSpec.cameras: expected CameraSpec entries")
        if len({c.name for c in cams}) != len(cams):
            raise ValidationError("RobotSpec.cameras: camera names must be unique")
        object.__setattr__(self, "cameras", cams)

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r}; this robot has {[c.name for c in self.cameras]}")
