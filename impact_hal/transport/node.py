"""Node runtime: the base class of every ``python -m impact_hal.nodes.<x>`` process.

A `Node` owns one Zenoh session and gives it a typed API: `publisher(key, Type)` encodes with
the wire codec and per-publisher sequence numbers; `subscribe(key, Type, callback)` decodes
and validates, and DROPS and COUNTS malformed, wrong-version or wrong-type messages per key
(the node keeps running; a callback that raises is counted too). The node holds a liveliness
token ``impact/<robot>/alive/<name>``, publishes `Health` on ``impact/<robot>/health`` at
~2 Hz, and `run()` returns 0 after SIGINT or SIGTERM, with everything undeclared and the
session closed.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import random
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from impact_hal.transport import keys
from impact_hal.transport.codec import Header, decode_with_header, encode, read_header, type_id_of
from impact_hal.transport.errors import DecodeError, TransportError
from impact_hal.transport.keys import QoS, channel_for, validate_name
from impact_hal.transport.messages import Health, Status
from impact_hal.transport.session import TransportConfig, open_session
from impact_hal.transport.watchdog import Watchdog

if TYPE_CHECKING:
    import zenoh

__all__ = ["KeyStats", "Latest", "Node", "TypedPublisher", "TypedSubscriber"]

log = logging.getLogger(__name__)
T = TypeVar("T")
_MAX_SOURCES = 64  # publishers tracked per key for loss counting


SEQ_WINDOW = 1 << 16  # the plausible jump of a publisher's seq; beyond it (either way): a resync
RESYNC_AFTER = 4  # consecutive messages behind the last seq: the publisher restarted its count
_U32 = 0xFFFFFFFF


class KeyStats:
    """Counters of one key: sent, received, accepted, dropped by reason, and per publisher
    (header ``source``) the sequence accounting: messages lost (gaps), reordered (late or
    duplicate) and resyncs.

    Sequence numbers are u32 and wrap (modular arithmetic). A jump of more than `SEQ_WINDOW`
    ahead of or behind the last seq, forged or a restarted publisher, is not counted as lost:
    it is a **resync** (the count restarts from it). `RESYNC_AFTER` messages in a row behind
    the last seq (a forged seq within the window, then the genuine stream) resync too, so one
    bad value costs a bounded count, never every later message."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.sent = 0
        self.received = 0
        self.accepted = 0
        self.dropped: dict[str, int] = {}
        self.lost = 0
        self.reordered = 0
        self.resyncs = 0
        self.callback_errors = 0
        self._last_seq: dict[int, int] = {}
        self._behind: dict[int, int] = {}  # consecutive messages behind the last seq, per source

    def drop(self, reason: str) -> int:
        with self._lock:
            self.received += 1
            n = self.dropped.get(reason, 0) + 1
            self.dropped[reason] = n
            return n

    def accept(self, source: int, seq: int) -> None:
        with self._lock:
            self.received += 1
            self.accepted += 1
            seq &= _U32
            last = self._last_seq.get(source)
            if last is not None:
                delta = (seq - last) & _U32
                if 0 < delta <= SEQ_WINDOW:  # ahead (across a wrap too): the gap was lost
                    self.lost += delta - 1
                    self._behind.pop(source, None)
                elif delta == 0 or delta >= (1 << 32) - SEQ_WINDOW:  # a duplicate, or late within the window
                    self.reordered += 1
                    n = self._behind.get(source, 0) + 1
                    if n < RESYNC_AFTER:
                        self._behind[source] = n
                        return
                    self.resyncs += 1  # the stream continues behind: the last seq was the outlier
                    self._behind.pop(source, None)
                else:  # implausible jump: forged, or a publisher that restarted
                    self.resyncs += 1
                    self._behind.pop(source, None)
            elif len(self._last_seq) >= _MAX_SOURCES:
                evicted = next(iter(self._last_seq))
                self._last_seq.pop(evicted)
                self._behind.pop(evicted, None)
            self._last_seq[source] = seq

    def callback_error(self) -> None:
        with self._lock:
            self.callback_errors += 1

    def count_sent(self) -> None:
        with self._lock:
            self.sent += 1

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    @property
    def sources(self) -> int:
        return len(self._last_seq)

    def snapshot(self) -> dict[str, int]:
        """Non-zero counters as ``{"rx": .., "ok": .., "dropped": .., "dropped.version": ..}``."""
        with self._lock:
            out = {
                "tx": self.sent,
                "rx": self.received,
                "ok": self.accepted,
                "dropped": sum(self.dropped.values()),
                "lost": self.lost,
                "reordered": self.reordered,
                "resyncs": self.resyncs,
                "callback_errors": self.callback_errors,
            }
            out |= {f"dropped.{k}": v for k, v in self.dropped.items()}
        return {k: v for k, v in out.items() if v}


