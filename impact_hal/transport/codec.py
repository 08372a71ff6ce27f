"""Versioned binary codec for every message type (wire schema v1, see docs/wire.md).

A message is a 40-byte little-endian header followed by a type-specific payload of
little-endian float64 fields in a fixed order (plus a few integer counts and UTF-8 strings).
The layout is simple enough to read and write with Python's `struct` or a C++ `memcpy`.

Decoding is strict: wrong magic, unknown version or type, unknown flag bits, a payload that is
truncated or too long, NaN or a non-unit quaternion all raise `DecodeError` (a
`ValidationError`), never another exception. Decoded objects are the validated dataclasses of
`impact_hal.types` and `impact_hal.transport.messages`.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import sys
from collections.abc import Callable
from enum import IntEnum
from typing import Any, NamedTuple, TypeVar, cast

import numpy as np

from impact_hal.errors import ValidationError
from impact_hal.transport.errors import DecodeError
from impact_hal.transport.messages import (
    CommandClaim,
    ControllerDiagnostics,
    EpisodeEvent,
    Health,
    RobotObservation,
)
from impact_hal.types import (
    QUAT_NORM_TOL,
    ArmState,
    CameraFrame,
    GripperCommand,
    GripperState,
    ImpedanceTarget,
    Pose,
    TeleopSample,
    Twist,
    Wrench,
)

__all__ = [
    "HEADER_SIZE",
    "MAGIC",
    "MAX_PAYLOAD",
    "VERSION",
    "Header",
    "Message",
    "TypeId",
    "decode",
    "decode_with_header",
    "encode",
    "read_header",
    "type_id_of",
]

MAGIC = b"IMPH"
VERSION = 1
_HEADER = struct.Struct("<4sBBHIIdQII")  # magic, version, type, flags, source, seq, stamp, sent_ns, length, reserved
HEADER_SIZE = _HEADER.size  # 40
MAX_PAYLOAD = 64 * 1024 * 1024
MAX_DOF = 64
_F64 = np.dtype("<f8")
_U64 = struct.Struct("<Q")

Message = (
    Pose
    | Twist
    | Wrench
    | ArmState
    | GripperState
    | GripperCommand
    | CameraFrame
    | TeleopSample
    | ImpedanceTarget
    | RobotObservation
    | ControllerDiagnostics
    | Health
    | EpisodeEvent
    | CommandClaim
)
T = TypeVar("T")


class TypeId(IntEnum):
    """Message type ids (header byte 5). Never reuse a number: retire it and add a new one."""

    POSE = 1
    TWIST = 2
    WRENCH = 3
    ARM_STATE = 4
    GRIPPER_STATE = 5
    GRIPPER_COMMAND = 6
    CAMERA_FRAME = 7
    TELEOP_SAMPLE = 8
    IMPEDANCE_TARGET = 9
    ROBOT_OBSERVATION = 10
    CONTROLLER_DIAGNOSTICS = 11
    HEALTH = 12
    EPISODE_EVENT = 13
    COMMAND_CLAIM = 14


# Flag bits (header bytes 6-7), per type.
GRIPPER_OBJECT_DETECTED = 1 << 0
TELEOP_CLUTCH, TELEOP_RETAIN, TELEOP_DISCARD = 1 << 0, 1 << 1, 1 << 2
TARGET_GRIPPER, TARGET_K_ST, TARGET_STIFFNESS = 1 << 0, 1 << 1, 1 << 2
OBS_GRIPPER, OBS_OBJECT_DETECTED = 1 << 0, 1 << 1
DIAG_HOLDING = 1 << 0
CAMERA_RGB8 = 0


class Header(NamedTuple):
    """The fixed 40-byte header. `source` is a random id per publisher and `seq` its message
    counter, so subscribers detect losses per publisher; `sent_ns` is the sender's
    CLOCK_MONOTONIC at encoding (comparable only on the same host; 0 = unknown)."""

    version: int
    type_id: int
    flags: int
    source: int
    seq: int
    stamp: float
    sent_ns: int
    payload_len: int


# --------------------------------------------------------------------------- helpers


def _pack(floats: np.ndarray) -> bytes:
    return np.ascontiguousarray(floats, dtype=_F64).tobytes()


class _Reader:
    """Bounds-checked reads from a payload; every overrun is a `DecodeError`."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self.buf = buf
        self.pos = pos
        self.end = end

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise DecodeError("length", f"payload truncated reading {what} ({n} bytes at {self.pos}, end {self.end})")

    def f64(self, n: int, what: str) -> np.ndarray:
        self.need(8 * n, what)
        out = np.frombuffer(self.buf, dtype=_F64, count=n, offset=self.pos)
        self.pos += 8 * n
        return out

    def unpack(self, fmt: struct.Struct, what: str) -> tuple[Any, ...]:
        self.need(fmt.size, what)
        out = fmt.unpack_from(self.buf, self.pos)
        self.pos += fmt.size
        return out

    def text(self, n: int, what: str) -> str:
        self.need(n, what)
        raw = self.buf[self.pos : self.pos + n]
        self.pos += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError("invalid", f"{what}: not valid UTF-8") from None

    def u8s(self, n: int, what: str) -> np.ndarray:
        self.need(n, what)
        out = np.frombuffer(self.buf, dtype=np.uint8, count=n, offset=self.pos)
        self.pos += n
        return out

    def finish(self, what: str) -> None:
        if self.pos != self.end:
            raise DecodeError("length", f"{what}: {self.end - self.pos} unexpected trailing payload bytes")


