"""Transport-level message types: the bundled state, controller diagnostics, node health and
episode events. Frozen, validated on construction like `impact_hal.types`.

They are defined here rather than in `impact_hal.types` because only the transport and the
nodes produce them; the codec treats them exactly like the core types.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from impact_hal.errors import ValidationError
from impact_hal.transport.keys import validate_name
from impact_hal.types import ArmState, GripperState, Wrench

__all__ = [
    "CommandClaim",
    "CommandKind",
    "ControllerDiagnostics",
    "EpisodeEvent",
    "EpisodeKind",
    "Fault",
    "Health",
    "RobotObservation",
    "Status",
    "TaskState",
]

MAX_TEXT_BYTES = 255  # every string on the wire has a u8 or u16 length; names and counter names use u8
MAX_DETAIL_BYTES = 4096
MAX_COUNTERS = 1024
U64_MAX = 2**64 - 1
MAX_INK_CELLS = 65535  # TaskState's cell count is a u16 on the wire


def _number(owner: object, name: str, value: Any, *, allow_inf: bool = False, low: float | None = None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{type(owner).__name__}.{name}: expected a number, got {value!r}") from None
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ValidationError(f"{type(owner).__name__}.{name}: must be finite, got {v}")
    if low is not None and v < low:
        raise ValidationError(f"{type(owner).__name__}.{name}: must be >= {low}, got {v}")
    object.__setattr__(owner, name, v)
    return v


def _matrix(owner: object, name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{type(owner).__name__}.{name}: not convertible to float64: {exc}") from None
    if arr.shape != shape:
        raise ValidationError(f"{type(owner).__name__}.{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{type(owner).__name__}.{name}: contains NaN or inf")
    arr.flags.writeable = False
    object.__setattr__(owner, name, arr)
    return arr


def _text(owner: object, name: str, value: Any, limit: int) -> str:
    if not isinstance(value, str):
        raise ValidationError(f"{type(owner).__name__}.{name}: expected str, got {type(value).__name__}")
    try:
        n = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        raise ValidationError(f"{type(owner).__name__}.{name}: not encodable as UTF-8") from None
    if n > limit:
        raise ValidationError(f"{type(owner).__name__}.{name}: at most {limit} UTF-8 bytes, got {n}")
    return value


def _flag(owner: object, name: str) -> None:
    v = getattr(owner, name)
    if not isinstance(v, (bool, np.bool_)):
        raise ValidationError(f"{type(owner).__name__}.{name}: expected bool, got {v!r}")
    object.__setattr__(owner, name, bool(v))


@dataclass(frozen=True, slots=True)
class RobotObservation:
    """What the controller publishes on ``impact/<robot>/state`` every tick: the arm reading,
    the external wrench ``F_ext`` at the TCP (base frame), and the gripper reading if any.

    One bundled message (not three keys) so a subscriber always gets a consistent snapshot of
    one tick, and the 18-D learning state is built from a single sample. `stamp` is the arm's.
    """

    arm: ArmState
    wrench: Wrench = field(default_factory=Wrench)
    gripper: GripperState | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.arm, ArmState):
            raise ValidationError(f"RobotObservation.arm: expected ArmState, got {type(self.arm).__name__}")
        if not isinstance(self.wrench, Wrench):
            raise ValidationError(f"RobotObservation.wrench: expected Wrench, got {type(self.wrench).__name__}")
        if self.gripper is not None and not isinstance(self.gripper, GripperState):
            raise ValidationError("RobotObservation.gripper: expected GripperState or None")

    @property
    def stamp(self) -> float:
        return self.arm.stamp


class Fault(IntFlag):
    """Controller fault bits (u32 on the wire). A diagnostics message says whether the
    controller holds in its own `holding` flag; the bits say why it holds, and a few report
    a condition that is no hold (ENERGY_TANK, MULTIPLE_SOURCES, IGNORED_FIELDS: the arm
    still tracks). NONE: tracking, nothing to report."""

    NONE = 0
    TARGET_STALE = 1 << 0  # hold: no target within the watchdog timeout
    TARGET_INVALID = 1 << 1  # hold: NaN / inf / malformed target
    TARGET_JUMP = 1 << 2  # hold: target jumped beyond the configured limit from the last accepted one
    WORKSPACE = 1 << 3  # hold: target outside the workspace box
    TORQUE_LIMIT = 1 << 4  # hold: the computed torque was not finite
    ENERGY_TANK = 1 << 5  # passivity tank empty (no hold)
    BACKEND = 1 << 6  # the backend reported an error
    MULTIPLE_SOURCES = 1 << 7  # no hold: targets from a source that is not the commander were rejected
    TARGET_LIMIT = 1 << 8  # hold: twist beyond the hard limit, or a full K / D not symmetric PSD
    SPEED_REFLEX = 1 << 9  # hold: the TCP or a joint moved faster than the reflex limit
    IGNORED_FIELDS = 1 << 10  # no hold: the last accepted target carried k_st / K the active law ignores


FAULT_MASK = int(sum(int(f) for f in Fault))


@dataclass(frozen=True, slots=True)
class ControllerDiagnostics:
    """Controller internals for monitoring and evaluation: the applied Cartesian stiffness K_c
    (6x6, N/m and Nm/rad), the self-tuned ``k_st``, the commanded wrench ``F_c`` (6), the pose
    error (position m, rotation-log rad), the age of the newest target (s, inf before the
    first) and the fault bits. `holding` is True while the controller holds the last safe pose."""

    stamp: float
    k_st: float
    stiffness: np.ndarray
    force: np.ndarray
    pose_error: np.ndarray
    target_age: float = math.inf
    faults: Fault = Fault.NONE
    holding: bool = False

    def __post_init__(self) -> None:
        _number(self, "stamp", self.stamp)
        _number(self, "k_st", self.k_st, low=0.0)
        _matrix(self, "stiffness", self.stiffness, (6, 6))
        _matrix(self, "force", self.force, (6,))
        _matrix(self, "pose_error", self.pose_error, (6,))
        _number(self, "target_age", self.target_age, allow_inf=True, low=0.0)
        f = self.faults
        if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or not 0 <= int(f) <= FAULT_MASK:
            raise ValidationError(f"ControllerDiagnostics.faults: expected Fault bits, got {f!r}")
        if int(f) & ~FAULT_MASK:
            raise ValidationError(f"ControllerDiagnostics.faults: unknown bits in {int(f):#x}")
        object.__setattr__(self, "faults", Fault(int(f)))
        _flag(self, "holding")


class Status(IntEnum):
    """A node's health status."""

    OK = 0
    DEGRADED = 1  # running, but something needs attention (drops, stale inputs)
    FAULT = 2  # not doing its job