class Latest(Generic[T]):
    """The newest accepted message of a key, its header and monotonic arrival time.

    Written by the subscriber thread, read by a control loop: one tuple assignment, so a reader
    always sees a consistent (message, header, arrival) triple without locking.
    """

    def __init__(self, watchdog: Watchdog | None = None) -> None:
        self.watchdog = watchdog
        self._slot: tuple[T, Header, float] | None = None
        self._counter = itertools.count(1)
        self.count = 0  # messages accepted so far

    def _set(self, msg: T, header: Header) -> None:
        now = time.monotonic()
        self._slot = (msg, header, now)
        self.count = next(self._counter)  # atomic even if Zenoh calls back from several threads
        if self.watchdog is not None:
            self.watchdog.feed(now)

    def get(self) -> T | None:
        slot = self._slot
        return None if slot is None else slot[0]

    def get_with_header(self) -> tuple[T, Header, float] | None:
        """(message, header, arrival time) or None before the first message."""
        return self._slot

    def age(self) -> float:
        slot = self._slot
        return float("inf") if slot is None else time.monotonic() - slot[2]


class TypedPublisher(Generic[T]):
    """Publishes messages of one type on one key, with a random source id and a sequence number."""

    def __init__(
        self, publisher: zenoh.Publisher, key: str, message_type: type[T], stats: KeyStats, source: int | None = None
    ) -> None:
        self._pub = publisher
        self.key = key
        self.message_type = message_type
        self.source = random.getrandbits(32) | 1 if source is None else int(source) & _U32
        self._seq = itertools.count()
        self._stats = stats

    def put(self, msg: T) -> int:
        """Encode and send `msg`; returns its sequence number."""
        if type(msg) is not self.message_type:
            raise TypeError(f"publisher on {self.key} sends {self.message_type.__name__}, got {type(msg).__name__}")
        seq = next(self._seq) & 0xFFFFFFFF
        data = encode(msg, seq=seq, source=self.source, sent_ns=time.monotonic_ns())  # type: ignore[arg-type]
        self._pub.put(data)
        self._stats.count_sent()
        return seq

    def matched(self) -> bool:
        """True if at least one subscriber currently matches this key."""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # pragma: no cover - older zenoh without matching status
            return True

    def undeclare(self) -> None:
        self._pub.undeclare()