def _expect_len(r: _Reader, n: int, what: str) -> None:
    if r.end - r.pos != n:
        raise DecodeError("length", f"{what}: payload must be {n} bytes, got {r.end - r.pos}")


_U32X2 = struct.Struct("<II")
_CAM = struct.Struct("<HHBBH")
_HEALTH = struct.Struct("<BBHHH")
_EPISODE = struct.Struct("<BBHI")
_CLAIM = struct.Struct("<BBHI")  # kind, node name length, reserved u16, reserved u32
_U8 = struct.Struct("<B")


def _utf8(s: str) -> bytes:
    return s.encode("utf-8")


# --------------------------------------------------------------------------- encoders
# Each returns (flags, stamp, payload).

Encoded = tuple[int, float, bytes]


def _enc_pose(m: Pose) -> Encoded:
    return 0, 0.0, _pack(np.concatenate((m.position, m.quaternion)))


def _enc_twist(m: Twist) -> Encoded:
    return 0, 0.0, _pack(np.concatenate((m.linear, m.angular)))


def _enc_wrench(m: Wrench) -> Encoded:
    return 0, m.stamp, _pack(np.concatenate((m.force, m.torque)))


def _arm_floats(m: ArmState) -> list[np.ndarray]:
    p, t = m.tcp_pose, m.tcp_twist
    return [m.q, m.dq, m.tau, p.position, p.quaternion, t.linear, t.angular]


def _enc_arm(m: ArmState) -> Encoded:
    if m.dof > MAX_DOF:
        raise ValidationError(f"ArmState: at most {MAX_DOF} joints on the wire, got {m.dof}")
    return 0, m.stamp, _U32X2.pack(m.dof, 0) + _pack(np.concatenate(_arm_floats(m)))


def _enc_gripper_state(m: GripperState) -> Encoded:
    flags = GRIPPER_OBJECT_DETECTED if m.object_detected else 0
    return flags, m.stamp, _pack(np.array((m.width, m.velocity, m.force)))


def _enc_gripper_command(m: GripperCommand) -> Encoded:
    return 0, 0.0, _pack(np.array((m.width, m.speed, m.force)))


def _enc_camera(m: CameraFrame) -> Encoded:
    name = _utf8(m.name)
    if len(name) > 255:
        raise ValidationError("CameraFrame.name: at most 255 UTF-8 bytes on the wire")
    if m.height > 65535 or m.width > 65535:
        raise ValidationError("CameraFrame: height and width must fit in u16")
    head = _CAM.pack(m.height, m.width, CAMERA_RGB8, len(name), 0)
    mats = _pack(np.concatenate((m.intrinsics.ravel(), m.extrinsics.ravel())))
    return 0, m.stamp, b"".join((head, mats, name, np.ascontiguousarray(m.rgb).tobytes()))


def _enc_teleop(m: TeleopSample) -> Encoded:
    flags = (TELEOP_CLUTCH if m.clutch else 0) | (TELEOP_RETAIN if m.retain else 0)
    flags |= TELEOP_DISCARD if m.discard else 0
    return flags, m.stamp, _pack(np.concatenate((m.pose.position, m.pose.quaternion, (m.trigger,))))


