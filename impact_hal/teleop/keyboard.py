"""`KeyboardTeleop`: drive the robot from a terminal, no X server needed.

The terminal is put in cbreak mode (no line buffering, no echo; Ctrl-C still interrupts) and
stdin is polled with `select`, so `read()` never blocks. Key presses move a virtual device
pose at a configurable speed.

    W/S  +x/-x     A/D  +y/-y     Q/E  +z/-z        (translate, device frame)
    I/K  +rx/-rx   J/L  +ry/-ry   U/O  +rz/-rz      (rotate about the device axes)
    space  toggle the clutch      G or +  close the gripper a step    H or -  open a step
    Enter  retain the episode     Backspace or X  discard it

Held keys move smoothly whatever the terminal's auto-repeat delay:

- where the terminal reports key-down and key-up (the kitty keyboard protocol, which the device
  asks for on a TTY: kitty, WezTerm, foot, Ghostty, recent Alacritty), an axis moves from press
  to release (and at most `release_timeout` past the last press or repeat, should a release be
  lost to a focus change);
- elsewhere only presses arrive: the first press of a key moves for `first_hold` (0.65 s, longer
  than the usual 250-600 ms delay before auto-repeat starts), every repeat extends the motion to
  `hold` past it. A held key then moves at a constant speed, and stops `hold` after its last
  repeat; a single tap moves for `first_hold`.

Retain and discard while the clutch is engaged need the key twice within `confirm_window`
(`pending_end` says which is waiting, for the screen); when released they act at once. Either
releases the clutch, so the next episode starts only when the operator engages again.

Other escape sequences (arrow keys, function keys) are ignored. For tests and other front ends,
bytes can be fed with `feed()` instead of (or besides) a file descriptor.
"""

from __future__ import annotations

import abc
import os
import select
import signal
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

from impact_hal import geometry
from impact_hal.errors import DeviceNotFoundError
from impact_hal.interfaces import TeleopDevice
from impact_hal.teleop.clutch import EpisodeOutcome
from impact_hal.teleop.keymap import KeyBinding, trigger_for_width
from impact_hal.types import Pose, TeleopSample

__all__ = ["KEYMAP", "KeyboardConfig", "KeyboardTeleop", "PendingEnd", "key_bindings"]

ESC = 0x1B
# The kitty keyboard protocol: push flags 1 (disambiguate) | 2 (report press/repeat/release) |
# 8 (report all keys as escape codes, else text keys have no release); pop them on disconnect.
KITTY_PUSH = b"\x1b[>11u"
KITTY_POP = b"\x1b[<u"
_KITTY_CTRL = 4  # modifier bit (the field is 1 + bits)
_KITTY_ALT_SUPER = 2 | 8


