"""Pieces the node processes share: config + transport from the command line, logging, the
`main()` of a node (`node_parser`, `run_node`), the run summary every node can write at exit
(`--summary FILE`, `node_summary`), a latest-wins target inbox and the latency split of its
targets (`TargetLatency`), a worker thread for publishing off the control thread, and the
process / thread settings of a latency-critical loop (`LoopTuning`).

Nothing here imports zenoh or a simulator; the node modules do, when they run.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import itertools
import json
import logging
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from impact_hal.config import ImpactConfig, load_config
from impact_hal.console import EXIT_BAD_INPUT
from impact_hal.errors import ConfigError, ImpactError
from impact_hal.transport import keys
from impact_hal.transport.codec import Header
from impact_hal.transport.messages import CommandClaim, CommandKind, ControllerDiagnostics, Fault
from impact_hal.transport.session import TransportConfig, add_transport_arguments, transport_from_args
from impact_hal.types import ImpedanceTarget

if TYPE_CHECKING:
    from impact_hal.control.loop import TickTimer

__all__ = [
    "COMMANDER_TIMEOUT",
    "ENV_SUMMARY",
    "FOREIGN_WINDOW",
    "HOLD_FAULTS",
    "Arrival",
    "HoldWatch",
    "LoopTuning",
    "TargetInbox",
    "TargetLatency",
    "Worker",
    "add_band_argument",
    "add_common_arguments",
    "check_summary_path",
    "describe_hold",
    "load_node_config",
    "node_parser",
    "node_summary",
    "node_transport",
    "run_node",
    "set_priority",
    "setup_logging",
    "summary_paths",
    "write_summary",
]

log = logging.getLogger(__name__)


PRIORITIES = ("normal", "background")


def add_common_arguments(
    parser: argparse.ArgumentParser, *, name: str, config_required: bool = True, priority: str | None = "normal"
) -> None:
    """``--config``, ``--name``, ``--log-level``, ``--summary``, ``--priority`` and the transport
    flags of every node (`priority` None: the node chooses once it knows its work, `set_priority`)."""
    parser.add_argument("--config", required=config_required, help="TOML config (robot, backend, [transport], ...)")
    parser.add_argument("--name", default=name, help=f"node name (health and liveliness; default {name})")
    parser.add_argument("--log-level", default=os.environ.get("IMPACT_LOG_LEVEL", "INFO"), help="logging level")
    parser.add_argument(
        "--summary", type=Path, default=None, metavar="FILE", help="write the node's run summary (JSON) here at exit"
    )
    parser.add_argument(
        "--priority",
        choices=PRIORITIES,
        default=priority,
        help=f"CPU priority of the whole process (default: {priority or 'chosen by the node'}); background: it "
        "runs only on CPU time that the other nodes leave",
    )
    add_transport_arguments(parser)


def set_priority(priority: str, node: str = "") -> str:
    """Set this process's CPU priority (logged under `node`); returns what was applied.

    ``background`` is for work that must never delay the control loop (rendering): Linux's
    SCHED_IDLE (else the highest nice, 19) on this thread, which every thread started later
    inherits, so call it before the Zenoh session or a GL context exists. Lowering a priority
    needs no privilege. SCHED_IDLE ranks below the other tasks of the same autogroup only
    (Linux groups processes by session): `impact up` starts its nodes in its own session
    for that reason (`impact_hal.nodes.graph`)."""
    if priority not in PRIORITIES:
        raise ConfigError(f"--priority must be one of {list(PRIORITIES)}, got {priority!r}")
    if priority == "normal":
        return ""
    applied = "nice 19"
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        applied = "SCHED_IDLE"
    except (AttributeError, OSError):  # not Linux
        os.nice(19 - os.nice(0))
    log.info("%s: priority %s (%s)", node or "this process", priority, applied)
    return applied


def add_band_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """``--band LOW HIGH``: the force band (N) of the paper's below / within / above gauge."""
    parser.add_argument("--band", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None, help=help)