def _enc_target(m: ImpedanceTarget) -> Encoded:
    parts: list[Any] = [m.pose.position, m.pose.quaternion, m.twist.linear, m.twist.angular]
    flags = 0
    if m.gripper is not None:
        flags |= TARGET_GRIPPER
        parts.append((m.gripper.width, m.gripper.speed, m.gripper.force))
    if m.k_st is not None:
        flags |= TARGET_K_ST
        parts.append((m.k_st,))
    if m.stiffness is not None:
        flags |= TARGET_STIFFNESS
        parts.append(m.stiffness.ravel())
    return flags, m.stamp, _pack(np.concatenate(parts))


def _enc_observation(m: RobotObservation) -> Encoded:
    if m.arm.dof > MAX_DOF:
        raise ValidationError(f"ArmState: at most {MAX_DOF} joints on the wire, got {m.arm.dof}")
    w = m.wrench
    parts = [*_arm_floats(m.arm), w.force, w.torque, (w.stamp,)]
    flags = 0
    g = m.gripper
    if g is not None:
        flags |= OBS_GRIPPER | (OBS_OBJECT_DETECTED if g.object_detected else 0)
        parts.append((g.width, g.velocity, g.force, g.stamp))
    return flags, m.arm.stamp, _U32X2.pack(m.arm.dof, 0) + _pack(np.concatenate(parts))


def _enc_diagnostics(m: ControllerDiagnostics) -> Encoded:
    floats = np.concatenate(((m.k_st, m.target_age), m.stiffness.ravel(), m.force, m.pose_error))
    return (DIAG_HOLDING if m.holding else 0), m.stamp, _U32X2.pack(int(m.faults), 0) + _pack(floats)


def _enc_health(m: Health) -> Encoded:
    name, detail = _utf8(m.node), _utf8(m.detail)
    out = [_HEALTH.pack(int(m.status), len(name), len(m.counters), len(detail), 0), _pack(np.array((m.uptime,)))]
    out += [name, detail]
    for k, v in m.counters:
        kb = _utf8(k)
        out += [_U8.pack(len(kb)), kb, _U64.pack(v)]
    return 0, m.stamp, b"".join(out)


def _enc_episode(m: EpisodeEvent) -> Encoded:
    task = _utf8(m.task)
    return 0, m.stamp, _EPISODE.pack(int(m.kind), 0, len(task), m.episode) + task


def _enc_claim(m: CommandClaim) -> Encoded:
    node = _utf8(m.node)
    return 0, m.stamp, _CLAIM.pack(int(m.kind), len(node), 0, 0) + node


# --------------------------------------------------------------------------- fast construction
# The type constructors validate field by field, which puts a 7-DoF ArmState decode near
# 100 us on a loaded 2-core machine. For the hot types the codec first tries a stricter check
# of the whole float block at once: the sum of squares is finite (so every element is finite
# and below ~1e154, which implies every per-field check of `impact_hal.types`), quaternions
# are unit within QUAT_NORM_TOL, widths >= 0, k_st > 0. If it passes, the frozen dataclasses
# are built directly; if anything fails (`_SlowPathError`), the constructors decode the same bytes and
# decide, so the codec accepts and rejects exactly what the constructors do. `_FAST` is off if
# the dataclass fields ever differ from `_FAST_FIELDS`; tests/test_transport_codec.py fuzzes
# both paths against each other.

_FAST_FIELDS: dict[type, tuple[str, ...]] = {
    Pose: ("position", "quaternion"),
    Twist: ("linear", "angular"),
    Wrench: ("force", "torque", "stamp"),
    ArmState: ("q", "dq", "tau", "tcp_pose", "tcp_twist", "stamp"),
    GripperState: ("width", "velocity", "force", "object_detected", "stamp"),
    GripperCommand: ("width", "speed", "force"),
    ImpedanceTarget: ("pose", "stamp", "twist", "gripper", "k_st", "stiffness"),
    RobotObservation: ("arm", "wrench", "gripper"),
}
_LITTLE_ENDIAN = sys.byteorder == "little"


def _setters(cls: type) -> tuple[Callable[[Any, Any], None], ...]:
    """Slot descriptors' setters: they bypass the frozen ``__setattr__`` (and are fastest)."""
    return tuple(cls.__dict__[name].__set__ for name in _FAST_FIELDS[cls])


def _fast_supported() -> bool:
    for cls, names in _FAST_FIELDS.items():
        if tuple(f.name for f in dataclasses.fields(cls)) != names or not hasattr(cls, "__slots__"):
            return False
    return True


