"""The teleop terminal UI: what a person at the keyboard or SpaceMouse needs to see, live.

Three pieces, so the teleop node plugs it in with a few calls and its target loop never waits:

- `TeleopStatus`: one frozen snapshot of everything shown (clutch, gripper, episode, the
  controller's health, k_st and |F|, the last episode's outcome, a pending confirmation);
- `StatusTracker`: builds snapshots from what the node already has (its steps and episode
  events, the robot state, the controller's diagnostics and health). Each call is a few field
  assignments, made on the node's own threads;
- `TeleopTUI`: a daemon thread that draws the newest snapshot at `rate` Hz (15 by default).
  `show(status)` only swaps a reference, so a slow or stalled terminal delays the screen, never
  the target stream. On a TTY it paints a fixed panel at the top (key map included) and keeps
  the rest of the terminal as a scroll region for log lines; without a TTY (a pipe, a file) it
  writes one plain line per state change instead: clutch engaged / released, episode started /
  retained / discarded, hold started / ended (a hold between two frames is still reported, from
  the tracker's hold count), confirmation pending. Writing never raises into the node: a
  broken pipe or a closed stream stops the screen, nothing else.

`keys_help()` is the key map as text for the node's ``--help`` epilog.

The screen is drawn with plain VT100 sequences rather than curses: curses would own the
terminal's input too, which the keyboard device reads itself (cbreak mode, key-up reports).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import IO, Protocol, runtime_checkable

import numpy as np

from impact_hal.nodes.common import HOLD_FAULTS, NOTE_FAULTS
from impact_hal.teleop.clutch import EpisodeOutcome
from impact_hal.teleop.keyboard import PendingEnd, key_bindings
from impact_hal.teleop.keymap import KeyBinding, format_bindings
from impact_hal.teleop.spacemouse import button_bindings
from impact_hal.transport.messages import (
    ControllerDiagnostics,
    EpisodeKind,
    Fault,
    Health,
    RobotObservation,
    Status,
)
from impact_hal.types import ImpedanceTarget

__all__ = [
    "EpisodeEnd",
    "EpisodeState",
    "HoldRecord",
    "ScreenDevice",
    "StatusTracker",
    "TeleopStatus",
    "TeleopTUI",
    "describe_faults",
    "keys_help",
    "render",
]

log = logging.getLogger(__name__)

STALE_DIAGNOSTICS_S = 1.0  # s without controller diagnostics before the screen says so


@functools.lru_cache(maxsize=64)
def describe_faults(faults: int) -> tuple[str, str, str]:
    """(hold reasons, what the hold waits for, notes that are no hold) of a fault bit set; bits
    the tables (`nodes.common.HOLD_FAULTS`, `NOTE_FAULTS`) do not know still show, by name."""
    bits = [f for f in Fault if f and int(faults) & int(f)]
    holds = [f for f in bits if f not in NOTE_FAULTS]
    waits = "; ".join(HOLD_FAULTS[f][1] if f in HOLD_FAULTS else "the condition to clear" for f in holds)
    notes = ", ".join(NOTE_FAULTS[f] for f in bits if f in NOTE_FAULTS)
    return ", ".join(f.name or str(int(f)) for f in holds), waits, notes


def keys_help() -> str:
    """Both person devices' key maps as plain text (the teleop node's ``--help`` epilog)."""
    return "\n\n".join(
        [
            format_bindings("keyboard (--operator keyboard):", key_bindings()),
            format_bindings("SpaceMouse (--operator spacemouse):", button_bindings()),
        ]
    )


# ------------------------------------------------------------------------------ the snapshot


class EpisodeState(StrEnum):
    """Where the current episode is."""

    WAITING = "waiting"  # none open: engaging the clutch starts one
    RECORDING = "recording"  # open, clutch engaged: frames are recorded
    PAUSED = "paused"  # open, clutch released: nothing recorded, the target holds


@dataclass(frozen=True, slots=True)
class EpisodeEnd:
    """How the last episode ended: its index, outcome and length (s of backend time)."""

    index: int
    outcome: EpisodeOutcome
    length: float


@dataclass(frozen=True, slots=True)
class HoldRecord:
    """A controller hold: why, what it waits for, and how long it lasted (so far)."""

    reason: str
    waits_for: str
    duration: float


@dataclass(frozen=True, slots=True)
class TeleopStatus:
    """Everything the teleop screen shows, at one instant. Lengths in m, times in s of backend
    time except `controller_age` (s of wall time since the last diagnostics; inf: none yet)."""

    device: str = "keyboard"
    stamp: float = 0.0
    engaged: bool = False
    gripper_command: float | None = None
    gripper_width: float | None = None
    episode: int = 0
    episode_state: EpisodeState = EpisodeState.WAITING
    episode_elapsed: float = 0.0
    last_episode: EpisodeEnd | None = None
    holding: bool = False
    hold: HoldRecord | None = None  # the current hold, or the last one
    holds: int = 0  # holds seen since start
    notes: str = ""  # fault bits that are no hold
    controller_age: float = math.inf
    k_st: float | None = None
    force: float | None = None  # |F_ext| measured at the TCP, N
    pending: PendingEnd | None = None
    pending_left: float = 0.0  # s left to confirm


# ------------------------------------------------------------------------------ the tracker


@runtime_checkable
class ScreenDevice(Protocol):
    """What the tracker reads of a person's device (`KeyboardTeleop`, `SpaceMouseTeleop`)."""

    backend: str

    @property
    def clutch(self) -> bool: ...

    @property
    def pending_end(self) -> PendingEnd | None: ...

    def bindings(self) -> tuple[KeyBinding, ...]: ...