@dataclass(frozen=True, slots=True)
class Health:
    """A node's periodic health report on ``impact/<robot>/health``.

    `counters` maps counter names (e.g. ``target.rx``, ``target.dropped.version``) to
    non-negative integers; it is stored as a sorted tuple of pairs so the message stays
    immutable and hashable. `stamp` is wall-clock time (UNIX seconds) of the report and
    `uptime` the node's monotonic uptime (s).
    """

    node: str
    status: Status
    uptime: float
    stamp: float
    counters: tuple[tuple[str, int], ...] = ()
    detail: str = ""

    def __post_init__(self) -> None:
        validate_name(self.node, "Health.node")
        st = self.status
        if isinstance(st, bool) or not isinstance(st, (int, np.integer)) or int(st) not in set(Status):
            raise ValidationError(f"Health.status: expected one of {[s.name for s in Status]}, got {st!r}")
        object.__setattr__(self, "status", Status(int(st)))
        _number(self, "uptime", self.uptime, low=0.0)
        _number(self, "stamp", self.stamp)
        _text(self, "detail", self.detail, MAX_DETAIL_BYTES)
        items = self.counters.items() if isinstance(self.counters, Mapping) else self.counters
        try:
            pairs = sorted((k, v) for k, v in items)
        except (TypeError, ValueError):
            raise ValidationError("Health.counters: expected a mapping or pairs of (name, int)") from None
        if len(pairs) > MAX_COUNTERS:
            raise ValidationError(f"Health.counters: at most {MAX_COUNTERS} counters, got {len(pairs)}")
        out: list[tuple[str, int]] = []
        for k, v in pairs:
            _text(self, "counters", k, MAX_TEXT_BYTES)
            if not k:
                raise ValidationError("Health.counters: counter names must be non-empty")
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= int(v) <= U64_MAX:
                raise ValidationError(f"Health.counters[{k!r}]: expected an int in [0, 2**64), got {v!r}")
            if out and out[-1][0] == k:
                raise ValidationError(f"Health.counters: duplicate counter {k!r}")
            out.append((k, int(v)))
        object.__setattr__(self, "counters", tuple(out))

    def counter(self, name: str, default: int = 0) -> int:
        """One counter's value (`default` if absent)."""
        for k, v in self.counters:
            if k == name:
                return v
        return default

    def as_dict(self) -> dict[str, int]:
        return dict(self.counters)


class EpisodeKind(IntEnum):
    """What an episode event announces."""

    START = 1  # a new episode (demonstration or rollout) begins, recording (the clutch engaged)
    RETAIN = 2  # the episode ended and is kept (saved)
    DISCARD = 3  # the episode ended and is dropped
    PAUSE = 4  # the clutch was released inside the episode: frames from here on are not recorded
    RESUME = 5  # the clutch engaged again inside the episode: recording goes on