_SETTERS = {c: _setters(c) for c in _FAST_FIELDS} if _fast_supported() else {}
_FAST = bool(_SETTERS)
_object_new = object.__new__


class _SlowPathError(Exception):
    """The fast check did not pass: decode with the constructors instead."""


def _new(cls: type[T], *values: Any) -> T:
    """Build a frozen dataclass from already-validated values (field order of `_FAST_FIELDS`)."""
    obj = _object_new(cls)
    for setter, value in zip(_SETTERS[cls], values):  # noqa: B905 - arity fixed by the callers
        setter(obj, value)
    return obj


def _block(r: _Reader, n: int, what: str) -> np.ndarray:
    """n float64s as a read-only native array whose sum of squares is finite (else `_SlowPathError`)."""
    v = r.f64(n, what)  # a read-only view of the (immutable) message bytes
    if not _LITTLE_ENDIAN:
        v = v.astype(np.float64)
        v.flags.writeable = False
    if not math.isfinite(v.dot(v)):
        raise _SlowPathError
    return v


def _pose_at(v: np.ndarray, i: int) -> Pose:
    q = v[i + 3 : i + 7]
    if abs(math.hypot(*q.tolist()) - 1.0) > QUAT_NORM_TOL:
        raise _SlowPathError
    return _new(Pose, v[i : i + 3], q)


def _nonneg(x: float) -> float:
    if x < 0.0:
        raise _SlowPathError
    return x


def _fast_pose(r: _Reader, flags: int, stamp: float) -> Pose:
    return _pose_at(_block(r, 7, "Pose"), 0)


def _fast_twist(r: _Reader, flags: int, stamp: float) -> Twist:
    v = _block(r, 6, "Twist")
    return _new(Twist, v[:3], v[3:6])


def _fast_wrench(r: _Reader, flags: int, stamp: float) -> Wrench:
    v = _block(r, 6, "Wrench")
    return _new(Wrench, v[:3], v[3:6], stamp)


def _fast_gripper_state(r: _Reader, flags: int, stamp: float) -> GripperState:
    w, vel, f = _block(r, 3, "GripperState").tolist()
    return _new(GripperState, _nonneg(w), vel, f, bool(flags & GRIPPER_OBJECT_DETECTED), stamp)


def _fast_gripper_command(r: _Reader, flags: int, stamp: float) -> GripperCommand:
    w, sp, f = _block(r, 3, "GripperCommand").tolist()
    return _new(GripperCommand, _nonneg(w), _nonneg(sp), _nonneg(f))


def _fast_arm(r: _Reader, stamp: float, dof: int, extra: int, what: str) -> tuple[ArmState, np.ndarray]:
    a = 3 * dof
    v = _block(r, a + 13 + extra, what)
    pose = _pose_at(v, a)
    twist = _new(Twist, v[a + 7 : a + 10], v[a + 10 : a + 13])
    return _new(ArmState, v[:dof], v[dof : 2 * dof], v[2 * dof : a], pose, twist, stamp), v[a + 13 :]