@dataclass
class _Hold:
    start: float
    reason: str
    waits_for: str
    end: float | None = None

    def record(self, now: float) -> HoldRecord:
        return HoldRecord(self.reason, self.waits_for, (self.end if self.end is not None else now) - self.start)


class StatusTracker:
    """Builds `TeleopStatus` snapshots from the node's inputs (see the module doc).

    Call `on_observation` with each robot state, `on_diagnostics` / `on_health` with the
    controller's messages, `on_target` with each target sent, `on_episode` with each episode
    event, then `snapshot()` (typically once per step, handed to `TeleopTUI.show`).

    Args:
        device: the person's device (clutch and pending confirmation are read from it); None
            takes the clutch from `on_target(..., engaged=)`.
        controller_node: the controller's node name in `Health` messages.
        clock: monotonic clock (the device's), for the diagnostics' age and the confirmation's
            time left.

    The `on_*` calls may come from different threads (Zenoh callbacks, the node's loop): each
    only assigns fields, and a snapshot that mixes two consecutive messages is corrected by the
    next one.
    """

    def __init__(
        self,
        device: ScreenDevice | None = None,
        controller_node: str = "controller",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.device = device
        self.controller_node = controller_node
        self.clock = clock
        self._stamp = 0.0
        self._width: float | None = None
        self._force: float | None = None
        self._command: float | None = None
        self._engaged = False
        self._episode = 0
        self._start: float | None = None
        self._last: EpisodeEnd | None = None
        self._k_st: float | None = None
        self._faults = 0
        self._holding = False
        self._hold: _Hold | None = None
        self._holds = 0
        self._diag_at: float | None = None
        self._detail = ""

    def start_episode_at(self, index: int) -> None:
        """The index the next episode will get (the node's first episode number)."""
        self._episode = int(index)

    def on_observation(self, obs: RobotObservation) -> None:
        self._stamp = obs.stamp
        self._force = float(np.linalg.norm(obs.wrench.force))
        if obs.gripper is not None:
            self._width = obs.gripper.width

    def on_target(self, target: ImpedanceTarget | None, engaged: bool | None = None) -> None:
        """A step's target (None: none sent); `engaged` if the node knows it better than the device."""
        if target is not None and target.gripper is not None:
            self._command = target.gripper.width
        if engaged is not None:
            self._engaged = engaged

    def on_episode(self, kind: EpisodeKind, index: int, stamp: float) -> None:
        if kind == EpisodeKind.START:
            self._episode, self._start = index, stamp
            return
        length = stamp - self._start if self._start is not None else 0.0
        outcome = EpisodeOutcome.RETAIN if kind == EpisodeKind.RETAIN else EpisodeOutcome.DISCARD
        self._last = EpisodeEnd(index, outcome, max(length, 0.0))
        self._start, self._episode = None, index + 1

    def on_diagnostics(self, diag: ControllerDiagnostics) -> None:
        self._diag_at = self.clock()
        self._k_st, self._faults = diag.k_st, int(diag.faults)
        if diag.holding and not self._holding:
            reason, waits, _ = describe_faults(int(diag.faults))
            self._hold = _Hold(diag.stamp, reason or "hold", waits or "the controller to resume")
            self._holds += 1
        elif not diag.holding and self._holding and self._hold is not None:
            self._hold.end = diag.stamp
        self._holding = diag.holding

    def on_health(self, health: Health) -> None:
        """The controller's health: while it holds, its detail says what it waits for."""
        if health.node != self.controller_node:
            return
        self._detail = health.detail if health.status != Status.OK else ""
        if self._holding and self._hold is not None and "waiting for " in self._detail:
            self._hold.waits_for = self._detail.split("waiting for ", 1)[1]

    def snapshot(self) -> TeleopStatus:
        dev = self.device
        engaged = dev.clutch if dev is not None else self._engaged
        pending = dev.pending_end if dev is not None else None
        now = self.clock()
        if self._start is None:
            state, elapsed = EpisodeState.WAITING, 0.0
        else:
            state = EpisodeState.RECORDING if engaged else EpisodeState.PAUSED
            elapsed = max(self._stamp - self._start, 0.0)
        _, _, notes = describe_faults(int(self._faults))
        return TeleopStatus(
            device=dev.backend if dev is not None else "teleop",
            stamp=self._stamp,
            engaged=engaged,
            gripper_command=self._command,
            gripper_width=self._width,
            episode=self._episode,
            episode_state=state,
            episode_elapsed=elapsed,
            last_episode=self._last,
            holding=self._holding,
            hold=self._hold.record(self._stamp) if self._hold is not None else None,
            holds=self._holds,
            notes=notes,
            controller_age=now - self._diag_at if self._diag_at is not None else math.inf,
            k_st=self._k_st,
            force=self._force,
            pending=pending,
            pending_left=max(pending.deadline - now, 0.0) if pending is not None else 0.0,
        )


# ------------------------------------------------------------------------------ rendering

_STYLES = {"": "", "title": "\x1b[1m", "alert": "\x1b[1;37;41m", "ok": "\x1b[32m", "warn": "\x1b[1;33m"}


def _mm(width: float | None) -> str:
    return "--" if width is None else f"{1000.0 * width:.1f} mm"


def _end_text(end: EpisodeEnd) -> str:
    verb = "retained (kept)" if end.outcome is EpisodeOutcome.RETAIN else "discarded (dropped)"
    return f"episode {end.index} {verb}, {end.length:.1f} s"


def _pending_text(s: TeleopStatus) -> str:
    p = s.pending
    assert p is not None
    verb = "KEEP" if p.outcome is EpisodeOutcome.RETAIN else "DROP"
    return (
        f">> press {p.key} again within {s.pending_left:.1f} s to {verb} episode {s.episode} "
        f"({s.episode_elapsed:.1f} s) <<"
    )


def render(status: TeleopStatus, bindings: Sequence[KeyBinding], width: int = 100) -> list[tuple[str, str]]:
    """The panel as (text, style) lines; always the same number of lines for the same bindings."""
    s = status
    lines: list[tuple[str, str]] = [(f"Imp-ACT teleop ({s.device})    t = {s.stamp:.1f} s", "title")]
    if s.engaged:
        lines.append(("CLUTCH   ENGAGED: the robot follows the device (Space releases)", "ok"))
    else:
        lines.append(("CLUTCH   released: the robot holds its target (Space engages)", "warn"))
    lines.append((f"GRIPPER  command {_mm(s.gripper_command)}    measured {_mm(s.gripper_width)}", ""))
    ep = f"EPISODE  {s.episode}  {s.episode_state.value.upper()}"
    if s.episode_state is not EpisodeState.WAITING:
        ep += f"  {s.episode_elapsed:.1f} s"
    else:
        ep += ": engage the clutch to start it"
    lines.append((ep, ""))
    lines.append(("LAST     " + (_end_text(s.last_episode) if s.last_episode else "none yet"), ""))
    k = "--" if s.k_st is None else f"{s.k_st:.0f} N/m"
    f = "--" if s.force is None else f"{s.force:.1f} N"
    if not math.isfinite(s.controller_age) or s.controller_age > STALE_DIAGNOSTICS_S:
        age = "none yet" if not math.isfinite(s.controller_age) else f"none for {s.controller_age:.1f} s"
        lines.append((f"CONTROL  no diagnostics ({age}): is the controller running?", "warn"))
    elif s.holding and s.hold is not None:
        lines.append((f"CONTROL  HOLDING at k_min: {s.hold.reason}; waiting for {s.hold.waits_for}", "alert"))
    else:
        lines.append((f"CONTROL  tracking    k_st {k}    |F| {f}", "ok"))
    history = f"holds    {s.holds}"
    if s.hold is not None and not s.holding:
        history += f" (last: {s.hold.reason}, {1000.0 * s.hold.duration:.0f} ms)"
    if s.notes:
        history += f"    note: {s.notes}"
    lines.append((history, ""))
    lines.append((_pending_text(s), "alert") if s.pending is not None else ("", ""))
    lines.append(("-" * min(width, 72), ""))
    kw = max((len(b.keys) for b in bindings), default=0)
    lines.extend((f"  {b.keys:<{kw}}  {b.action}", "") for b in bindings)
    lines.append(("-" * min(width, 72), ""))
    return [(text[:width], style) for text, style in lines]


def events(prev: TeleopStatus, cur: TeleopStatus) -> list[str]:
    """The plain log lines for what changed between two snapshots."""
    out: list[str] = []
    if cur.last_episode != prev.last_episode and cur.last_episode is not None:
        out.append(_end_text(cur.last_episode))
    if cur.engaged != prev.engaged:
        out.append(
            "clutch ENGAGED: the robot follows the device"
            if cur.engaged
            else "clutch RELEASED: the robot holds its target; Space engages again"
        )
    if cur.episode_state is not EpisodeState.WAITING and prev.episode_state is EpisodeState.WAITING:
        out.append(f"episode {cur.episode} started (recording while the clutch is engaged)")
    if cur.holds > prev.holds and cur.hold is not None:
        verb = "HOLDING" if cur.holding else f"held for {1000.0 * cur.hold.duration:.0f} ms"
        out.append(f"controller {verb} at k_min: {cur.hold.reason}; waiting for {cur.hold.waits_for}")
    elif prev.holding and not cur.holding and cur.hold is not None:
        out.append(f"controller tracking again after a {1000.0 * cur.hold.duration:.0f} ms hold ({cur.hold.reason})")
    if cur.pending is not None and cur.pending != prev.pending:
        out.append(_pending_text(cur).strip("<> "))
    lost = not math.isfinite(cur.controller_age) or cur.controller_age > STALE_DIAGNOSTICS_S
    was_lost = not math.isfinite(prev.controller_age) or prev.controller_age > STALE_DIAGNOSTICS_S
    if lost and not was_lost:
        out.append("no controller diagnostics for 1 s: is the controller running?")
    return out


# ------------------------------------------------------------------------------ the thread


@dataclass(frozen=True, slots=True)
class PaintStats:
    """How many frames were drawn and how long drawing took (render + write), seconds."""

    frames: int
    mean_s: float
    max_s: float


class TeleopTUI:
    """Draws the newest `TeleopStatus` on its own thread (see the module doc).

    Args:
        bindings: the device's key map, shown on the panel.
        stream: where to draw (stdout by default); a TTY gets the panel, anything else lines.
        rate: frames per second (>= 10 for a live screen).
        emit: where the change lines go (default: this module's logger, INFO).
        tty: force the panel on or off (None: `stream.isatty()`).
    """

    def __init__(
        self,
        bindings: Sequence[KeyBinding],
        stream: IO[str] | None = None,
        rate: float = 15.0,
        emit: Callable[[str], None] | None = None,
        tty: bool | None = None,
    ) -> None:
        if not 1.0 <= rate <= 100.0:
            raise ValueError(f"rate must be in [1, 100] Hz, got {rate}")
        import sys

        self.bindings = tuple(bindings)
        self.stream = stream if stream is not None else sys.stdout
        self.period = 1.0 / rate
        self._emit = emit or log.info
        self.tty = self._isatty() if tty is None else tty
        self._status: TeleopStatus | None = None
        self._shown: TeleopStatus | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rows = 0
        self._broken = False
        self._frames = 0
        self._total = 0.0
        self._max = 0.0

    def _isatty(self) -> bool:
        try:
            return bool(self.stream.isatty())
        except (AttributeError, ValueError, OSError):
            return False

    # ------------------------------------------------------------ the node's side

    def show(self, status: TeleopStatus) -> None:
        """Hand the newest snapshot to the drawing thread (a reference swap: never blocks)."""
        self._status = status

    def start(self) -> TeleopTUI:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="teleop-screen", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout: float = 1.0) -> None:
        """Stop drawing, draw the last snapshot once more, give the terminal back."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> TeleopTUI:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stats(self) -> PaintStats:
        n = self._frames
        return PaintStats(n, self._total / n if n else 0.0, self._max)

    # ------------------------------------------------------------ the drawing thread

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.period):
                self.frame()
            self.frame()
        finally:
            self._restore()

    def frame(self) -> None:
        """Draw the newest snapshot once (the thread's body; callable directly, e.g. in tests)."""
        status = self._status
        if status is None or self._broken:
            return
        t0 = time.perf_counter()
        prev, self._shown = self._shown, status
        for line in events(prev, status) if prev is not None else []:
            self._emit(line)
        if self.tty:
            self._paint(status)
        dt = time.perf_counter() - t0
        self._frames += 1
        self._total += dt
        self._max = max(self._max, dt)

    def _size(self) -> tuple[int, int]:
        try:
            size = os.get_terminal_size(self.stream.fileno())
            return size.columns, size.lines
        except (AttributeError, ValueError, OSError):
            return 100, 40

    def _paint(self, status: TeleopStatus) -> None:
        cols, rows = self._size()
        lines = render(status, self.bindings, max(cols - 1, 20))
        out = []
        if rows != self._rows:  # first frame or a resize: clear, keep the rest as the log's scroll region
            self._rows = rows
            out.append("\x1b[2J")
            if rows > len(lines) + 3:
                out.append(f"\x1b[{len(lines) + 1};{rows}r\x1b[{rows};1H")
        out.append("\x1b7")  # save the cursor (it lives in the log region)
        for i, (text, style) in enumerate(lines, start=1):
            out.append(f"\x1b[{i};1H{_STYLES[style]}{text}\x1b[0m\x1b[K")
        out.append("\x1b8")
        self._write("".join(out))

    def _restore(self) -> None:
        if self.tty and self._rows and not self._broken:
            self._write(f"\x1b[r\x1b[{self._rows};1H\n")

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError) as exc:  # a broken pipe or a closed stream: stop drawing, never fail the node
            self._broken = True
            log.debug("teleop screen stopped: %s", exc)