def setup_logging(level: str, name: str) -> None:
    """One line per record on stderr, prefixed with the node name (graphs interleave nodes)."""
    logging.basicConfig(level=level.upper(), format=f"%(asctime)s {name} %(levelname)s %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's import-time notes (EGL rendering)


def load_node_config(path: str | Path | None) -> ImpactConfig:
    """The config file, or the built-in defaults (mock backend) without one."""
    return load_config(path) if path else ImpactConfig()


def node_transport(config: ImpactConfig, args: argparse.Namespace) -> TransportConfig:
    """Transport settings: defaults, then the config's ``[transport]`` table, the environment, the flags."""
    base = TransportConfig.from_mapping(config.transport) if config.transport else TransportConfig()
    return transport_from_args(args, base)


class RunnableNode(Protocol):
    """What a node's `main` runs: a node that blocks until it stops and returns its exit code."""

    def run(self) -> int: ...


NodeBuilder = Callable[[argparse.Namespace, ImpactConfig], RunnableNode]


def node_parser(
    node: str, doc: str | None, *, config_required: bool = False, priority: str | None = "normal"
) -> argparse.ArgumentParser:
    """The parser of ``python -m impact_hal.nodes.<node>``: the first paragraph of the module
    docstring `doc` as description, and the options every node has (`add_common_arguments`)."""
    parser = argparse.ArgumentParser(
        prog=f"python -m impact_hal.nodes.{node}", description=(doc or "").split("\n\n")[0]
    )
    add_common_arguments(parser, name=node, config_required=config_required, priority=priority)
    return parser


def run_node(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    build: NodeBuilder,
    *,
    bad_input: tuple[type[Exception], ...] = (ImpactError,),
    after: Callable[[argparse.Namespace, int], None] | None = None,
) -> int:
    """A node's `main`: parse `argv`, set up logging under the node's name, load the config and
    `build` the node from the options and the config; bad input there (`bad_input`, or a summary
    path that cannot be written) is one error line and exit code 2. Then run the node (its signal
    handling, session and loop are its own), write its run summary (`node_summary`) to
    ``--summary FILE`` and to ``$IMPACT_SUMMARY_FILE`` (what `impact up --summary-json` sets)
    if given, and return its exit code, after `after` (a closing note) if given."""
    args = parser.parse_args(argv)
    setup_logging(args.log_level, args.name)
    try:
        paths = summary_paths(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_BAD_INPUT
    if args.priority is not None:  # before build: the threads it starts inherit it
        set_priority(args.priority, args.name)
    try:
        node = build(args, load_node_config(args.config))
    except bad_input as exc:
        log.error("%s", exc)
        _write_all(paths, {"node": args.name, "exit": EXIT_BAD_INPUT, "error": str(exc)})
        return EXIT_BAD_INPUT
    code: int | None = None
    try:
        code = node.run()
    except BaseException as exc:  # a second Ctrl-C (SystemExit), a bug: still say what the run did
        _write_all(paths, {**node_summary(node, None), "error": f"{type(exc).__name__}: {exc}"})
        raise
    _write_all(paths, node_summary(node, code))
    if after is not None:
        after(args, code)
    return code


# ---------------------------------------------------------------------------- run summaries

ENV_SUMMARY = "IMPACT_SUMMARY_FILE"  # set by `impact up --summary-json`: where this node writes its summary


def check_summary_path(path: str | Path, what: str = "--summary") -> Path:
    """`path` as a file a summary can be written to (its folder is created): not a directory,
    in a folder that exists or can be made and that is writable. `ConfigError` otherwise, so
    a wrong path is refused before anything runs, not found out at exit."""
    p = Path(path).expanduser()
    if p.is_dir():
        raise ConfigError(f"{what} {p}: is a directory; give a file path such as {p / 'summary.json'}")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{what} {p}: cannot create its folder {p.parent} ({exc.strerror or exc})") from None
    if not os.access(p.parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(f"{what} {p}: not writable")
    return p


def summary_paths(args: argparse.Namespace) -> tuple[Path, ...]:
    """Where a node writes its summary: ``--summary`` and ``$IMPACT_SUMMARY_FILE``, each checked."""
    given: list[tuple[Path | str, str]] = []
    if getattr(args, "summary", None):
        given.append((args.summary, "--summary"))
    if os.environ.get(ENV_SUMMARY):
        given.append((os.environ[ENV_SUMMARY], f"${ENV_SUMMARY}"))
    out: list[Path] = []
    for path, what in given:
        p = check_summary_path(path, what)
        if p.resolve() not in {q.resolve() for q in out}:
            out.append(p)
    return tuple(out)


def _jsonable(value: Any) -> Any:
    """`value` with what JSON cannot hold replaced: NaN / inf -> null, numpy -> lists and
    numbers, tuples -> lists, anything else unknown -> its str."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return _jsonable(tolist())
    return str(value)


def write_summary(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write `data` as JSON to `path` atomically (a temporary file beside it, then a rename), so
    a reader never sees half a summary, even of a process killed while writing it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(_jsonable(data), indent=1) + "\n")
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_all(paths: Sequence[Path], data: Mapping[str, Any]) -> None:
    for path in paths:
        try:
            write_summary(path, data)
        except OSError as exc:
            log.error("cannot write the summary to %s: %s", path, exc)


def _key_counts(node: Any) -> dict[str, dict[str, int]]:
    """Per key the node declared (relative to ``impact/<robot>/``), its `KeyStats` counts, zeros
    included (`Node.counters` leaves zeros out: a subscriber that received nothing shows here)."""
    key_stats = getattr(node, "key_stats", None)
    if not callable(key_stats):
        return {}
    items = list(key_stats().items())
    out: dict[str, dict[str, int]] = {}
    for key, st in sorted(items):
        parts = key.split("/", 2)  # impact/<robot>/<rest>
        rel = parts[2] if len(parts) == 3 and parts[0] == keys.PREFIX else key
        out[rel] = {
            "sent": st.sent,
            "received": st.received,
            "accepted": st.accepted,
            "dropped": st.dropped_total,
            "lost": st.lost,
            "reordered": st.reordered,
            "resyncs": st.resyncs,
            "callback_errors": st.callback_errors,
        }
    return out


def node_summary(node: Any, code: int | None) -> dict[str, Any]:
    """The run summary of a node (docs/processes.md, "Run summaries"), JSON-ready.

    Common to every node: ``node``, ``exit`` (the code `run` returned; null if it raised),
    ``uptime_s``, ``state`` (the ``state`` stream as this node saw it: sent, received, and
    ``lost``, the states it missed by their sequence numbers; only where the node declared it),
    ``camera`` (frames sent, received, lost over all ``camera/*`` keys; only where it declared
    one), ``transport`` (every key's counts) and ``counters`` (its health counters). A node adds
    its own with a ``summary() -> dict`` method, called after it stopped; its entries win, one
    level deep (its ``camera`` dict adds to the common one). A summary that raises is reported
    as ``summary_error``, never as a failed exit."""
    out: dict[str, Any] = {"node": getattr(node, "name", None), "exit": code}
    uptime = getattr(node, "uptime", None)
    if isinstance(uptime, (int, float)):
        out["uptime_s"] = round(float(uptime), 3)
    per_key = _key_counts(node)
    state = per_key.get("state")
    if state is not None:
        out["state"] = {"sent": state["sent"], "received": state["accepted"], "lost": state["lost"]}
    cams = [c for k, c in per_key.items() if k.startswith("camera/")]
    if cams:
        out["camera"] = {
            "frames_sent": sum(c["sent"] for c in cams),
            "frames_received": sum(c["accepted"] for c in cams),
            "frames_lost": sum(c["lost"] for c in cams),
        }
    own = getattr(node, "summary", None)
    if callable(own):
        try:
            mine = own()
        except Exception as exc:
            log.exception("%s: its summary failed", out["node"])
            out["summary_error"] = f"{type(exc).__name__}: {exc}"
        else:
            for k, v in dict(mine).items():
                base = out.get(k)
                out[k] = {**base, **v} if isinstance(base, dict) and isinstance(v, Mapping) else v
    if per_key:
        out["transport"] = per_key
    counters = getattr(node, "counters", None)
    if "counters" not in out and callable(counters):
        try:
            out["counters"] = counters()
        except Exception as exc:  # pragma: no cover - counters are plain reads
            out["counters_error"] = f"{type(exc).__name__}: {exc}"
    return out


@dataclass(frozen=True, slots=True)
class Arrival:
    """One accepted target, its wire header, its CLOCK_MONOTONIC arrival time and a counter
    that identifies the arrival (a resent identical message is still a new arrival)."""

    target: ImpedanceTarget
    header: Header
    mono: float
    n: int


COMMANDER_TIMEOUT = 0.1  # s of silence after which the commander lapses (the node passes its target timeout)
FOREIGN_WINDOW = 0.5  # s: a target rejected from another source within this raises MULTIPLE_SOURCES


class TargetInbox:
    """Latest-wins holder of the target stream, written by Zenoh's thread, read by the control loop,
    that accepts targets from **one commander at a time** (docs/wire.md, "One commander").

    The commander is a publisher, named by its header ``source``: the first source whose target
    (or `CommandClaim` CLAIM) arrives while there is none, or after the commander has been
    silent (no target, no claim) for longer than `timeout` s (wall clock), or right after it
    released command. A claim while another commander is active is refused; targets from any
    other source are rejected: they never reach the slot the loop reads, and are counted
    (`foreign`), and `foreign_within` reports them for the MULTIPLE_SOURCES fault bit.

    An accepted target is one reference assignment, so the reader sees a consistent `Arrival`
    without a lock; `event` wakes a loop that waits for a target (lockstep).
    """

    def __init__(self, timeout: float = COMMANDER_TIMEOUT) -> None:
        if not timeout > 0.0:
            raise ValueError(f"commander timeout must be > 0 s, got {timeout}")
        self.timeout = float(timeout)
        self._slot: Arrival | None = None
        self._counter = itertools.count(1)
        self._lock = threading.Lock()  # the commander's identity: Zenoh may call back from several threads
        self.commander = 0  # source id of the commander (0: none)
        self.commander_name = ""  # as its last claim gave it ("" without a claim)
        self._commander_seen = -math.inf  # monotonic s of its last target or claim
        self._foreign_seen = -math.inf  # monotonic s of the last rejected target
        self.foreign = 0  # targets rejected: not from the commander
        self.handovers = 0  # commanders after the first
        self.claims = 0  # claims granted (including a commander's repeated claims)
        self.claims_refused = 0  # claims while another commander was active
        self.releases = 0
        self.event = threading.Event()

    def _take(self, source: int, now: float) -> bool:
        """Make `source` the commander if it is one, or if none is active (caller holds the lock)."""
        if source == self.commander:
            self._commander_seen = now
            return True
        if self.commander and now - self._commander_seen <= self.timeout:
            return False
        if self.commander or self._slot is not None:
            self.handovers += 1
            log.info("target inbox: source %08x takes command (previous %08x)", source, self.commander)
        self.commander = source
        self.commander_name = ""
        self._commander_seen = now
        return True

    def on_target(self, msg: ImpedanceTarget, header: Header) -> None:
        """Subscriber callback (a Zenoh thread): the commander's target is one reference swap;
        another source's is counted and dropped."""
        now = time.monotonic()
        with self._lock:
            ok = self._take(header.source, now)
            if not ok:
                self.foreign += 1
                self._foreign_seen = now
                if self.foreign in (1, 10, 100) or self.foreign % 1000 == 0:
                    log.warning(
                        "target inbox: rejected %d target(s) from source %08x: %08x%s commands",
                        self.foreign,
                        header.source,
                        self.commander,
                        f" ({self.commander_name})" if self.commander_name else "",
                    )
                return
        self._slot = Arrival(msg, header, now, next(self._counter))
        event = self.event
        if not event.is_set():  # set() takes the condition's lock; a reader clears it before waiting
            event.set()

    def on_command(self, msg: CommandClaim, header: Header) -> None:
        """Subscriber callback for `CommandClaim`: claim (granted unless another commander is
        active) or release (only the commander's own counts)."""
        now = time.monotonic()
        with self._lock:
            if msg.kind == CommandKind.RELEASE:
                if header.source == self.commander:
                    self.releases += 1
                    self.commander = 0
                    self.commander_name = ""
                    self._commander_seen = -math.inf
                    log.info("target inbox: source %08x (%s) released command", header.source, msg.node or "?")
                return
            if self._take(header.source, now):
                self.claims += 1
                self.commander_name = msg.node
            else:
                self.claims_refused += 1
                self._foreign_seen = now

    @property
    def latest(self) -> Arrival | None:
        return self._slot

    def commander_active(self, now: float | None = None) -> bool:
        """True while a commander holds command (heard from within `timeout`)."""
        t = time.monotonic() if now is None else now
        return bool(self.commander) and t - self._commander_seen <= self.timeout

    def foreign_within(self, window: float = FOREIGN_WINDOW, now: float | None = None) -> bool:
        """True if a target (or claim) from another source was rejected in the last `window` s."""
        t = time.monotonic() if now is None else now
        return t - self._foreign_seen <= window

    def counters(self) -> dict[str, int]:
        """``command.*`` counters for health."""
        return {
            "command.foreign_targets": self.foreign,
            "command.handovers": self.handovers,
            "command.claims": self.claims,
            "command.claims_refused": self.claims_refused,
            "command.releases": self.releases,
        }


class TargetLatency:
    """Where a target's time went on its way into a torque, per target, in the node that runs the
    loop (a target hook: call it right after the first tick that used the target returned):

    - ``publish_to_received``: header ``sent_ns`` (the sender's CLOCK_MONOTONIC when it encoded)
      -> decoded by the subscriber (`Arrival.mono`). Meaningful on one host only (the clocks of
      two machines differ); a header without ``sent_ns`` (0) is left out;
    - ``received_to_taken``: decoded -> taken by the loop (`picked_at`, the loop's pick);
    - ``taken_to_torque``: taken -> the tick's torque written (restamp, compute, write);
    - ``publish_to_taken``: sent -> taken by the loop (the transport, as the loop sees it);
    - ``publish_to_torque``: the whole way.

    Each keeps its last `capacity` samples in a `TickTimer` ring (no allocation per target);
    `summary` gives p50 / p99 / max in microseconds and the count."""

    SPLITS = ("publish_to_received", "received_to_taken", "taken_to_torque", "publish_to_taken", "publish_to_torque")

    def __init__(self, picked_at: Callable[[], float], capacity: int = 1 << 14) -> None:
        from impact_hal.control.loop import TickTimer  # lazy: the control package loads its kernel

        self._picked_at = picked_at
        self.timers: dict[str, TickTimer] = {name: TickTimer(capacity) for name in self.SPLITS}
        self._sent, self._recv, self._taken, self._transport, self._total = (self.timers[n] for n in self.SPLITS)

    def __call__(self, arrival: Arrival) -> None:
        done = time.monotonic_ns()
        decoded = int(arrival.mono * 1e9)
        taken = int(self._picked_at() * 1e9)
        sent = arrival.header.sent_ns
        if sent:
            self._sent.record(decoded - sent)
            self._transport.record(taken - sent)
            self._total.record(done - sent)
        self._recv.record(taken - decoded)
        self._taken.record(done - taken)

    def summary(self) -> dict[str, dict[str, float | int | None]]:
        """Per split: ``p50_us``, ``p99_us``, ``max_us`` (null without samples) and ``n``."""
        out: dict[str, dict[str, float | int | None]] = {}
        for name, timer in self.timers.items():
            n = timer.count
            out[name] = {
                "p50_us": round(timer.p50_us, 1) if n else None,
                "p99_us": round(timer.p99_us, 1) if n else None,
                "max_us": round(timer.max_us, 1) if n else None,
                "n": n,
            }
        return out


# Why a controller holds (fault bits of a holding diagnostics message), for a client's user:
# the reason, and in an operator's words what ends the hold.
HOLD_FAULTS: dict[Fault, tuple[str, str]] = {
    Fault.TARGET_STALE: ("no target arrived within the watchdog timeout", "fresh targets (a gap in the target stream)"),
    Fault.TARGET_INVALID: (
        "a target was malformed (NaN / inf, non-unit quaternion, bad k_st)",
        "a valid target (finite numbers)",
    ),
    Fault.TARGET_JUMP: (
        "a target was beyond the jump limit from the held pose",
        "a target within the jump limit of the held pose",
    ),
    Fault.WORKSPACE: ("a target was outside the workspace box", "a target inside the workspace box: move back"),
    Fault.TARGET_LIMIT: (
        "a target's twist was beyond the hard limit, or its K / D not symmetric PSD",
        "a slower target (twist under the hard limit) with a valid K",
    ),
    Fault.SPEED_REFLEX: (
        "the TCP or a joint moved faster than the speed reflex allows",
        "the arm to slow below the reflex limit",
    ),
    Fault.TORQUE_LIMIT: ("the computed torque was not finite", "finite joint torques"),
    Fault.BACKEND: ("the robot backend reported an error", "the robot backend to recover"),
}
# Fault bits that are no hold: notes for the user.
NOTE_FAULTS: dict[Fault, str] = {
    Fault.ENERGY_TANK: "energy tank empty",
    Fault.MULTIPLE_SOURCES: "another node sends targets (rejected)",
    Fault.IGNORED_FIELDS: "the law ignores this node's k_st / K",
}
HOLD_MASK = Fault(sum(int(f) for f in HOLD_FAULTS))


def describe_hold(diag: ControllerDiagnostics) -> str:
    """One sentence for a client's user: why the controller holds, and the resume rule."""
    bits = diag.faults & HOLD_MASK
    reasons = [why for f, (why, _) in HOLD_FAULTS.items() if bits & f] or ["the controller rejected a target"]
    names = "|".join(f.name or "" for f in HOLD_FAULTS if bits & f) or "HOLD"
    return (
        f"controller holds the last accepted pose at k_min ({names}): {'; '.join(reasons)}. "
        "It resumes on the next target within the jump limits of the held pose "
        "(SafetyConfig.max_target_jump / max_target_rotation_jump; the TCP rests near it)"
    )


class HoldWatch:
    """A client's view of the controller's holds, from the diagnostics stream.

    `on_diagnostics` (a Zenoh callback) notes an **edge**: holding starts, or the reason bits
    of a hold change (a stale target, then a jump); the client's loop thread `take`s it and
    acts (log, re-anchor). `holding` is the newest state."""

    def __init__(self) -> None:
        self.holding = False
        self.holds = 0  # edges seen
        self._bits = Fault.NONE
        self._pending: ControllerDiagnostics | None = None

    def on_diagnostics(self, diag: ControllerDiagnostics) -> None:
        bits = diag.faults & HOLD_MASK if diag.holding else Fault.NONE
        if diag.holding and (not self.holding or bits != self._bits):
            self._pending = diag
            self.holds += 1
        self.holding, self._bits = diag.holding, bits

    def take(self) -> ControllerDiagnostics | None:
        """The newest hold edge not yet taken, or None."""
        diag, self._pending = self._pending, None
        return diag


Job = Callable[[], object]


class Worker:
    """A daemon thread that runs posted jobs in order (encode + put of camera frames, out-of-band
    health), so the control thread only enqueues. The queue is bounded: `post` never blocks;
    when it is full the job is dropped and counted."""

    def __init__(self, name: str, maxsize: int = 8) -> None:
        self._queue: queue.Queue[Job | None] = queue.Queue(maxsize)
        self.dropped = 0
        self.failed = 0
        self.done = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def post(self, job: Job) -> bool:
        """Queue `job`; False (and counted) if the queue is full."""
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                job()
                self.done += 1
            except Exception:
                self.failed += 1
                if self.failed in (1, 10, 100) or self.failed % 1000 == 0:
                    log.exception("worker job failed (%d so far)", self.failed)

    def close(self, timeout: float = 2.0) -> None:
        """Run what is queued, then stop (waits at most `timeout`)."""
        try:
            self._queue.put(None, timeout=timeout)
        except queue.Full:
            return
        self._thread.join(timeout)


# ---------------------------------------------------------------------------- loop tuning

_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30  # prctl(2), per thread
LOOP_TIMER_SLACK_NS = 1_000  # Linux's default is 50 us: every sleep would overshoot by ~60 us
LOOP_SWITCH_INTERVAL = 2e-4  # s; CPython's default is 5 ms


def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
        return None
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    return fn  # type: ignore[no-any-return]


class LoopTuning:
    """Settings for the thread that runs a latency-critical loop (the controller's 1 kHz loop):
    enter it on that thread, after setup; leaving restores everything.

    - **Timer slack** of the thread 1 us (Linux: 50 us by default, by which every sleep to a
      deadline overshoots).
    - **GIL switch interval** `switch_interval` (CPython: 5 ms). Another thread that wants the
      GIL gets it within this much of a thread that runs Python without blocking (ticks caught
      up back to back, a camera frame): the target subscriber waited up to 5 ms behind those.
    - **Garbage collection** off the critical path: what setup allocated is frozen
      (`gc.freeze`, never traversed again) and automatic collection is disabled, because it
      runs inside whichever allocation crosses the threshold: mid-tick or in the target
      subscriber. The loop calls `collect()` where it would otherwise sleep (after a tick's
      publishing), which runs the collection automatic GC would have run by then (same
      thresholds and generations), on its own schedule.
    - **SCHED_FIFO** at `rt_priority` for the thread (0: leave the scheduling alone). Needs
      CAP_SYS_NICE or an rtprio limit; without, a warning and normal scheduling. On a loaded
      machine it removes the scheduler's multi-millisecond wake-up delays of the loop, as
      libfranka's realtime config does for its control thread.

    Every setting is best effort: what the platform does not allow is skipped (`applied` lists
    what took effect).
    """

    def __init__(
        self,
        *,
        switch_interval: float | None = LOOP_SWITCH_INTERVAL,
        timer_slack_ns: int | None = LOOP_TIMER_SLACK_NS,
        quiet_gc: bool = True,
        rt_priority: int = 0,
    ) -> None:
        self.switch_interval = switch_interval
        self.timer_slack_ns = timer_slack_ns
        self.quiet_gc = quiet_gc
        self.rt_priority = int(rt_priority)
        self.applied: list[str] = []
        self.collections = [0, 0, 0]
        self._undo: list[Callable[[], object]] = []
        self._gc_on = False
        self._thresholds = (700, 10, 10)

    def __enter__(self) -> LoopTuning:
        self.applied = []
        if self.timer_slack_ns is not None:
            self._timer_slack(self.timer_slack_ns)
        if self.switch_interval is not None:
            old = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
            self._undo.append(lambda: sys.setswitchinterval(old))
            self.applied.append(f"switch interval {self.switch_interval * 1e6:.0f} us")
        if self.quiet_gc:
            self._freeze_gc()
        if self.rt_priority > 0:
            self._fifo(self.rt_priority)
        return self

    def __exit__(self, *exc: object) -> None:
        self._gc_on = False
        while self._undo:
            try:
                self._undo.pop()()
            except Exception:  # pragma: no cover - restoring is best effort
                log.debug("loop tuning: restoring a setting failed", exc_info=True)

    def collect(self) -> None:
        """Run the garbage collection that is due, if any (cheap when none is)."""
        if not self._gc_on:
            return
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self._thresholds
        if c0 <= t0:
            return
        gen = 2 if c2 > t2 else 1 if c1 > t1 else 0  # as automatic collection picks
        gc.collect(gen)
        self.collections[gen] += 1

    def freeze(self) -> None:
        """Freeze what exists now as well (cheap: no collection); for what the first tick loaded
        lazily (a JIT cache, first-call paths), which would otherwise be traversed by every
        full collection of the run."""
        if self._gc_on:
            gc.freeze()

    def _timer_slack(self, ns: int) -> None:
        prctl = _prctl()
        if prctl is None:
            return
        old = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if old < 0 or prctl(_PR_SET_TIMERSLACK, max(1, ns), 0, 0, 0) != 0:
            return
        self._undo.append(lambda: prctl(_PR_SET_TIMERSLACK, old, 0, 0, 0))
        self.applied.append(f"timer slack {ns} ns")

    def _freeze_gc(self) -> None:
        was_enabled = gc.isenabled()
        threshold = gc.get_threshold()
        self._thresholds = (max(1, threshold[0]), max(1, threshold[1]), max(1, threshold[2]))
        gc.collect()
        gc.freeze()
        gc.disable()
        self._gc_on = True

        def undo() -> None:
            gc.unfreeze()
            if was_enabled:
                gc.enable()

        self._undo.append(undo)
        self.applied.append("gc frozen, collected between ticks")

    def _fifo(self, priority: int) -> None:
        if not hasattr(os, "sched_setscheduler"):
            log.warning("SCHED_FIFO is not available on this platform: normal scheduling")
            return
        try:
            policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
            lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(max(priority, lo), hi)))
        except OSError as exc:
            log.warning("cannot run the loop at SCHED_FIFO %d (%s): normal scheduling", priority, exc)
            return
        self._undo.append(lambda: os.sched_setscheduler(0, policy, param))
        self.applied.append(f"SCHED_FIFO {priority}")