def _fast_target(r: _Reader, flags: int, stamp: float) -> ImpedanceTarget:
    if flags & TARGET_STIFFNESS:
        raise _SlowPathError  # the PSD check of a 6x6 matrix stays with the constructor
    v = _block(r, (r.end - r.pos) // 8, "ImpedanceTarget")
    pose = _pose_at(v, 0)
    twist = _new(Twist, v[7:10], v[10:13])
    i = 13
    gripper = k_st = None
    if flags & TARGET_GRIPPER:
        w, sp, f = v[13:16].tolist()
        gripper = _new(GripperCommand, _nonneg(w), _nonneg(sp), _nonneg(f))
        i = 16
    if flags & TARGET_K_ST:
        k_st = float(v[i])
        if k_st <= 0.0:
            raise _SlowPathError
    return _new(ImpedanceTarget, pose, stamp, twist, gripper, k_st, None)


def _fast_observation(r: _Reader, flags: int, stamp: float, dof: int) -> RobotObservation:
    has_gripper = bool(flags & OBS_GRIPPER)
    arm, v = _fast_arm(r, stamp, dof, 7 + (4 if has_gripper else 0), "RobotObservation")
    wrench = _new(Wrench, v[:3], v[3:6], float(v[6]))
    gripper = None
    if has_gripper:
        w, vel, f, gstamp = v[7:11].tolist()
        gripper = _new(GripperState, _nonneg(w), vel, f, bool(flags & OBS_OBJECT_DETECTED), gstamp)
    return _new(RobotObservation, arm, wrench, gripper)


def _try_fast(fast: Callable[..., T], r: _Reader, *args: Any) -> T | None:
    """Run a fast decoder; on `_SlowPathError` (or numpy's overflow warning raised as an error
    where warnings are errors), rewind the reader and return None: the constructors decide."""
    if not _FAST:
        return None
    pos = r.pos
    try:
        return fast(r, *args)
    except (_SlowPathError, RuntimeWarning):
        r.pos = pos
        return None


# --------------------------------------------------------------------------- decoders
# Each takes (reader over the payload, flags, header stamp) and returns the message. Layout and
# length checks come first (shared by both paths); values are then checked by `_try_fast` or,
# failing that, by the type constructors.


def _dec_pose(r: _Reader, flags: int, stamp: float) -> Pose:
    _expect_len(r, 56, "Pose")
    fast = _try_fast(_fast_pose, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(7, "Pose")
    return Pose(v[:3], v[3:7])


def _dec_twist(r: _Reader, flags: int, stamp: float) -> Twist:
    _expect_len(r, 48, "Twist")
    fast = _try_fast(_fast_twist, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(6, "Twist")
    return Twist(v[:3], v[3:6])


def _dec_wrench(r: _Reader, flags: int, stamp: float) -> Wrench:
    _expect_len(r, 48, "Wrench")
    fast = _try_fast(_fast_wrench, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(6, "Wrench")
    return Wrench(v[:3], v[3:6], stamp)


def _arm_layout(r: _Reader, extra: int, what: str) -> int:
    """Check the ArmState prefix (dof, reserved, exact length); returns dof."""
    dof, reserved = r.unpack(_U32X2, f"{what} dof")
    if not 1 <= dof <= MAX_DOF:
        raise DecodeError("invalid", f"{what}: dof must be in [1, {MAX_DOF}], got {dof}")
    if reserved != 0:
        raise DecodeError("invalid", f"{what}: reserved word must be 0")
    _expect_len(r, 8 * (3 * dof + 13 + extra), what)
    return int(dof)


def _slow_arm(r: _Reader, stamp: float, dof: int, extra: int, what: str) -> tuple[ArmState, np.ndarray]:
    a = 3 * dof
    v = r.f64(a + 13 + extra, what)
    arm = ArmState(
        v[:dof],
        v[dof : 2 * dof],
        v[2 * dof : a],
        Pose(v[a : a + 3], v[a + 3 : a + 7]),
        Twist(v[a + 7 : a + 10], v[a + 10 : a + 13]),
        stamp,
    )
    return arm, v[a + 13 :]


def _dec_arm(r: _Reader, flags: int, stamp: float) -> ArmState:
    dof = _arm_layout(r, 0, "ArmState")
    fast = _try_fast(_fast_arm, r, stamp, dof, 0, "ArmState")
    if fast is not None:
        return fast[0]
    return _slow_arm(r, stamp, dof, 0, "ArmState")[0]


def _dec_gripper_state(r: _Reader, flags: int, stamp: float) -> GripperState:
    _expect_len(r, 24, "GripperState")
    fast = _try_fast(_fast_gripper_state, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(3, "GripperState")
    return GripperState(float(v[0]), float(v[1]), float(v[2]), bool(flags & GRIPPER_OBJECT_DETECTED), stamp)


def _dec_gripper_command(r: _Reader, flags: int, stamp: float) -> GripperCommand:
    _expect_len(r, 24, "GripperCommand")
    fast = _try_fast(_fast_gripper_command, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(3, "GripperCommand")
    return GripperCommand(float(v[0]), float(v[1]), float(v[2]))


def _dec_camera(r: _Reader, flags: int, stamp: float) -> CameraFrame:
    h, w, enc, name_len, reserved = r.unpack(_CAM, "CameraFrame header")
    if enc != CAMERA_RGB8:
        raise DecodeError("invalid", f"CameraFrame: unsupported pixel encoding {enc} (this decoder reads 0 = rgb8)")
    if reserved != 0:
        raise DecodeError("invalid", "CameraFrame: reserved field must be 0")
    if h == 0 or w == 0 or name_len == 0:
        raise DecodeError("invalid", f"CameraFrame: empty image {h}x{w} or empty name")
    _expect_len(r, 200 + name_len + 3 * h * w, "CameraFrame")
    mats = r.f64(25, "CameraFrame matrices")
    name = r.text(name_len, "CameraFrame name")
    px = r.u8s(3 * h * w, "CameraFrame pixels").reshape(h, w, 3)
    return CameraFrame(name, px, mats[:9].reshape(3, 3), mats[9:].reshape(4, 4), stamp)


def _dec_teleop(r: _Reader, flags: int, stamp: float) -> TeleopSample:
    _expect_len(r, 64, "TeleopSample")
    v = r.f64(8, "TeleopSample")
    return TeleopSample(
        Pose(v[:3], v[3:7]),
        bool(flags & TELEOP_CLUTCH),
        float(v[7]),
        stamp,
        retain=bool(flags & TELEOP_RETAIN),
        discard=bool(flags & TELEOP_DISCARD),
    )


def _dec_target(r: _Reader, flags: int, stamp: float) -> ImpedanceTarget:
    if flags & TARGET_K_ST and flags & TARGET_STIFFNESS:
        raise DecodeError("flags", "ImpedanceTarget: k_st and stiffness flags are exclusive")
    n = 13 + (3 if flags & TARGET_GRIPPER else 0) + (1 if flags & TARGET_K_ST else 0)
    n += 36 if flags & TARGET_STIFFNESS else 0
    _expect_len(r, 8 * n, "ImpedanceTarget")
    fast = _try_fast(_fast_target, r, flags, stamp)
    if fast is not None:
        return fast
    v = r.f64(n, "ImpedanceTarget")
    i = 13
    gripper = k_st = stiffness = None
    if flags & TARGET_GRIPPER:
        gripper = GripperCommand(float(v[i]), float(v[i + 1]), float(v[i + 2]))
        i += 3
    if flags & TARGET_K_ST:
        k_st = float(v[i])
        if math.isnan(k_st):
            raise DecodeError("invalid", "ImpedanceTarget.k_st is NaN")
        i += 1
    if flags & TARGET_STIFFNESS:
        stiffness = v[i : i + 36].reshape(6, 6)
    return ImpedanceTarget(
        Pose(v[:3], v[3:7]), stamp, Twist(v[7:10], v[10:13]), gripper=gripper, k_st=k_st, stiffness=stiffness
    )


def _dec_observation(r: _Reader, flags: int, stamp: float) -> RobotObservation:
    if flags & OBS_OBJECT_DETECTED and not flags & OBS_GRIPPER:
        raise DecodeError("flags", "RobotObservation: object-detected flag without gripper flag")
    has_gripper = bool(flags & OBS_GRIPPER)
    extra = 7 + (4 if has_gripper else 0)
    dof = _arm_layout(r, extra, "RobotObservation")
    fast = _try_fast(_fast_observation, r, flags, stamp, dof)
    if fast is not None:
        return fast
    arm, v = _slow_arm(r, stamp, dof, extra, "RobotObservation")
    wrench = Wrench(v[:3], v[3:6], float(v[6]))
    gripper = None
    if has_gripper:
        gripper = GripperState(float(v[7]), float(v[8]), float(v[9]), bool(flags & OBS_OBJECT_DETECTED), float(v[10]))
    return RobotObservation(arm, wrench, gripper)


def _dec_diagnostics(r: _Reader, flags: int, stamp: float) -> ControllerDiagnostics:
    faults, reserved = r.unpack(_U32X2, "ControllerDiagnostics faults")
    if reserved != 0:
        raise DecodeError("invalid", "ControllerDiagnostics: reserved word must be 0")
    _expect_len(r, 8 * 50, "ControllerDiagnostics")
    v = r.f64(50, "ControllerDiagnostics")
    return ControllerDiagnostics(
        stamp,
        float(v[0]),
        v[2:38].reshape(6, 6),
        v[38:44],
        v[44:50],
        target_age=float(v[1]),
        faults=faults,
        holding=bool(flags & DIAG_HOLDING),
    )


def _dec_health(r: _Reader, flags: int, stamp: float) -> Health:
    status, name_len, n_counters, detail_len, reserved = r.unpack(_HEALTH, "Health header")
    if reserved != 0:
        raise DecodeError("invalid", "Health: reserved field must be 0")
    uptime = float(r.f64(1, "Health uptime")[0])
    node = r.text(name_len, "Health node")
    detail = r.text(detail_len, "Health detail")
    counters = []
    for _ in range(n_counters):
        (klen,) = r.unpack(_U8, "Health counter name length")
        key = r.text(klen, "Health counter name")
        (value,) = r.unpack(_U64, "Health counter value")
        counters.append((key, value))
    r.finish("Health")
    if len({k for k, _ in counters}) != len(counters):
        raise DecodeError("invalid", "Health: duplicate counter names")
    return Health(node, status, uptime, stamp, tuple(counters), detail)


def _dec_episode(r: _Reader, flags: int, stamp: float) -> EpisodeEvent:
    kind, reserved, task_len, episode = r.unpack(_EPISODE, "EpisodeEvent header")
    if reserved != 0:
        raise DecodeError("invalid", "EpisodeEvent: reserved byte must be 0")
    task = r.text(task_len, "EpisodeEvent task")
    r.finish("EpisodeEvent")
    return EpisodeEvent(kind, episode, stamp, task)


def _dec_claim(r: _Reader, flags: int, stamp: float) -> CommandClaim:
    kind, name_len, reserved16, reserved32 = r.unpack(_CLAIM, "CommandClaim header")
    if reserved16 != 0 or reserved32 != 0:
        raise DecodeError("invalid", "CommandClaim: reserved fields must be 0")
    node = r.text(name_len, "CommandClaim node")
    r.finish("CommandClaim")
    return CommandClaim(kind, stamp, node)


# --------------------------------------------------------------------------- registry

_Enc = Callable[[Any], Encoded]
_Dec = Callable[[_Reader, int, float], Any]

_BY_TYPE: dict[type, tuple[TypeId, _Enc]] = {
    Pose: (TypeId.POSE, _enc_pose),
    Twist: (TypeId.TWIST, _enc_twist),
    Wrench: (TypeId.WRENCH, _enc_wrench),
    ArmState: (TypeId.ARM_STATE, _enc_arm),
    GripperState: (TypeId.GRIPPER_STATE, _enc_gripper_state),
    GripperCommand: (TypeId.GRIPPER_COMMAND, _enc_gripper_command),
    CameraFrame: (TypeId.CAMERA_FRAME, _enc_camera),
    TeleopSample: (TypeId.TELEOP_SAMPLE, _enc_teleop),
    ImpedanceTarget: (TypeId.IMPEDANCE_TARGET, _enc_target),
    RobotObservation: (TypeId.ROBOT_OBSERVATION, _enc_observation),
    ControllerDiagnostics: (TypeId.CONTROLLER_DIAGNOSTICS, _enc_diagnostics),
    Health: (TypeId.HEALTH, _enc_health),
    EpisodeEvent: (TypeId.EPISODE_EVENT, _enc_episode),
    CommandClaim: (TypeId.COMMAND_CLAIM, _enc_claim),
}

# type id -> (class, decoder, allowed flag bits)
_BY_ID: dict[int, tuple[type, _Dec, int]] = {
    TypeId.POSE: (Pose, _dec_pose, 0),
    TypeId.TWIST: (Twist, _dec_twist, 0),
    TypeId.WRENCH: (Wrench, _dec_wrench, 0),
    TypeId.ARM_STATE: (ArmState, _dec_arm, 0),
    TypeId.GRIPPER_STATE: (GripperState, _dec_gripper_state, GRIPPER_OBJECT_DETECTED),
    TypeId.GRIPPER_COMMAND: (GripperCommand, _dec_gripper_command, 0),
    TypeId.CAMERA_FRAME: (CameraFrame, _dec_camera, 0),
    TypeId.TELEOP_SAMPLE: (TeleopSample, _dec_teleop, TELEOP_CLUTCH | TELEOP_RETAIN | TELEOP_DISCARD),
    TypeId.IMPEDANCE_TARGET: (ImpedanceTarget, _dec_target, TARGET_GRIPPER | TARGET_K_ST | TARGET_STIFFNESS),
    TypeId.ROBOT_OBSERVATION: (RobotObservation, _dec_observation, OBS_GRIPPER | OBS_OBJECT_DETECTED),
    TypeId.CONTROLLER_DIAGNOSTICS: (ControllerDiagnostics, _dec_diagnostics, DIAG_HOLDING),
    TypeId.HEALTH: (Health, _dec_health, 0),
    TypeId.EPISODE_EVENT: (EpisodeEvent, _dec_episode, 0),
    TypeId.COMMAND_CLAIM: (CommandClaim, _dec_claim, 0),
}

MESSAGE_TYPES: tuple[type, ...] = tuple(_BY_TYPE)


def type_id_of(cls: type) -> TypeId:
    """The wire type id of a message class."""
    try:
        return _BY_TYPE[cls][0]
    except KeyError:
        known = [c.__name__ for c in _BY_TYPE]
        raise ValidationError(f"{cls.__name__} is not a wire message type; known: {known}") from None


# --------------------------------------------------------------------------- public API


def encode(msg: Message, *, seq: int = 0, source: int = 0, sent_ns: int = 0) -> bytes:
    """Serialize `msg` to header + payload bytes. `seq` wraps modulo 2**32."""
    try:
        type_id, enc = _BY_TYPE[type(msg)]
    except KeyError:
        raise ValidationError(f"cannot encode {type(msg).__name__}: not a wire message type") from None
    flags, stamp, payload = enc(msg)
    if len(payload) > MAX_PAYLOAD:
        raise ValidationError(f"{type(msg).__name__}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = _HEADER.pack(
        MAGIC, VERSION, type_id, flags, source & 0xFFFFFFFF, seq & 0xFFFFFFFF, stamp, sent_ns, len(payload), 0
    )
    return head + payload


def read_header(data: bytes | bytearray | memoryview) -> Header:
    """Parse and check the header only (magic, version, type, flags, stamp, length)."""
    try:
        if len(data) < HEADER_SIZE:
            raise DecodeError("length", f"message of {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
        magic, version, type_id, flags, source, seq, stamp, sent_ns, length, reserved = _HEADER.unpack_from(data, 0)
    except (TypeError, struct.error) as exc:
        raise DecodeError("invalid", f"not a byte buffer: {exc}") from None
    if magic != MAGIC:
        raise DecodeError("magic", f"expected magic {MAGIC!r}, got {bytes(magic)!r}")
    if version != VERSION:
        raise DecodeError("version", f"schema version {version} is not supported (this decoder reads {VERSION})")
    entry = _BY_ID.get(type_id)
    if entry is None:
        raise DecodeError("type", f"unknown message type id {type_id}")
    if flags & ~entry[2]:
        raise DecodeError("flags", f"unknown flag bits {flags & ~entry[2]:#06x} for {entry[0].__name__}")
    if reserved != 0:
        raise DecodeError("invalid", "header reserved word must be 0")
    if not math.isfinite(stamp):
        raise DecodeError("invalid", f"header stamp must be finite, got {stamp}")
    if length > MAX_PAYLOAD:
        raise DecodeError("length", f"payload length {length} exceeds {MAX_PAYLOAD}")
    if len(data) != HEADER_SIZE + length:
        raise DecodeError("length", f"header says {length} payload bytes, message carries {len(data) - HEADER_SIZE}")
    return Header(version, type_id, flags, source, seq, stamp, sent_ns, length)


def decode_with_header(data: bytes | bytearray | memoryview, expected: type[T] | None = None) -> tuple[Header, T]:
    """Decode one message; with `expected`, a message of another type is a `DecodeError`."""
    try:
        if type(data) is not bytes:
            data = bytes(data)  # immutable copy (bytearray, memoryview, zenoh.ZBytes): arrays may view it
        header = read_header(data)
        cls, dec, _ = _BY_ID[header.type_id]
        if expected is not None and cls is not expected:
            raise DecodeError("type", f"expected {expected.__name__}, got {cls.__name__}")
        msg = dec(_Reader(data, HEADER_SIZE, HEADER_SIZE + header.payload_len), header.flags, header.stamp)
    except DecodeError:
        raise
    except ValidationError as exc:
        raise DecodeError("invalid", str(exc)) from None
    except (struct.error, ValueError, TypeError, IndexError, ArithmeticError, RuntimeWarning) as exc:
        # RuntimeWarning arrives as an exception only where warnings are errors (numpy overflow
        # while validating absurd values); either way the message is invalid.
        raise DecodeError("invalid", f"{type(exc).__name__}: {exc}") from None
    return header, cast(T, msg)


def decode(data: bytes | bytearray | memoryview, expected: type[T] | None = None) -> T:
    """Decode one message (see `decode_with_header`)."""
    return decode_with_header(data, expected)[1]