@dataclass(frozen=True)
class KeyboardConfig:
    """Speeds of the virtual device, the held-key model and the end-of-episode confirmation.

    `first_hold` bridges the terminal's auto-repeat delay (a first press moves this long, or
    `hold` if that is longer),
    `hold` is how long each repeat keeps moving (longer than the repeat interval),
    `release_timeout` caps a key-down without its key-up (terminals that report releases).
    `confirm_window` is the time to press retain / discard a second time while engaged
    (0: no confirmation). `key_events` asks a TTY for key-down / key-up reports.
    """

    speed: float = 0.1  # m/s
    angular_speed: float = 0.5  # rad/s
    hold: float = 0.12  # s each auto-repeat keeps its axis moving
    first_hold: float = 0.65  # s a first press keeps moving (bridges the auto-repeat delay)
    release_timeout: float = 5.0  # s a key-down moves without a repeat or release event
    trigger_step: float = 0.25  # trigger change per G/H press
    confirm_window: float = 2.0  # s
    key_events: bool = True

    def __post_init__(self) -> None:
        for name in ("speed", "angular_speed", "hold", "first_hold", "release_timeout", "trigger_step"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.confirm_window >= 0.0:
            raise ValueError(f"confirm_window must be >= 0, got {self.confirm_window}")


@dataclass(frozen=True, slots=True)
class PendingEnd:
    """A retain or discard pressed once while engaged, waiting for its confirmation."""

    outcome: EpisodeOutcome
    key: str  # the key to press again, as shown on screen
    deadline: float  # device clock


class _Kind(Enum):
    """How a key arrived: a plain byte (press or auto-repeat, indistinguishable), or a kitty event."""

    BYTE = 0
    PRESS = 1
    REPEAT = 2
    RELEASE = 3


class _State:
    """The keyboard device's mutable state, which key actions edit."""

    def __init__(self) -> None:
        self.until = np.zeros(6)  # per axis: time until which it moves
        self.sign = np.zeros(6)
        self.down = np.zeros(6, dtype=bool)  # per axis: moved by a key-down event (until its key-up)
        self.clutch = False
        self.trigger = 0.0
        self.retain = False
        self.discard = False
        self.pending: PendingEnd | None = None


class _Action(abc.ABC):
    repeats: ClassVar[bool] = False  # whether a reported auto-repeat acts again

    @abc.abstractmethod
    def apply(self, state: _State, now: float, config: KeyboardConfig, kind: _Kind) -> None: ...


@dataclass(frozen=True)
class _Move(_Action):
    axis: int
    sign: float
    repeats: ClassVar[bool] = True

    def apply(self, state: _State, now: float, config: KeyboardConfig, kind: _Kind) -> None:
        i = self.axis
        same = state.sign[i] == self.sign
        if kind is _Kind.RELEASE:
            if same and state.down[i]:
                state.until[i], state.down[i] = now, False
            return
        if kind is _Kind.BYTE:
            fresh = not same or state.down[i] or state.until[i] <= now
            extend = max(config.first_hold, config.hold) if fresh else config.hold
            state.until[i] = max(0.0 if fresh else state.until[i], now + extend)
            state.down[i] = False
        else:
            state.until[i], state.down[i] = now + config.release_timeout, True
        state.sign[i] = self.sign


@dataclass(frozen=True)
class _ToggleClutch(_Action):
    def apply(self, state: _State, now: float, config: KeyboardConfig, kind: _Kind) -> None:
        state.clutch = not state.clutch


@dataclass(frozen=True)
class _Trigger(_Action):
    sign: float
    repeats: ClassVar[bool] = True

    def apply(self, state: _State, now: float, config: KeyboardConfig, kind: _Kind) -> None:
        state.trigger = float(np.clip(state.trigger + self.sign * config.trigger_step, 0.0, 1.0))


@dataclass(frozen=True)
class _End(_Action):
    """Retain or discard: at once while released, pressed twice within the window while engaged."""

    outcome: EpisodeOutcome
    key: str

    def apply(self, state: _State, now: float, config: KeyboardConfig, kind: _Kind) -> None:
        p = state.pending
        confirmed = p is not None and p.outcome is self.outcome and now <= p.deadline
        if state.clutch and config.confirm_window > 0.0 and not confirmed:
            state.pending = PendingEnd(self.outcome, self.key, now + config.confirm_window)
            return
        if self.outcome is EpisodeOutcome.RETAIN:
            state.retain = True
        else:
            state.discard = True
        state.clutch = False  # the next episode starts when the operator engages again
        state.pending = None


def _keys(chars: str, action: _Action) -> dict[int, _Action]:
    return {ord(c): action for c in chars}


KEYMAP: Mapping[int, _Action] = MappingProxyType(
    {
        **_keys("wW", _Move(0, 1.0)),
        **_keys("sS", _Move(0, -1.0)),
        **_keys("aA", _Move(1, 1.0)),
        **_keys("dD", _Move(1, -1.0)),
        **_keys("qQ", _Move(2, 1.0)),
        **_keys("eE", _Move(2, -1.0)),
        **_keys("iI", _Move(3, 1.0)),
        **_keys("kK", _Move(3, -1.0)),
        **_keys("jJ", _Move(4, 1.0)),
        **_keys("lL", _Move(4, -1.0)),
        **_keys("uU", _Move(5, 1.0)),
        **_keys("oO", _Move(5, -1.0)),
        **_keys(" ", _ToggleClutch()),
        **_keys("gG+=", _Trigger(1.0)),
        **_keys("hH-_", _Trigger(-1.0)),
        **_keys("\r\n", _End(EpisodeOutcome.RETAIN, "Enter")),
        **_keys("\x7f\x08xX", _End(EpisodeOutcome.DISCARD, "X")),
    }
)
"""Byte -> action (see the module doc)."""


def key_bindings(config: KeyboardConfig | None = None) -> tuple[KeyBinding, ...]:
    """The keyboard's key map as a person reads it (the screen and ``--help``)."""
    cfg = config or KeyboardConfig()
    twice = f" (twice within {cfg.confirm_window:g} s while engaged)" if cfg.confirm_window > 0.0 else ""
    return (
        KeyBinding("Space", "engage / release the clutch (moves only while engaged)"),
        KeyBinding("W S / A D / Q E", f"move +x -x / +y -y / +z -z ({cfg.speed:g} m/s)"),
        KeyBinding("I K / J L / U O", f"rotate about x / y / z ({cfg.angular_speed:g} rad/s)"),
        KeyBinding("G or +  /  H or -", f"close / open the gripper a step ({cfg.trigger_step:g})"),
        KeyBinding("Enter", f"end the episode and keep it{twice}"),
        KeyBinding("X or Backspace", f"end the episode and drop it{twice}"),
        KeyBinding("Ctrl-C", "quit"),
    )


class KeyboardTeleop(TeleopDevice):
    """Keyboard teleop in a terminal (see the module doc).

    Args:
        fd: file descriptor to read keys from; None reads stdin. A TTY is put in cbreak mode
            (and asked for key-up reports) while connected and restored on disconnect.
        config: speeds, the held-key model and the confirmation window.
        clock: monotonic clock (injectable for tests).
        use_stdin: False reads only what is `feed()`-ed (no descriptor at all).
    """

    backend = "keyboard"

    def __init__(
        self,
        fd: int | None = None,
        config: KeyboardConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        use_stdin: bool = True,
    ) -> None:
        super().__init__()
        self.config = config or KeyboardConfig()
        self._fd_arg = fd
        self._use_stdin = use_stdin
        self._clock = clock
        self._fd: int | None = None
        self._saved_tty: Any = None
        self._kitty_pushed = False
        self._pending = bytearray()
        self._escape = 0  # bytes of an escape sequence still to skip (-1: until its final byte)
        self._csi = bytearray()  # the parameters of the CSI sequence being read
        self._reset()

    def _reset(self) -> None:
        self._state = _State()
        self._pose = Pose.identity()
        self._last: float | None = None
        self._eof = False
        self.key_events_seen = False  # the terminal reported a key-down / key-up event

    @property
    def pose(self) -> Pose:
        """The virtual device pose (device frame)."""
        return self._pose

    @property
    def clutch(self) -> bool:
        """Whether the operator has the clutch engaged (space toggles it)."""
        return self._state.clutch

    @property
    def trigger(self) -> float:
        return self._state.trigger

    @property
    def pending_end(self) -> PendingEnd | None:
        """A retain / discard waiting for its second press (None once confirmed or expired)."""
        p = self._state.pending
        return p if p is not None and float(self._clock()) <= p.deadline else None

    def bindings(self) -> tuple[KeyBinding, ...]:
        return key_bindings(self.config)

    def start_gripper_at(self, width: float, max_width: float) -> None:
        """Start the gripper command from a measured `width` (m), so a restart keeps a grasp:
        G / H then step from there (`keymap.GripperContinuity`)."""
        self._state.trigger = trigger_for_width(width, max_width)

    def feed(self, data: bytes) -> None:
        """Inject key bytes, processed at the next `read()`."""
        self._pending.extend(data)

    # ---------------------------------------------------------------- lifecycle

    def _connect(self) -> None:
        self._reset()
        fd = self._fd_arg
        if fd is None and self._use_stdin:
            try:
                fd = sys.stdin.fileno()
            except (AttributeError, OSError, ValueError) as exc:
                raise DeviceNotFoundError(f"keyboard teleop: stdin has no file descriptor ({exc})") from None
        self._fd = fd
        if fd is not None and os.isatty(fd):
            import termios
            import tty

            self._saved_tty = termios.tcgetattr(fd)
            tty.setcbreak(fd)
            if self.config.key_events:
                self._kitty_pushed = self._write_tty(KITTY_PUSH)

    def _disconnect(self) -> None:
        if self._kitty_pushed:
            self._write_tty(KITTY_POP)
            self._kitty_pushed = False
        if self._fd is not None and self._saved_tty is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved_tty)
        self._saved_tty = None
        self._fd = None

    def _write_tty(self, data: bytes) -> bool:
        """Write a control sequence to the terminal (its descriptor is read-write); False if it cannot."""
        try:
            return self._fd is not None and os.write(self._fd, data) == len(data)
        except OSError:
            return False

    # ---------------------------------------------------------------- reading

    def _drain(self) -> bytes:
        """Everything readable now, without blocking."""
        data = bytes(self._pending)
        self._pending.clear()
        fd = self._fd
        while fd is not None and not self._eof and select.select([fd], [], [], 0.0)[0]:
            chunk = os.read(fd, 1024)
            if not chunk:
                self._eof = True
                break
            data += chunk
        return data

    def _act(self, code: int, now: float, kind: _Kind) -> None:
        action = KEYMAP.get(code)
        if action is None:
            return
        if kind is _Kind.REPEAT and not action.repeats:
            return
        if kind is _Kind.RELEASE and not isinstance(action, _Move):
            return
        action.apply(self._state, now, self.config, kind)

    def _keys(self, data: bytes, now: float) -> None:
        for byte in data:
            if self._escape:  # ESC [ ... final byte (0x40-0x7e), ESC O + one byte, or ESC + one byte
                if self._escape == 2 and byte == ord("["):
                    self._escape = -1
                    self._csi.clear()
                elif self._escape == 2 and byte == ord("O"):  # SS3: one more byte follows
                    self._escape = 1
                elif self._escape == -1 and not 0x40 <= byte <= 0x7E:
                    self._csi.append(byte)
                else:
                    if self._escape == -1 and byte == ord("u"):
                        self._kitty_key(bytes(self._csi), now)
                    self._escape = 0
                continue
            if byte == ESC:
                self._escape = 2
                continue
            self._act(byte, now, _Kind.BYTE)

    def _kitty_key(self, params: bytes, now: float) -> None:
        """A kitty keyboard protocol report ``CSI code[:alt] ; mods[:event] [; text] u``."""
        fields = params.split(b";")
        try:
            code = int(fields[0].split(b":")[0])
            mod_field = fields[1].split(b":") if len(fields) > 1 and fields[1] else [b"1"]
            mods = int(mod_field[0] or b"1") - 1
            kind = _Kind(int(mod_field[1])) if len(mod_field) > 1 and mod_field[1] else _Kind.PRESS
        except ValueError:  # a query answer (CSI ? flags u) or something else: not a key
            return
        if kind is _Kind.BYTE:
            return
        self.key_events_seen = True
        if mods & _KITTY_CTRL:
            if code == ord("c") and kind is _Kind.PRESS:  # the terminal sent Ctrl-C as a key, not SIGINT
                os.kill(os.getpid(), signal.SIGINT)
            return
        if not mods & _KITTY_ALT_SUPER and code < 0x80:
            self._act(code, now, kind)

    def _integrate(self, t0: float, t1: float) -> None:
        """Move the device pose by the active axes over [t0, t1]."""
        s = self._state
        active = np.clip(np.minimum(s.until, t1) - t0, 0.0, None)  # seconds each axis moved
        if not active.any():
            return
        cfg = self.config
        dp = cfg.speed * s.sign[:3] * active[:3]
        dw = cfg.angular_speed * s.sign[3:] * active[3:]
        rot = geometry.so3_exp(dw) @ self._pose.rotation()
        self._pose = Pose.from_rotation(self._pose.position + dp, rot)

    def _read(self) -> TeleopSample:
        now = float(self._clock())
        if self._last is not None:
            self._integrate(self._last, now)
        self._last = now
        s = self._state
        if s.pending is not None and now > s.pending.deadline:
            s.pending = None
        self._keys(self._drain(), now)
        sample = TeleopSample(self._pose, s.clutch, s.trigger, now, s.retain, s.discard)
        s.retain = s.discard = False  # momentary: reported once
        return sample