class TypedSubscriber(Generic[T]):
    """A subscription that decodes, validates and counts; see `Node.subscribe`."""

    def __init__(
        self,
        key: str,
        message_type: type[T],
        callback: Callable[..., Any],
        stats: KeyStats,
        with_header: bool,
        headers_only: bool = False,
    ) -> None:
        self.key = key
        self.message_type = message_type
        self.stats = stats
        self._callback = callback
        self._with_header = with_header
        self._headers_only = headers_only
        self._type_id = int(type_id_of(message_type))
        self._sub: zenoh.Subscriber[Any] | None = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback (runs on a Zenoh thread): decode, count, dispatch. Never raises."""
        try:
            data = sample.payload.to_bytes()
            if self._headers_only:
                header = read_header(data)
                if header.type_id != self._type_id:
                    raise DecodeError("type", f"expected {self.message_type.__name__}, got type id {header.type_id}")
                msg: Any = str(sample.key_expr)
            else:
                header, msg = decode_with_header(data, self.message_type)
        except DecodeError as exc:
            n = self.stats.drop(exc.reason)
            if n == 1 or n % 1000 == 0:
                log.warning("%s: dropped %d message(s) (%s): %s", self.key, n, exc.reason, exc.detail)
            return
        except Exception as exc:  # pragma: no cover - the codec only raises DecodeError
            self.stats.drop("invalid")
            log.error("%s: unexpected decode failure: %r", self.key, exc)
            return
        self.stats.accept(header.source, header.seq)
        try:
            if self._with_header:
                self._callback(msg, header)
            else:
                self._callback(msg)
        except Exception:
            self.stats.callback_error()
            if self.stats.callback_errors in (1, 10, 100) or self.stats.callback_errors % 1000 == 0:
                log.exception("%s: subscriber callback raised (%d so far)", self.key, self.stats.callback_errors)

    def undeclare(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def _zenoh_qos(qos: QoS) -> dict[str, Any]:
    import zenoh

    cc = zenoh.CongestionControl
    return {
        "congestion_control": cc.BLOCK if qos.congestion == "block" else cc.DROP,
        "priority": getattr(zenoh.Priority, qos.priority.upper()),
        "express": qos.express,
        "reliability": zenoh.Reliability.RELIABLE if qos.reliable else zenoh.Reliability.BEST_EFFORT,
    }


class Node:
    """Base class of a graph node: one session, typed pub/sub, liveliness, health, clean shutdown.

    Subclasses declare their publishers and subscribers in ``__init__`` (after calling
    ``super().__init__``), then either set `period` and override `tick()` (called every
    `period` seconds by `run()`), or override `spin()` with their own loop that returns once
    `stopping` is true. ``sys.exit(MyNode(...).run())`` is the whole ``__main__``.
    """

    period: float | None = None  # seconds between `tick()` calls in `run()`; None: no tick

    def __init__(
        self,
        name: str,
        robot: str = "panda",
        *,
        transport: TransportConfig | None = None,
        session: zenoh.Session | None = None,
        health_period: float | None = 0.5,
        handle_signals: bool = False,
    ) -> None:
        self.name = validate_name(name, "node name")
        self.robot = validate_name(robot, "robot name")
        self._stop = threading.Event()
        # A `python -m` node passes handle_signals=True so that a SIGTERM that arrives while it
        # is still starting (session, backend) also ends in a clean exit; otherwise `run()`
        # installs the handlers. Either way they are restored on close.
        self._previous_handlers: dict[int, Any] = self._install_signal_handlers() if handle_signals else {}
        self._prefix = f"{keys.PREFIX}/{self.robot}/"
        self._lock = threading.Lock()
        self._closed = False
        self._stats: dict[str, KeyStats] = {}
        self._publishers: list[TypedPublisher[Any]] = []
        self._subscribers: list[TypedSubscriber[Any]] = []
        self._status = Status.OK
        self._detail = ""
        self._last_problems = 0
        self._t0 = time.monotonic()
        self.overruns = 0
        self._owns_session = False
        self._token: zenoh.LivelinessToken | None = None
        self._health_thread: threading.Thread | None = None
        try:
            self.session = session if session is not None else open_session(transport)
        except BaseException:
            self._restore_signal_handlers()
            raise
        self._owns_session = session is None
        try:
            self._token = self.session.liveliness().declare_token(keys.alive(self.robot, self.name))
            self._health_pub = self.publisher(keys.health(self.robot), Health) if health_period else None
        except Exception:
            self.close()
            raise
        if health_period:
            self._health_period = float(health_period)
            self._health_thread = threading.Thread(target=self._health_loop, name=f"{name}-health", daemon=True)
            self._health_thread.start()

    # ------------------------------------------------------------------ declarations

    def stats(self, key: str) -> KeyStats:
        """The counters of `key` (created on first use)."""
        with self._lock:
            st = self._stats.get(key)
            if st is None:
                st = self._stats[key] = KeyStats()
            return st

    def publisher(
        self, key: str, message_type: type[T], *, qos: QoS | None = None, source: int | None = None
    ) -> TypedPublisher[T]:
        """Declare a typed publisher; QoS defaults to the channel's (`keys.CHANNELS`). `source`:
        the header source id to send with (default: a new random one); a client's command claims
        use the source of its targets, since the controller names its commander by source."""
        type_id_of(message_type)  # rejects non-wire types early
        if qos is None:
            ch = channel_for(key)
            qos = ch.qos if ch is not None else QoS()
        try:
            pub = self.session.declare_publisher(key, **_zenoh_qos(qos))
        except Exception as exc:
            raise TransportError(f"cannot declare a publisher on {key!r}: {exc}") from exc
        typed = TypedPublisher(pub, key, message_type, self.stats(key), source)
        with self._lock:
            self._publishers.append(typed)
        return typed

    def subscribe(
        self,
        key: str,
        message_type: type[T],
        callback: Callable[..., Any],
        *,
        with_header: bool = False,
    ) -> TypedSubscriber[T]:
        """Call ``callback(msg)`` (or ``callback(msg, header)``) for every valid `message_type`
        on `key`; anything else is dropped and counted under ``stats(key)``. The callback runs
        on a Zenoh thread: keep it short (store, enqueue) and thread-safe."""
        return self._declare(TypedSubscriber(key, message_type, callback, self.stats(key), with_header))

    def subscribe_headers(self, key: str, message_type: type[Any], callback: Callable[[str, Header], Any]) -> None:
        """Call ``callback(key, header)`` for every `message_type` message on `key` (a wildcard
        allowed), reading and checking only its header: to follow a stream's stamps (a camera's
        frames) without decoding the payload. Counted under ``stats(key)`` as `subscribe` does."""
        self._declare(TypedSubscriber(key, message_type, callback, self.stats(key), True, headers_only=True))

    def _declare(self, typed: TypedSubscriber[T]) -> TypedSubscriber[T]:
        """Declare `typed`'s Zenoh subscriber (its constructor checked the message type)."""
        try:
            typed._sub = self.session.declare_subscriber(typed.key, typed.on_sample)
        except Exception as exc:
            raise TransportError(f"cannot declare a subscriber on {typed.key!r}: {exc}") from exc
        with self._lock:
            self._subscribers.append(typed)
        return typed

    def latest(self, key: str, message_type: type[T], *, watchdog: Watchdog | None = None) -> Latest[T]:
        """Subscribe and keep only the newest message (feeding `watchdog` on each one)."""
        holder: Latest[T] = Latest(watchdog)
        self.subscribe(key, message_type, holder._set, with_header=True)
        return holder

    # ------------------------------------------------------------------ health

    def set_status(self, status: Status, detail: str = "") -> None:
        """Set the status reported in `Health` (e.g. DEGRADED while inputs are stale)."""
        self._status = Status(status)
        self._detail = detail

    def key_stats(self) -> dict[str, KeyStats]:
        """The counters of every key this node declared, zeros included, by full key (a copy)."""
        with self._lock:
            return dict(self._stats)

    def counters(self) -> dict[str, int]:
        """All counters, named ``<key relative to impact/<robot>/>.<counter>``."""
        with self._lock:
            items = list(self._stats.items())
        out: dict[str, int] = {}
        for key, st in items:
            rel = key[len(self._prefix) :] if key.startswith(self._prefix) else key
            rel = rel.encode("utf-8")[-200:].decode("utf-8", errors="ignore")  # names are <= 255 bytes on the wire
            out |= {f"{rel}.{k}": v for k, v in st.snapshot().items()}
        if self.overruns:
            out["loop.overruns"] = self.overruns
        return out

    def health_status(self) -> tuple[Status, str]:
        """Status and detail for the next report. Default: the `set_status` value, or DEGRADED
        while messages are being dropped or callbacks fail (since the previous report)."""
        with self._lock:
            stats = list(self._stats.items())
        problems = sum(st.dropped_total + st.callback_errors for _, st in stats)
        new, self._last_problems = problems - self._last_problems, problems
        if self._status == Status.OK and new > 0:
            bad = [k for k, st in stats if st.dropped_total or st.callback_errors]
            return Status.DEGRADED, f"{new} message(s) dropped or failed since last report on {bad}"
        return self._status, self._detail

    def health(self) -> Health:
        status, detail = self.health_status()
        detail = detail.encode("utf-8")[:4096].decode("utf-8", errors="ignore")
        return Health(self.name, status, self.uptime, time.time(), self.counters(), detail)

    @property
    def uptime(self) -> float:
        return time.monotonic() - self._t0

    def _health_loop(self) -> None:
        while not self._stop.wait(self._health_period):
            try:
                if self._health_pub is not None and not self._closed:
                    self._health_pub.put(self.health())
            except Exception:  # never let health reporting kill the node
                log.exception("%s: health publication failed", self.name)

    # ------------------------------------------------------------------ lifecycle

    @property
    def stopping(self) -> bool:
        """True once `stop()` was called or a SIGINT / SIGTERM arrived."""
        return self._stop.is_set()

    def stop(self) -> None:
        """Ask `run()` to return (thread-safe, signal-safe)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until stopped or `timeout`; True if stopping."""
        return self._stop.wait(timeout)

    def tick(self) -> None:
        """Periodic work, called every `period` seconds by the default `spin()`."""

    def on_start(self) -> None:
        """Called by `run()` before the loop."""

    def on_stop(self) -> None:
        """Called by `run()` after the loop, before everything is undeclared."""

    def spin(self) -> None:
        """The default loop: `tick()` every `period` s (deadline-paced), or just wait."""
        period = self.period
        if period is None:
            self._stop.wait()
            return
        deadline = time.monotonic()
        while not self._stop.is_set():
            self.tick()
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0.0:
                self._stop.wait(delay)
            elif delay < -period:
                self.overruns += 1
                deadline = time.monotonic()

    def run(self) -> int:
        """Run until SIGINT / SIGTERM / `stop()`; close everything; return the exit code (0 if clean)."""
        if not self._previous_handlers:
            self._previous_handlers = self._install_signal_handlers()
        code = 0
        try:
            self.on_start()
            self.spin()
        except Exception:
            log.exception("%s: node loop failed", self.name)
            self._status = Status.FAULT
            code = 1
        finally:
            try:
                self.on_stop()
            except Exception:
                log.exception("%s: on_stop failed", self.name)
                code = code or 1
            self.close()
        return code

    def _install_signal_handlers(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum: int, frame: FrameType | None) -> None:
            if self._stop.is_set():  # second signal: the user insists
                log.warning("%s: second %s, exiting now", self.name, signal.Signals(signum).name)
                raise SystemExit(128 + signum)
            log.info("%s: %s received, shutting down", self.name, signal.Signals(signum).name)
            self._stop.set()

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
        return previous

    def close(self) -> None:
        """Undeclare subscribers, publishers and the liveliness token; close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        thread = getattr(self, "_health_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        with self._lock:
            subs, pubs = list(self._subscribers), list(self._publishers)
            self._subscribers.clear()
            self._publishers.clear()
        for entity in [*subs, *pubs]:
            with contextlib.suppress(Exception):
                entity.undeclare()
        token = getattr(self, "_token", None)
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()
            self._token = None
        if getattr(self, "_owns_session", False):
            with contextlib.suppress(Exception):
                self.session.close()
        self._restore_signal_handlers()

    def _restore_signal_handlers(self) -> None:
        previous, self._previous_handlers = self._previous_handlers, {}
        if previous and threading.current_thread() is threading.main_thread():
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
