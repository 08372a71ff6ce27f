"""Zenoh key expressions of one robot's graph, and the default QoS of each channel.

Every key lives under ``impact/<robot>/``. Names (robot, camera, node) are validated so a
key can never contain a wildcard (``*``), a separator (``/``) or Zenoh's reserved ``$ # ?``.
QoS is given as plain strings here (no zenoh import); `impact_hal.transport.node` maps them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from impact_hal.errors import ValidationError

__all__ = [
    "CHANNELS",
    "PREFIX",
    "Channel",
    "QoS",
    "alive",
    "alive_all",
    "camera",
    "cameras_all",
    "channel_for",
    "command",
    "diagnostics",
    "episode",
    "health",
    "robot_all",
    "state",
    "target",
    "task",
    "teleop",
    "validate_name",
]

PREFIX = "impact"
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def validate_name(name: object, what: str = "name") -> str:
    """Return `name` if it is a valid single key chunk: 1-64 chars of ``[A-Za-z0-9_.-]``,
    not starting with ``.`` or ``-``. Rejects wildcards, slashes and Zenoh's reserved characters."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValidationError(
            f"{what} {name!r} is not a valid key chunk: use 1-64 letters, digits, '_', '.', '-' "
            "(no '/', '*', '$', '#', '?', spaces; must not start with '.' or '-')"
        )
    return name


def _key(robot: str, *chunks: str) -> str:
    return "/".join((PREFIX, validate_name(robot, "robot name"), *chunks))


def state(robot: str) -> str:
    """`RobotObservation` (ArmState + F_ext Wrench + GripperState), at the controller's state
    rate (250 Hz of backend time by default, up to every 1 kHz tick)."""
    return _key(robot, "state")


def target(robot: str) -> str:
    """`ImpedanceTarget` from teleop or policy (50-72 Hz); the controller tracks the newest."""
    return _key(robot, "target")


def command(robot: str) -> str:
    """`CommandClaim`: a client claims or releases command of the robot (one commander at a time)."""
    return _key(robot, "command")


def camera(robot: str, name: str) -> str:
    """`CameraFrame` of camera `name` (e.g. ``wrist``, ``back``), ~30 fps."""
    return _key(robot, "camera", validate_name(name, "camera name"))


def snapshot(robot: str) -> str:
    """`SceneSnapshot`: the simulated scene at each camera instant, for camera nodes to render."""
    return _key(robot, "snapshot")


def cameras_all(robot: str) -> str:
    """Wildcard over every camera of `robot` (for subscribers only)."""
    return _key(robot, "camera", "*")


def episode(robot: str) -> str:
    """`EpisodeEvent`: start / retain / discard of a demonstration or rollout."""
    return _key(robot, "episode")


def health(robot: str) -> str:
    """`Health` of every node of the graph (node name in the payload), ~2 Hz per node."""
    return _key(robot, "health")


def diagnostics(robot: str) -> str:
    """`ControllerDiagnostics`: K_c, k_st, F_c, pose error, target age, faults."""
    return _key(robot, "diagnostics")


def task(robot: str) -> str:
    """`TaskState`: the simulated scene's task progress and success (10 Hz of backend time)."""
    return _key(robot, "task")


def teleop(robot: str) -> str:
    """`TeleopSample` stream of a VR / SpaceMouse device, before clutch mapping."""
    return _key(robot, "teleop")


def alive(robot: str, node: str) -> str:
    """Liveliness token of node `node` (present while the node's session is up)."""
    return _key(robot, "alive", validate_name(node, "node name"))


def alive_all(robot: str) -> str:
    """Wildcard over every node's liveliness token (for liveliness subscribers and queries)."""
    return _key(robot, "alive", "*")


def robot_all(robot: str) -> str:
    """Every key of `robot` (monitoring / recording)."""
    return _key(robot, "**")


@dataclass(frozen=True, slots=True)
class QoS:
    """Publisher QoS. `congestion` is ``drop`` (never block the publisher) or ``block``
    (wait for queue space: nothing lost, but a slow link stalls the sender); `priority`
    names a Zenoh priority; `express` sends without batching (lower latency)."""

    congestion: str = "drop"
    priority: str = "data"
    express: bool = False
    reliable: bool = True

    def __post_init__(self) -> None:
        if self.congestion not in ("drop", "block"):
            raise ValidationError(f"QoS.congestion must be 'drop' or 'block', got {self.congestion!r}")
        valid = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")
        if self.priority not in valid:
            raise ValidationError(f"QoS.priority must be one of {list(valid)}, got {self.priority!r}")


@dataclass(frozen=True, slots=True)
class Channel:
    """A named channel: key suffix under ``impact/<robot>/``, its message type name, default QoS."""

    name: str
    message: str
    qos: QoS


# Why each QoS (docs/wire.md, "Channels"): the 1 kHz controller must never block on a slow
# subscriber, so state drops rather than blocks (on loopback nothing is dropped: bench/transport.py);
# targets are latest-wins (a lost one is superseded within 20 ms, and the watchdog covers gaps)
# but go first; episode events and command claims are rare and must arrive, so they block.
CHANNELS: dict[str, Channel] = {
    "state": Channel("state", "RobotObservation", QoS("drop", "data_high")),
    "target": Channel("target", "ImpedanceTarget", QoS("drop", "real_time", express=True)),
    "command": Channel("command", "CommandClaim", QoS("block", "interactive_high", express=True)),
    "camera": Channel("camera", "CameraFrame", QoS("drop", "data")),
    "episode": Channel("episode", "EpisodeEvent", QoS("block", "interactive_high", express=True)),
    "health": Channel("health", "Health", QoS("drop", "data_low")),
    "diagnostics": Channel("diagnostics", "ControllerDiagnostics", QoS("drop", "data")),
    "teleop": Channel("teleop", "TeleopSample", QoS("drop", "interactive_high", express=True)),
    "task": Channel("task", "TaskState", QoS("drop", "data_low")),
    "snapshot": Channel("snapshot", "SceneSnapshot", QoS("drop", "data_high", express=True)),
}


def channel_for(key: str) -> Channel | None:
    """The channel a concrete key belongs to (``impact/<robot>/<channel>[/...]``), or None."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        return None
    return CHANNELS.get(parts[2])
