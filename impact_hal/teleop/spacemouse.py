"""`SpaceMouseTeleop`: a 3Dconnexion SpaceMouse as a 6-DoF rate device.

Uses `pyspacemouse` (optional: ``pip install pyspacemouse``; on Linux it also needs
``libhidapi`` and read access to ``/dev/hidraw*``), imported only in `connect()`. The puck's
six axes in [-1, 1] are velocities (after a dead zone) integrated into a device pose:
translation ``(x, y, z) * speed`` in the device frame, rotation ``(pitch, roll, yaw) *
angular_speed`` about its x, y, z axes; `axis_signs` flips any of the six.

Buttons (indices into the state's button list): a short press of `clutch_button` toggles
the clutch, of `gripper_button` toggles the gripper (trigger 0 <-> 1); holding either for
`long_press` seconds ends the episode instead: the clutch button retains, the gripper button
discards, and the clutch is released (the next episode starts when the operator engages again).
That covers the two-button models; larger ones can map more in `SpaceMouseConfig`.

`start_gripper_at(width, max_width)` starts the gripper command from a measured width, so a
restarted node keeps a held object (`keymap.GripperContinuity`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from impact_hal import geometry
from impact_hal.errors import DeviceNotFoundError
from impact_hal.interfaces import TeleopDevice
from impact_hal.teleop.keymap import KeyBinding, trigger_for_width
from impact_hal.types import Pose, TeleopSample

__all__ = ["SpaceMouseConfig", "SpaceMouseTeleop", "button_bindings"]

INSTALL_HINT = "pip install pyspacemouse"


@dataclass(frozen=True)
class SpaceMouseConfig:
    """Rates, dead zone, button assignment."""

    speed: float = 0.15  # m/s at full deflection
    angular_speed: float = 0.8  # rad/s at full deflection
    deadzone: float = 0.05
    axis_signs: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    clutch_button: int = 0
    gripper_button: int = 1
    long_press: float = 1.0  # s
    max_dt: float = 0.1  # s: longer gaps between reads integrate as this (a stalled reader never jumps)

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"deadzone must be in [0, 1), got {self.deadzone}")
        if len(self.axis_signs) != 6:
            raise ValueError("axis_signs needs 6 entries (x, y, z, pitch, roll, yaw)")
        for name in ("speed", "angular_speed", "long_press", "max_dt"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


def button_bindings(config: SpaceMouseConfig | None = None) -> tuple[KeyBinding, ...]:
    """The SpaceMouse's controls as a person reads them (the screen and ``--help``)."""
    cfg = config or SpaceMouseConfig()
    c, g, t = cfg.clutch_button, cfg.gripper_button, f"{cfg.long_press:g} s"
    return (
        KeyBinding(f"button {c}", "engage / release the clutch (moves only while engaged)"),
        KeyBinding("puck", f"push / tilt: move and rotate (up to {cfg.speed:g} m/s, {cfg.angular_speed:g} rad/s)"),
        KeyBinding(f"button {g}", "close / open the gripper"),
        KeyBinding(f"hold button {c} {t}", "end the episode and keep it"),
        KeyBinding(f"hold button {g} {t}", "end the episode and drop it"),
        KeyBinding("Ctrl-C", "quit"),
    )


class _Button:
    """Short press (on release) vs long press (once held long enough)."""

    def __init__(self) -> None:
        self.down_since: float | None = None
        self.fired_long = False

    def update(self, pressed: bool, now: float, long_press: float) -> tuple[bool, bool]:
        """(short press ended now, long press reached now)."""
        if pressed and self.down_since is None:
            self.down_since, self.fired_long = now, False
            return False, False
        if pressed:
            if not self.fired_long and now - self.down_since >= long_press:  # type: ignore[operator]
                self.fired_long = True
                return False, True
            return False, False
        if self.down_since is not None:
            short = not self.fired_long
            self.down_since = None
            return short, False
        return False, False


