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
    FAULT_MASK,
    CommandClaim,
    ControllerDiagnostics,
    EpisodeEvent,
    Fault,
    Health,
    RobotObservation,
    TaskState,
)
from impact_hal.types import (
    QUAT_NORM_TOL,
    ArmState,
    CameraFrame,
    GripperCommand,
    GripperState,
    ImpedanceTarget,
    Pose,
    SceneSnapshot,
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
    | TaskState
    | SceneSnapshot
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
    TASK_STATE = 15
    SCENE_SNAPSHOT = 16


# Flag bits (header bytes 6-7), per type.
GRIPPER_OBJECT_DETECTED = 1 << 0
TELEOP_CLUTCH, TELEOP_RETAIN, TELEOP_DISCARD = 1 << 0, 1 << 1, 1 << 2
TARGET_GRIPPER, TARGET_K_ST, TARGET_STIFFNESS = 1 << 0, 1 << 1, 1 << 2
OBS_GRIPPER, OBS_OBJECT_DETECTED = 1 << 0, 1 << 1
DIAG_HOLDING = 1 << 0
TASK_SUCCESS, TASK_INK, TASK_PLUG, TASK_INSERTED = 1 << 0, 1 << 1, 1 << 2, 1 << 3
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
_TASK = struct.Struct("<HBBIdd")  # ink cells, task name length, reserved u8, reserved u32, erased, depth
_SNAPSHOT = struct.Struct("<qHHII")  # seed, joints, free bodies, mark cells, reserved u32
MAX_SNAPSHOT_BODIES = 1024
MAX_SNAPSHOT_CELLS = 1 << 20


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


def _arm_block(m: ArmState) -> tuple[bytes, list[Any]]:
    """The ArmState prefix (dof, reserved) and its float parts, shared by ArmState and RobotObservation."""
    if m.dof > MAX_DOF:
        raise ValidationError(f"ArmState: at most {MAX_DOF} joints on the wire, got {m.dof}")
    p, t = m.tcp_pose, m.tcp_twist
    return _U32X2.pack(m.dof, 0), [m.q, m.dq, m.tau, p.position, p.quaternion, t.linear, t.angular]


def _enc_arm(m: ArmState) -> Encoded:
    head, parts = _arm_block(m)
    return 0, m.stamp, head + _pack(np.concatenate(parts))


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
    head, parts = _arm_block(m.arm)
    w = m.wrench
    parts += [w.force, w.torque, (w.stamp,)]
    flags = 0
    g = m.gripper
    if g is not None:
        flags |= OBS_GRIPPER | (OBS_OBJECT_DETECTED if g.object_detected else 0)
        parts.append((g.width, g.velocity, g.force, g.stamp))
    return flags, m.arm.stamp, head + _pack(np.concatenate(parts))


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


def _enc_task(m: TaskState) -> Encoded:
    task = _utf8(m.task)
    flags = (TASK_SUCCESS if m.success else 0) | (TASK_INSERTED if m.inserted else 0)
    erased = depth = 0.0
    if m.erased_fraction is not None:
        flags |= TASK_INK
        erased = m.erased_fraction
    if m.insertion_depth is not None:
        flags |= TASK_PLUG
        depth = m.insertion_depth
    mask = np.packbits(np.array(m.ink_erased, dtype=bool), bitorder="little").tobytes() if m.ink_erased else b""
    return flags, m.stamp, _TASK.pack(len(m.ink_erased), len(task), 0, 0, erased, depth) + task + mask


def _enc_snapshot(m: SceneSnapshot) -> Encoded:
    if len(m.joints) > MAX_DOF or len(m.bodies) > MAX_SNAPSHOT_BODIES or len(m.erased) > MAX_SNAPSHOT_CELLS:
        raise ValidationError(
            f"SceneSnapshot: at most {MAX_DOF} joints, {MAX_SNAPSHOT_BODIES} bodies and {MAX_SNAPSHOT_CELLS} "
            f"mark cells on the wire, got {len(m.joints)}, {len(m.bodies)} and {len(m.erased)}"
        )
    head = _SNAPSHOT.pack(m.seed, len(m.joints), len(m.bodies), len(m.erased), 0)
    mask = np.packbits(m.erased, bitorder="little").tobytes()
    return 0, m.stamp, head + _pack(m.joints) + _pack(m.bodies) + mask


# --------------------------------------------------------------------------- building messages from floats
# The type constructors validate field by field, which puts a 7-DoF ArmState decode near
# 100 us on a loaded 2-core machine. For the hot types the codec first tries a stricter check
# of the whole float block at once: the sum of squares is finite (so every element is finite
# and below ~1e154, which implies every per-field check of `impact_hal.types`), quaternions
# are unit within QUAT_NORM_TOL, widths >= 0, a target's k_st > 0, a diagnostics' k_st and
# target_age >= 0 and its fault bits known. If it passes, the frozen dataclasses
# are built directly; if anything fails (`_SlowPathError`), the constructors decode the same bytes and
# decide, so the codec accepts and rejects exactly what the constructors do. `_FAST` is off if
# the dataclass fields ever differ from `_FAST_FIELDS`; tests/test_transport_codec.py fuzzes
# both paths against each other.
#
# Each layout (where a field sits in the float block) is written once, in `_Constructors` and the
# `_msg_*` builders; the two paths differ only in the kit they pass: `_Constructors` (the
# constructors decide) or `_Direct` (the fast checks decide, else `_SlowPathError`).

_FAST_FIELDS: dict[type, tuple[str, ...]] = {
    Pose: ("position", "quaternion"),
    Twist: ("linear", "angular"),
    Wrench: ("force", "torque", "stamp"),
    ArmState: ("q", "dq", "tau", "tcp_pose", "tcp_twist", "stamp"),
    GripperState: ("width", "velocity", "force", "object_detected", "stamp"),
    GripperCommand: ("width", "speed", "force"),
    ImpedanceTarget: ("pose", "stamp", "twist", "gripper", "k_st", "stiffness"),
    RobotObservation: ("arm", "wrench", "gripper"),
    ControllerDiagnostics: ("stamp", "k_st", "stiffness", "force", "pose_error", "target_age", "faults", "holding"),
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


class _Constructors:
    """Builds messages out of a float block through the type constructors, which validate every
    field: the reference path. The layout of the shared blocks (pose, twist, wrench, arm state)
    is written here once; `_Direct` changes only how a value is checked and built. (Plain methods,
    not static ones: they are the cheapest to call on the hot path.)"""

    __slots__ = ()

    def new(self, cls: type[T], *values: Any) -> T:
        """The constructor, positional (in the field order of `_FAST_FIELDS`)."""
        return cls(*values)

    def unit(self, q: np.ndarray) -> np.ndarray:
        return q

    def nonneg(self, x: float) -> float:
        return x

    def k_st(self, k_st: float) -> float:
        if math.isnan(k_st):
            raise DecodeError("invalid", "ImpedanceTarget.k_st is NaN")
        return k_st

    def stiffness(self, v: np.ndarray, i: int) -> np.ndarray:
        return v[i : i + 36].reshape(6, 6)

    def faults(self, bits: int) -> int | Fault:
        return bits

    def gripper_state(self, width: float, velocity: float, force: float, detected: bool, stamp: float) -> GripperState:
        return GripperState(width, velocity, force, detected, stamp)

    def gripper_command(self, width: float, speed: float, force: float) -> GripperCommand:
        return GripperCommand(width, speed, force)

    def pose(self, v: np.ndarray, i: int) -> Pose:
        """position xyz, quaternion xyzw at v[i : i + 7]."""
        return self.new(Pose, v[i : i + 3], self.unit(v[i + 3 : i + 7]))

    def twist(self, v: np.ndarray, i: int) -> Twist:
        """linear, angular at v[i : i + 6]."""
        return self.new(Twist, v[i : i + 3], v[i + 3 : i + 6])

    def wrench(self, v: np.ndarray, i: int, stamp: float) -> Wrench:
        """force, torque at v[i : i + 6]."""
        return self.new(Wrench, v[i : i + 3], v[i + 3 : i + 6], stamp)

    def arm(self, v: np.ndarray, dof: int, stamp: float) -> ArmState:
        """The ArmState block: q, dq, tau (dof each), TCP pose (7), TCP twist (6)."""
        a = 3 * dof
        return self.new(
            ArmState, v[:dof], v[dof : 2 * dof], v[2 * dof : a], self.pose(v, a), self.twist(v, a + 7), stamp
        )


class _Direct(_Constructors):
    """Builds the same layouts directly from a block that passed `_block`; any value the
    constructors might reject is a `_SlowPathError` instead (see above)."""

    __slots__ = ()

    def new(self, cls: type[T], *values: Any) -> T:
        """A frozen dataclass from already-validated values (field order of `_FAST_FIELDS`)."""
        obj = _object_new(cls)
        for setter, value in zip(_SETTERS[cls], values):  # noqa: B905 - arity fixed by the callers
            setter(obj, value)
        return obj

    def unit(self, q: np.ndarray) -> np.ndarray:
        if abs(math.hypot(*q.tolist()) - 1.0) > QUAT_NORM_TOL:
            raise _SlowPathError
        return q

    def nonneg(self, x: float) -> float:
        if x < 0.0:
            raise _SlowPathError
        return x

    def k_st(self, k_st: float) -> float:
        if k_st <= 0.0:
            raise _SlowPathError
        return k_st

    def stiffness(self, v: np.ndarray, i: int) -> np.ndarray:
        raise _SlowPathError  # the PSD check of a 6x6 matrix stays with the constructor (`_dec_target`)

    def faults(self, bits: int) -> int | Fault:
        if bits & ~FAULT_MASK:
            raise _SlowPathError
        return Fault(bits)

    def gripper_state(self, width: float, velocity: float, force: float, detected: bool, stamp: float) -> GripperState:
        if width < 0.0:
            raise _SlowPathError
        return self.new(GripperState, width, velocity, force, detected, stamp)

    def gripper_command(self, width: float, speed: float, force: float) -> GripperCommand:
        if width < 0.0 or speed < 0.0 or force < 0.0:
            raise _SlowPathError
        return self.new(GripperCommand, width, speed, force)


def _block(r: _Reader, n: int, what: str) -> np.ndarray:
    """n float64s as a read-only native array whose sum of squares is finite (else `_SlowPathError`)."""
    v = r.f64(n, what)  # a read-only view of the (immutable) message bytes
    if not _LITTLE_ENDIAN:
        v = v.astype(np.float64)
        v.flags.writeable = False
    if not math.isfinite(v.dot(v)):
        raise _SlowPathError
    return v


_CONSTRUCTORS = _Constructors()
_DIRECT = _Direct()
_Build = Callable[..., Any]  # (kit, float block, *args) -> message


def _floats(r: _Reader, n: int, what: str, build: _Build, *args: Any) -> Any:
    """Check that exactly n float64s remain, read them and `build` the message: with `_DIRECT`
    where the fast checks pass (on `_SlowPathError`, or numpy's overflow warning raised as an error
    where warnings are errors, the reader rewinds), else with `_CONSTRUCTORS`, which decide."""
    _expect_len(r, 8 * n, what)
    if _FAST:
        pos = r.pos
        try:
            return build(_DIRECT, _block(r, n, what), *args)
        except (_SlowPathError, RuntimeWarning):
            r.pos = pos
    return build(_CONSTRUCTORS, r.f64(n, what), *args)


def _constructed(r: _Reader, n: int, what: str, build: _Build, *args: Any) -> Any:
    """`_floats` without the fast try: for messages the fast checks would only defer (a full
    stiffness matrix, whose PSD check stays with the constructor) or that are not hot."""
    _expect_len(r, 8 * n, what)
    return build(_CONSTRUCTORS, r.f64(n, what), *args)


def _msg_arm(kit: _Constructors, v: np.ndarray, dof: int, stamp: float) -> ArmState:
    return kit.arm(v, dof, stamp)


def _msg_teleop(kit: _Constructors, v: np.ndarray, flags: int, stamp: float) -> TeleopSample:
    """Pose (7), trigger. Built with `_CONSTRUCTORS` only (no fast path: device rate)."""
    return TeleopSample(
        kit.pose(v, 0),
        bool(flags & TELEOP_CLUTCH),
        float(v[7]),
        stamp,
        retain=bool(flags & TELEOP_RETAIN),
        discard=bool(flags & TELEOP_DISCARD),
    )


def _msg_target(kit: _Constructors, v: np.ndarray, flags: int, stamp: float) -> ImpedanceTarget:
    i = 13
    gripper = k_st = stiffness = None
    if flags & TARGET_GRIPPER:
        gripper = kit.gripper_command(*v[13:16].tolist())
        i = 16
    if flags & TARGET_K_ST:
        k_st = kit.k_st(float(v[i]))
        i += 1
    if flags & TARGET_STIFFNESS:
        stiffness = kit.stiffness(v, i)
    # positional: the field order is pinned by `_FAST_FIELDS` (tests fail if it changes)
    return kit.new(ImpedanceTarget, kit.pose(v, 0), stamp, kit.twist(v, 7), gripper, k_st, stiffness)


def _msg_observation(kit: _Constructors, v: np.ndarray, flags: int, stamp: float, dof: int) -> RobotObservation:
    arm = kit.arm(v, dof, stamp)
    i = 3 * dof + 13
    wrench = kit.wrench(v, i, float(v[i + 6]))
    gripper = None
    if flags & OBS_GRIPPER:
        width, velocity, force, gripper_stamp = v[i + 7 : i + 11].tolist()
        gripper = kit.gripper_state(width, velocity, force, bool(flags & OBS_OBJECT_DETECTED), gripper_stamp)
    return kit.new(RobotObservation, arm, wrench, gripper)


def _msg_diagnostics(kit: _Constructors, v: np.ndarray, flags: int, stamp: float, faults: int) -> ControllerDiagnostics:
    """k_st, target_age, K (36), F_c (6), pose error (6). A target_age of +inf (before the first
    target) fails the block check: such messages take the constructors' path."""
    k_st, target_age = v[:2].tolist()
    return kit.new(
        ControllerDiagnostics,
        stamp,
        kit.nonneg(k_st),
        v[2:38].reshape(6, 6),
        v[38:44],
        v[44:50],
        kit.nonneg(target_age),
        kit.faults(faults),
        bool(flags & DIAG_HOLDING),
    )


# --------------------------------------------------------------------------- decoders
# Each takes (reader over the payload, flags, header stamp) and returns the message. Prefix and
# flag checks come first; `_floats` then checks the length and builds the message (both paths).


def _fixed(what: str, n: int, build: _Build) -> _Dec:
    """The decoder of a payload of exactly n float64s."""

    def dec(r: _Reader, flags: int, stamp: float) -> Any:
        return _floats(r, n, what, build, flags, stamp)

    return dec


_dec_pose = _fixed("Pose", 7, lambda kit, v, flags, stamp: kit.pose(v, 0))
_dec_twist = _fixed("Twist", 6, lambda kit, v, flags, stamp: kit.twist(v, 0))
_dec_wrench = _fixed("Wrench", 6, lambda kit, v, flags, stamp: kit.wrench(v, 0, stamp))
_dec_gripper_state = _fixed(
    "GripperState",
    3,
    lambda kit, v, flags, stamp: kit.gripper_state(*v.tolist(), bool(flags & GRIPPER_OBJECT_DETECTED), stamp),
)
_dec_gripper_command = _fixed("GripperCommand", 3, lambda kit, v, flags, stamp: kit.gripper_command(*v.tolist()))


def _dec_teleop(r: _Reader, flags: int, stamp: float) -> TeleopSample:
    return cast(TeleopSample, _constructed(r, 8, "TeleopSample", _msg_teleop, flags, stamp))  # device rate


def _arm_layout(r: _Reader, what: str) -> int:
    """Check the ArmState prefix (dof, reserved); returns dof (`_floats` checks the length)."""
    dof, reserved = r.unpack(_U32X2, f"{what} dof")
    if not 1 <= dof <= MAX_DOF:
        raise DecodeError("invalid", f"{what}: dof must be in [1, {MAX_DOF}], got {dof}")
    if reserved != 0:
        raise DecodeError("invalid", f"{what}: reserved word must be 0")
    return int(dof)


def _dec_arm(r: _Reader, flags: int, stamp: float) -> ArmState:
    dof = _arm_layout(r, "ArmState")
    return cast(ArmState, _floats(r, 3 * dof + 13, "ArmState", _msg_arm, dof, stamp))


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


def _dec_target(r: _Reader, flags: int, stamp: float) -> ImpedanceTarget:
    if flags & TARGET_K_ST and flags & TARGET_STIFFNESS:
        raise DecodeError("flags", "ImpedanceTarget: k_st and stiffness flags are exclusive")
    n = 13 + (3 if flags & TARGET_GRIPPER else 0) + (1 if flags & TARGET_K_ST else 0)
    n += 36 if flags & TARGET_STIFFNESS else 0
    read = _constructed if flags & TARGET_STIFFNESS else _floats
    return cast(ImpedanceTarget, read(r, n, "ImpedanceTarget", _msg_target, flags, stamp))


def _dec_observation(r: _Reader, flags: int, stamp: float) -> RobotObservation:
    if flags & OBS_OBJECT_DETECTED and not flags & OBS_GRIPPER:
        raise DecodeError("flags", "RobotObservation: object-detected flag without gripper flag")
    extra = 7 + (4 if flags & OBS_GRIPPER else 0)
    dof = _arm_layout(r, "RobotObservation")
    return cast(
        RobotObservation, _floats(r, 3 * dof + 13 + extra, "RobotObservation", _msg_observation, flags, stamp, dof)
    )


def _dec_diagnostics(r: _Reader, flags: int, stamp: float) -> ControllerDiagnostics:
    faults, reserved = r.unpack(_U32X2, "ControllerDiagnostics faults")
    if reserved != 0:
        raise DecodeError("invalid", "ControllerDiagnostics: reserved word must be 0")
    return cast(ControllerDiagnostics, _floats(r, 50, "ControllerDiagnostics", _msg_diagnostics, flags, stamp, faults))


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


def _dec_task(r: _Reader, flags: int, stamp: float) -> TaskState:
    if flags & TASK_INSERTED and not flags & TASK_PLUG:
        raise DecodeError("flags", "TaskState: inserted flag without the plug flag")
    cells, task_len, reserved8, reserved32, erased, depth = r.unpack(_TASK, "TaskState header")
    if reserved8 != 0 or reserved32 != 0:
        raise DecodeError("invalid", "TaskState: reserved fields must be 0")
    if (cells and not flags & TASK_INK) or (erased != 0.0 and not flags & TASK_INK):
        raise DecodeError("invalid", "TaskState: ink cells or an erased fraction without the ink flag")
    if depth != 0.0 and not flags & TASK_PLUG:
        raise DecodeError("invalid", "TaskState: an insertion depth without the plug flag")
    task = r.text(task_len, "TaskState task")
    packed = r.u8s((cells + 7) // 8, "TaskState ink mask")
    r.finish("TaskState")
    bits = np.unpackbits(packed, bitorder="little")
    if bits[cells:].any():
        raise DecodeError("invalid", "TaskState: padding bits of the ink mask must be 0")
    return TaskState(
        stamp,
        task,
        bool(flags & TASK_SUCCESS),
        float(erased) if flags & TASK_INK else None,
        tuple(bits[:cells].astype(bool).tolist()),
        float(depth) if flags & TASK_PLUG else None,
        bool(flags & TASK_INSERTED),
    )


def _dec_snapshot(r: _Reader, flags: int, stamp: float) -> SceneSnapshot:
    seed, joints, bodies, cells, reserved = r.unpack(_SNAPSHOT, "SceneSnapshot header")
    if reserved != 0:
        raise DecodeError("invalid", "SceneSnapshot: reserved fields must be 0")
    if not 0 < joints <= MAX_DOF or bodies > MAX_SNAPSHOT_BODIES or cells > MAX_SNAPSHOT_CELLS:
        raise DecodeError(
            "invalid",
            f"SceneSnapshot: 1..{MAX_DOF} joints, <= {MAX_SNAPSHOT_BODIES} bodies, <= {MAX_SNAPSHOT_CELLS} cells; "
            f"got {joints}, {bodies}, {cells}",
        )
    q = r.f64(joints, "SceneSnapshot joints")
    poses = r.f64(7 * bodies, "SceneSnapshot bodies").reshape(bodies, 7)
    packed = r.u8s((cells + 7) // 8, "SceneSnapshot erased mask")
    r.finish("SceneSnapshot")
    bits = np.unpackbits(packed, bitorder="little")
    if bits[cells:].any():
        raise DecodeError("invalid", "SceneSnapshot: padding bits of the erased mask must be 0")
    return SceneSnapshot(stamp, seed, q, poses, bits[:cells].astype(bool))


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
    TaskState: (TypeId.TASK_STATE, _enc_task),
    SceneSnapshot: (TypeId.SCENE_SNAPSHOT, _enc_snapshot),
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
    TypeId.TASK_STATE: (TaskState, _dec_task, TASK_SUCCESS | TASK_INK | TASK_PLUG | TASK_INSERTED),
    TypeId.SCENE_SNAPSHOT: (SceneSnapshot, _dec_snapshot, 0),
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