@dataclass(frozen=True, slots=True)
class EpisodeEvent:
    """Start / retain / discard of episode number `episode` of `task` (a LeRobot task string),
    and the clutch inside it (PAUSE / RESUME: a recorder keeps frames only while engaged)."""

    kind: EpisodeKind
    episode: int
    stamp: float
    task: str = ""

    def __post_init__(self) -> None:
        k = self.kind
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) not in set(EpisodeKind):
            raise ValidationError(f"EpisodeEvent.kind: expected one of {[k.name for k in EpisodeKind]}, got {k!r}")
        object.__setattr__(self, "kind", EpisodeKind(int(k)))
        e = self.episode
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or not 0 <= int(e) < 2**32:
            raise ValidationError(f"EpisodeEvent.episode: expected an int in [0, 2**32), got {e!r}")
        object.__setattr__(self, "episode", int(e))
        _number(self, "stamp", self.stamp)
        _text(self, "task", self.task, 65535)


class CommandKind(IntEnum):
    """What a `CommandClaim` asks of the controller."""

    CLAIM = 1  # make the sender the commander (granted unless another commander is active)
    RELEASE = 2  # the sender stops commanding: the next source may take over at once


@dataclass(frozen=True, slots=True)
class CommandClaim:
    """A client's claim or release of command on ``impact/<robot>/command`` (docs/wire.md,
    "One commander"). The claimant is the header's ``source``: a client sends its claims with
    the source id of its targets. `node` names the client for logs and health (may be empty)."""

    kind: CommandKind
    stamp: float = 0.0
    node: str = ""

    def __post_init__(self) -> None:
        k = self.kind
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) not in set(CommandKind):
            raise ValidationError(f"CommandClaim.kind: expected one of {[k.name for k in CommandKind]}, got {k!r}")
        object.__setattr__(self, "kind", CommandKind(int(k)))
        _number(self, "stamp", self.stamp)
        if self.node:
            validate_name(self.node, "CommandClaim.node")
        else:
            _text(self, "node", self.node, 0)


@dataclass(frozen=True, slots=True)
class TaskState:
    """The simulated scene's task progress on ``impact/<robot>/task`` (docs/wire.md): what the
    in-process tools read from `Robot.task_state()`, for a remote operator, recorder or monitor.

    `task` names the task (``wipe``, ``plug``); `success` is its success check now.
    `erased_fraction` (0-1) and `ink_erased` (one flag per ink cell, the scene's mark order)
    exist only where the scene has ink, `insertion_depth` (m) and `inserted` only where it has
    a plug: None / ``()`` / False where absent (never NaN; flag bits on the wire). A real robot
    publishes none."""

    stamp: float
    task: str
    success: bool = False
    erased_fraction: float | None = None
    ink_erased: tuple[bool, ...] = ()
    insertion_depth: float | None = None
    inserted: bool = False

    def __post_init__(self) -> None:
        _number(self, "stamp", self.stamp)
        _text(self, "task", self.task, MAX_TEXT_BYTES)
        _flag(self, "success")
        _flag(self, "inserted")
        if self.erased_fraction is not None:
            v = _number(self, "erased_fraction", self.erased_fraction, low=0.0)
            if v > 1.0:
                raise ValidationError(f"TaskState.erased_fraction: must be <= 1, got {v}")
        try:
            ink = tuple(self.ink_erased)
        except TypeError:
            raise ValidationError("TaskState.ink_erased: expected a sequence of bools") from None
        if not all(isinstance(e, (bool, np.bool_)) for e in ink):
            raise ValidationError("TaskState.ink_erased: expected a sequence of bools")
        if ink and self.erased_fraction is None:
            raise ValidationError("TaskState.ink_erased: ink cells without an erased_fraction")
        if len(ink) > MAX_INK_CELLS:
            raise ValidationError(f"TaskState.ink_erased: at most {MAX_INK_CELLS} cells, got {len(ink)}")
        object.__setattr__(self, "ink_erased", tuple(bool(e) for e in ink))
        if self.insertion_depth is not None:
            _number(self, "insertion_depth", self.insertion_depth, low=0.0)
        elif self.inserted:
            raise ValidationError("TaskState.inserted: set without an insertion_depth (no plug)")

    @classmethod
    def from_task_state(cls, stamp: float, task: str, success: bool, state: Mapping[str, Any]) -> TaskState:
        """From a backend's `task_state()` mapping (``erased_fraction``, ``ink_erased``,
        ``plug_inserted``, ``insertion_depth``; other keys ignored)."""
        erased = state.get("erased_fraction")
        has_plug = "insertion_depth" in state or "plug_inserted" in state
        return cls(
            stamp,
            task,
            bool(success),
            None if erased is None else float(erased),
            tuple(bool(e) for e in state.get("ink_erased", ())),
            float(state.get("insertion_depth", 0.0)) if has_plug else None,
            bool(state.get("plug_inserted", False)),
        )

    def as_task_state(self) -> dict[str, Any]:
        """The `Robot.task_state()` keys this message carries (what `MonitorView.log_task` draws)."""
        out: dict[str, Any] = {"task": self.task, "success": self.success}
        if self.erased_fraction is not None:
            out["erased_fraction"] = self.erased_fraction
            out["ink_erased"] = self.ink_erased
        if self.insertion_depth is not None:
            out["insertion_depth"] = self.insertion_depth
            out["plug_inserted"] = self.inserted
        return out