class SpaceMouseTeleop(TeleopDevice):
    """A SpaceMouse integrated into a device pose (see the module doc).

    Args:
        config: rates and buttons.
        reader: a callable returning pyspacemouse-like states (attributes x, y, z, roll, pitch,
            yaw and `buttons` or `button`); None opens the first SpaceMouse with pyspacemouse.
        device: the pyspacemouse device name to open (None: the first supported one).
        clock: monotonic clock (injectable for tests).
    """

    backend = "spacemouse"

    def __init__(
        self,
        config: SpaceMouseConfig | None = None,
        reader: Callable[[], Any] | None = None,
        device: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        self.config = config or SpaceMouseConfig()
        self._reader_arg = reader
        self._device_name = device
        self._clock = clock
        self._reader: Callable[[], Any] | None = None
        self._closer: Callable[[], Any] | None = None
        self._reset()

    def _reset(self) -> None:
        self._pose = Pose.identity()
        self._last: float | None = None
        self._clutch = False
        self._trigger = 0.0
        self._buttons = (_Button(), _Button())

    @property
    def pose(self) -> Pose:
        return self._pose

    @property
    def clutch(self) -> bool:
        return self._clutch

    @property
    def trigger(self) -> float:
        return self._trigger

    @property
    def pending_end(self) -> None:
        """Nothing waits for a confirmation: the long press is the deliberate act."""
        return None

    def bindings(self) -> tuple[KeyBinding, ...]:
        return button_bindings(self.config)

    def start_gripper_at(self, width: float, max_width: float) -> None:
        """Start the gripper command from a measured `width` (m): the gripper button then toggles
        from there (open if it is more than half closed, else closed)."""
        self._trigger = trigger_for_width(width, max_width)

    def _connect(self) -> None:
        self._reset()
        if self._reader_arg is not None:
            self._reader, self._closer = self._reader_arg, None
            return
        try:
            import pyspacemouse
        except ImportError:
            raise DeviceNotFoundError(
                f"SpaceMouse teleop needs the optional package pyspacemouse: {INSTALL_HINT} "
                "(on Linux also: apt-get install libhidapi-dev, and read access to /dev/hidraw*)"
            ) from None
        dev = pyspacemouse.open(device=self._device_name) if self._device_name else pyspacemouse.open()
        if not dev:
            raise DeviceNotFoundError(
                "no SpaceMouse found: is it plugged in, and can this user read /dev/hidraw* (udev rule)?"
            )
        self._reader = dev.read if hasattr(dev, "read") else pyspacemouse.read
        self._closer = dev.close if hasattr(dev, "close") else getattr(pyspacemouse, "close", None)

    def _disconnect(self) -> None:
        closer, self._closer, self._reader = self._closer, None, None
        if closer is not None:
            closer()

    def _axes(self, state: Any) -> np.ndarray:
        raw = np.array(
            [float(getattr(state, k, 0.0)) for k in ("x", "y", "z", "pitch", "roll", "yaw")], dtype=np.float64
        )
        raw = np.where(np.isfinite(raw), np.clip(raw, -1.0, 1.0), 0.0)
        dz = self.config.deadzone
        shaped = np.sign(raw) * np.clip((np.abs(raw) - dz) / (1.0 - dz), 0.0, None)
        return shaped * np.asarray(self.config.axis_signs)

    def _read(self) -> TeleopSample:
        assert self._reader is not None
        cfg = self.config
        state = self._reader()
        now = float(self._clock())
        dt = 0.0 if self._last is None else min(max(now - self._last, 0.0), cfg.max_dt)
        self._last = now
        v = self._axes(state)
        rot = geometry.so3_exp(cfg.angular_speed * dt * v[3:]) @ self._pose.rotation()
        self._pose = Pose.from_rotation(self._pose.position + cfg.speed * dt * v[:3], rot)
        buttons = list(getattr(state, "buttons", None) or getattr(state, "button", None) or [])

        def pressed(i: int) -> bool:
            return 0 <= i < len(buttons) and bool(buttons[i])

        c_short, c_long = self._buttons[0].update(pressed(cfg.clutch_button), now, cfg.long_press)
        g_short, g_long = self._buttons[1].update(pressed(cfg.gripper_button), now, cfg.long_press)
        self._clutch ^= c_short
        if c_long or g_long:  # the episode ended: the next one starts when the operator engages again
            self._clutch = False
        if g_short:
            self._trigger = 0.0 if self._trigger > 0.5 else 1.0
        return TeleopSample(self._pose, self._clutch, self._trigger, now, retain=c_long, discard=g_long)
