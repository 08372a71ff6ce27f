"""`VRStreamTeleop`: a headset app streams its controller pose and buttons over a WebSocket.

Each text message is one JSON object (schema in docs/teleop.md)::

    {"stamp": 12.345, "position": [x, y, z], "orientation": [x, y, z, w],
     "clutch": true, "trigger": 0.3, "retain": false, "discard": false}

optionally with ``"v": 1`` (the schema version). The pose is the controller's in the
headset's tracking frame (metres, unit quaternion scalar-last); the `ClutchConfig` maps that
frame to the robot's. Validation is strict: a message with a missing or unknown key, a
wrong type (a bool is not a number), a non-finite number, a quaternion off unit norm by more
than 1e-3, a trigger outside [0, 1], or a binary frame is dropped and counted
(`stats.dropped`, reason in `stats.last_error`); the last valid sample stays current.

The server runs in a background thread and keeps only the latest sample, so `read()` never
blocks. Retain/discard presses are latched until read, so a press that lasts a single
message is never lost between polls. Safety: when the sender disconnects, or its latest
sample is older than `max_age` seconds (receive time), `read()` reports the clutch released.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from impact_hal.errors import DeviceNotFoundError, ValidationError
from impact_hal.interfaces import TeleopDevice
from impact_hal.types import Pose, TeleopSample

__all__ = ["MESSAGE_KEYS", "SCHEMA_VERSION", "VRStreamStats", "VRStreamTeleop", "parse_vr_message"]

SCHEMA_VERSION = 1
MESSAGE_KEYS = frozenset({"stamp", "position", "orientation", "clutch", "trigger", "retain", "discard"})
OPTIONAL_KEYS = frozenset({"v"})
MAX_MESSAGE_BYTES = 4096
QUAT_TOLERANCE = 1e-3


def _reject_constant(name: str) -> Any:
    raise ValidationError(f"non-finite number {name} is not allowed")


def _number(msg: Mapping[str, Any], key: str) -> float:
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValidationError(f"{key!r} must be a finite number, got {v!r}")
    return float(v)


def _numbers(msg: Mapping[str, Any], key: str, n: int) -> np.ndarray:
    v = msg[key]
    if not isinstance(v, list) or len(v) != n:
        raise ValidationError(f"{key!r} must be a list of {n} numbers, got {v!r}")
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v):
        raise ValidationError(f"{key!r} must hold {n} finite numbers, got {v!r}")
    return np.array(v, dtype=np.float64)


def _flag(msg: Mapping[str, Any], key: str) -> bool:
    v = msg[key]
    if not isinstance(v, bool):
        raise ValidationError(f"{key!r} must be true or false, got {v!r}")
    return v


def parse_vr_message(text: str | bytes) -> TeleopSample:
    """Validate one stream message (see the module doc) into a `TeleopSample`; raises
    `ValidationError` saying what is wrong."""
    if not isinstance(text, str):
        raise ValidationError("binary frames are not accepted: send the JSON message as text")
    try:
        msg = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValidationError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ValidationError(f"message must be a JSON object, got {type(msg).__name__}")
    keys = set(msg)
    missing, unknown = MESSAGE_KEYS - keys, keys - MESSAGE_KEYS - OPTIONAL_KEYS
    if missing or unknown:
        raise ValidationError(f"missing keys {sorted(missing)}, unknown keys {sorted(unknown)}")
    if "v" in msg and (isinstance(msg["v"], bool) or msg["v"] != SCHEMA_VERSION):
        raise ValidationError(f"unsupported schema version {msg['v']!r}; this server speaks v{SCHEMA_VERSION}")
    q = _numbers(msg, "orientation", 4)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUAT_TOLERANCE:
        raise ValidationError(f"'orientation' must be a unit quaternion (x, y, z, w), got norm {norm:.6f}")
    trigger = _number(msg, "trigger")
    if not 0.0 <= trigger <= 1.0:
        raise ValidationError(f"'trigger' must be in [0, 1], got {trigger}")
    return TeleopSample(
        pose=Pose(_numbers(msg, "position", 3), q / norm),
        clutch=_flag(msg, "clutch"),
        trigger=trigger,
        stamp=_number(msg, "stamp"),
        retain=_flag(msg, "retain"),
        discard=_flag(msg, "discard"),
    )


@dataclass(frozen=True)
class VRStreamStats:
    """Counters since connect: messages received, accepted, dropped; connected clients."""

    received: int = 0
    accepted: int = 0
    dropped: int = 0
    clients: int = 0
    last_error: str = ""


class VRStreamTeleop(TeleopDevice):
    """A WebSocket server that keeps the headset's latest valid sample (see the module doc).

    Args:
        host: interface to listen on (``0.0.0.0`` to accept a headset on the LAN).
        port: TCP port; 0 picks a free one (see `port` after connecting).
        max_age: seconds after which a silent stream reads as clutch released (None: never).
        clock: monotonic clock for receive times (injectable for tests).
    """

    backend = "vr_stream"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        max_age: float | None = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        self.host = host
        self._port = int(port)
        self.max_age = max_age
        self._clock = clock
        self._lock = threading.Lock()
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._reset()

    def _reset(self) -> None:
        self._latest: TeleopSample | None = None
        self._received_at = 0.0
        self._latched_retain = False
        self._latched_discard = False
        self._stats = VRStreamStats()

    @property
    def port(self) -> int:
        """The port it listens on (the real one once connected, if 0 was asked for)."""
        return self._port

    @property
    def stats(self) -> VRStreamStats:
        with self._lock:
            return self._stats

    # ---------------------------------------------------------------- lifecycle

    def _connect(self) -> None:
        try:
            from websockets.sync.server import serve
        except ImportError:
            raise DeviceNotFoundError("the VR stream needs the websockets package: pip install websockets") from None
        self._reset()
        try:
            sock = socket.create_server((self.host, self._port), reuse_port=False)
        except OSError as exc:
            raise DeviceNotFoundError(f"VR stream: cannot listen on {self.host}:{self._port}: {exc}") from None
        self._port = int(sock.getsockname()[1])
        self._server = serve(self._handle, sock=sock, max_size=MAX_MESSAGE_BYTES, compression=None)
        self._thread = threading.Thread(target=self._server.serve_forever, name="vr-stream", daemon=True)
        self._thread.start()

    def _disconnect(self) -> None:
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is not None:
            server.shutdown()
        if thread is not None:
            thread.join(timeout=5.0)

    # ---------------------------------------------------------------- server side

    def _handle(self, connection: Any) -> None:
        self._count(clients=+1)
        try:
            for message in connection:
                self.ingest(message)
        except Exception as exc:  # a broken client must not kill the server thread
            with self._lock:
                self._stats = replace(self._stats, last_error=f"connection error: {exc}")
        finally:
            with self._lock:
                self._stats = replace(self._stats, clients=self._stats.clients - 1)
                if self._latest is not None:  # the sender is gone: never keep following it
                    self._latest = replace(self._latest, clutch=False)

    def _count(self, **delta: int) -> None:
        with self._lock:
            s = self._stats
            self._stats = replace(s, **{k: getattr(s, k) + v for k, v in delta.items()})

    def ingest(self, message: str | bytes) -> bool:
        """Validate and keep one message (what the server thread calls); True if accepted."""
        try:
            sample = parse_vr_message(message)
        except ValidationError as exc:
            with self._lock:
                s = self._stats
                self._stats = replace(s, received=s.received + 1, dropped=s.dropped + 1, last_error=str(exc))
            return False
        now = self._clock()
        with self._lock:
            s = self._stats
            self._stats = replace(s, received=s.received + 1, accepted=s.accepted + 1)
            self._latest, self._received_at = sample, now
            self._latched_retain |= sample.retain
            self._latched_discard |= sample.discard
        return True

    # ---------------------------------------------------------------- device side

    def _read(self) -> TeleopSample | None:
        with self._lock:
            sample = self._latest
            if sample is None:
                return None
            # a press shorter than a poll is latched until read; a held button reads held on every
            # read (clearing the latch alone would read it released, then pressed again)
            retain = self._latched_retain or sample.retain
            discard = self._latched_discard or sample.discard
            self._latched_retain = self._latched_discard = False
            stale = self.max_age is not None and self._clock() - self._received_at > self.max_age
        clutch = sample.clutch and not stale
        if retain == sample.retain and discard == sample.discard and clutch == sample.clutch:
            return sample
        return replace(sample, clutch=clutch, retain=retain, discard=discard)
