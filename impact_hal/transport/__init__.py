"""Zenoh transport: key expressions, the versioned wire codec, sessions, the node runtime and
the target watchdog (docs/wire.md documents the wire format for clients in any language).

Importing this package imports no zenoh: `session` and `node` import it when used.
"""

from __future__ import annotations

from typing import Any

from impact_hal.transport import keys
from impact_hal.transport.codec import Header, TypeId, decode, decode_with_header, encode
from impact_hal.transport.errors import DecodeError, TransportError
from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    ControllerDiagnostics,
    EpisodeEvent,
    EpisodeKind,
    Fault,
    Health,
    RobotObservation,
    Status,
    TaskState,
)
from impact_hal.transport.watchdog import Watchdog

__all__ = [
    "CommandClaim",
    "CommandKind",
    "ControllerDiagnostics",
    "DecodeError",
    "EpisodeEvent",
    "EpisodeKind",
    "Fault",
    "Header",
    "Health",
    "Latest",
    "Node",
    "RobotObservation",
    "Status",
    "TaskState",
    "TransportConfig",
    "TransportError",
    "TypeId",
    "Watchdog",
    "decode",
    "decode_with_header",
    "encode",
    "keys",
    "open_session",
]

_LAZY = {
    "Node": "impact_hal.transport.node",
    "Latest": "impact_hal.transport.node",
    "TransportConfig": "impact_hal.transport.session",
    "open_session": "impact_hal.transport.session",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'impact_hal.transport' has no attribute {name!r}")
