"""Device ABCs: Arm, Gripper, ForceTorqueSensor, Camera, TeleopDevice, and the Robot that bundles them.

Public methods are concrete and do the checks every backend must share (connected? finite?
within limits?); backends implement the underscored hooks. So a backend cannot forget to raise
`DeviceNotConnectedError`, and no backend can apply a NaN or an over-limit torque through `write`.
"""

from __future__ import annotations

import abc
import functools
import math
from collections.abc import Mapping
from types import MappingProxyType, TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from impact_hal.errors import DeviceNotConnectedError, UnsafeCommandError, UnsupportedOperationError
from impact_hal.types import (
    ArmState,
    CameraFrame,
    CameraSpec,
    GripperCommand,
    GripperSpec,
    GripperState,
    Pose,
    RobotSpec,
    SceneSnapshot,
    TeleopSample,
    Wrench,
)

if TYPE_CHECKING:
    from impact_hal.scene import Scene

__all__ = ["Arm", "Camera", "Device", "ForceTorqueSensor", "Gripper", "Robot", "TeleopDevice"]


class Device(abc.ABC):  # noqa: B024 - abstract by intent: only its subclasses are devices
    """Connect/disconnect lifecycle shared by every device. Both calls are idempotent."""

    backend: str = "unknown"

    def __init__(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if not self._connected:
            self._connect()
            self._connected = True

    def disconnect(self) -> None:
        if self._connected:
            try:
                self._disconnect()
            finally:
                self._connected = False

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.disconnect()

    def _require_connected(self, operation: str) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(
                f"{type(self).__name__}.{operation}() called while disconnected; call connect() first "
                f"or use the device as a context manager"
            )

    def _unsupported(self, operation: str, why: str = "") -> UnsupportedOperationError:
        return UnsupportedOperationError(self.backend, f"{type(self).__name__}.{operation}", why)

    def _connect(self) -> None:  # noqa: B027 - optional hook
        """Open the device. Default: nothing to open (a part of a simulation)."""

    def _disconnect(self) -> None:  # noqa: B027 - optional hook
        """Close the device. Default: nothing to close."""


class Arm(Device):
    """A torque-controlled arm. Torque commands exclude gravity: the robot (or backend) adds g(q)."""

    @property
    @abc.abstractmethod
    def spec(self) -> RobotSpec:
        """Joint and torque limits, frames, cameras; available before connecting."""

    def read(self) -> ArmState:
        """Latest state. In simulation this does not advance time."""
        if not self._connected:
            self._require_connected("read")
        return self._read()

    def write(self, tau: np.ndarray) -> np.ndarray:
        """Command joint torques (gravity excluded) and return the torques actually applied.

        Non-finite or wrongly shaped commands raise `UnsafeCommandError` and nothing is applied.
        Torques beyond `spec.tau_max` are clipped; the clipped vector is what is applied and
        returned (a fresh array). In simulation, `write` advances physics by one control period.

        Hot path (1 kHz): the checks run on the command's Python floats (one `tolist`: a sum for
        NaN/inf, one comparison per joint), and an in-limits command is applied as a copy; the
        clipped vector is built only when a joint is out of limits. A chain of numpy calls
        (asarray, dot, maximum, minimum) costs several us here, right after a physics step has
        evicted the caches. Same acceptance as before: NaN, inf and magnitudes whose sum of
        squares overflows are rejected, anything else is clipped.
        """
        if not self._connected:
            self._require_connected("write")
        if type(tau) is not np.ndarray or tau.dtype.char != "d":
            tau = np.asarray(tau, dtype=np.float64)
        hi, shape = self._torque_limits
        if tau.shape != shape:
            raise UnsafeCommandError(f"torque command must have shape {shape}, got {tau.shape}; nothing applied")
        v = tau.tolist()
        if not math.isfinite(sum(v)):  # NaN or inf anywhere (inf - inf is NaN; overflow also fails)
            raise UnsafeCommandError(f"torque command contains NaN or inf: {tau!r}; nothing applied")
        for x, m in zip(v, hi, strict=False):  # equal lengths: the shape was checked
            if x > m or x < -m:  # clip (rare), after the overflow check the sum of squares always was
                if not math.isfinite(sum([y * y for y in v])):  # absurd magnitudes (> ~1e154) are rejected
                    raise UnsafeCommandError(f"torque command overflows: {tau!r}; nothing applied")
                applied = np.array([m if x > m else (-m if x < -m else x) for x, m in zip(v, hi, strict=False)])
                break
        else:
            applied = tau.copy()
        self._write(applied)
        return applied

    @functools.cached_property
    def _torque_limits(self) -> tuple[list[float], tuple[int, ...]]:
        """(tau_max as floats, its shape), resolved once: the spec is immutable."""
        hi = np.array(self.spec.tau_max, dtype=np.float64)
        return hi.tolist(), hi.shape

    @abc.abstractmethod
    def _read(self) -> ArmState: ...

    @abc.abstractmethod
    def _write(self, tau: np.ndarray) -> None:
        """Apply an already validated and clipped torque; in simulation, step one control period."""


class Gripper(Device):
    """A parallel gripper driven by width commands with a force limit. Commands never block."""

    @property
    @abc.abstractmethod
    def spec(self) -> GripperSpec: ...

    def read(self) -> GripperState:
        self._require_connected("read")
        return self._read()

    def command(self, cmd: GripperCommand) -> None:
        """Start moving toward `cmd.width`; width, speed and force are clipped to the spec."""
        self._require_connected("command")
        if not isinstance(cmd, GripperCommand):
            raise TypeError(f"expected GripperCommand, got {type(cmd).__name__}")
        s = self.spec
        self._command(
            GripperCommand(
                width=min(cmd.width, s.max_width), speed=min(cmd.speed, s.max_speed), force=min(cmd.force, s.max_force)
            )
        )

    def open(self) -> None:
        self.command(GripperCommand(width=self.spec.max_width))

    def close(self, force: float = 40.0) -> None:
        self.command(GripperCommand(width=0.0, force=force))

    @abc.abstractmethod
    def _read(self) -> GripperState: ...

    @abc.abstractmethod
    def _command(self, cmd: GripperCommand) -> None: ...


class ForceTorqueSensor(Device):
    """Reports `F_ext` at the TCP in the base frame (see `Wrench`), tool weight compensated."""

    def read(self) -> Wrench:
        self._require_connected("read")
        return self._read()

    def tare(self) -> None:
        """Zero the sensor at the current load (bias). Backends that cannot, say so."""
        self._require_connected("tare")
        self._tare()

    def _tare(self) -> None:
        raise self._unsupported("tare")

    @abc.abstractmethod
    def _read(self) -> Wrench: ...


class Camera(Device):
    """An RGB camera. `read` returns the latest frame and never blocks the control loop."""

    @property
    @abc.abstractmethod
    def spec(self) -> CameraSpec: ...

    def read(self) -> CameraFrame:
        self._require_connected("read")
        return self._read()

    @abc.abstractmethod
    def _read(self) -> CameraFrame: ...


class TeleopDevice(Device):
    """A human input device: a 6-DoF pose plus clutch, trigger and episode buttons."""

    def read(self) -> TeleopSample | None:
        """Latest sample, or None if the device has produced nothing yet."""
        self._require_connected("read")
        return self._read()

    @abc.abstractmethod
    def _read(self) -> TeleopSample | None: ...


class Robot(Device):
    """One arm, an optional gripper, an F/T sensor, named cameras, and the backend clock.

    Connecting the robot connects every part; disconnecting disconnects them in reverse order.
    `has_physics` is True for simulators with contact and dynamics (the conformance suite runs
    its physics checks only there).
    """

    has_physics: bool = False

    def __init__(
        self,
        arm: Arm,
        ft: ForceTorqueSensor,
        gripper: Gripper | None = None,
        cameras: Mapping[str, Camera] | None = None,
    ) -> None:
        super().__init__()
        self.arm = arm
        self.ft = ft
        self.gripper = gripper
        self._cameras: dict[str, Camera] = dict(cameras or {})

    @property
    def cameras(self) -> Mapping[str, Camera]:
        return MappingProxyType(self._cameras)

    @property
    def spec(self) -> RobotSpec:
        return self.arm.spec

    @property
    def control_period(self) -> float:
        return self.spec.control_period

    @property
    def scene(self) -> Scene | None:
        """The engine-neutral scene this robot stands in, or None on hardware."""
        return None

    def _parts(self) -> list[Device]:
        parts: list[Device] = [self.arm, self.ft]
        if self.gripper is not None:
            parts.append(self.gripper)
        parts.extend(self._cameras.values())
        return parts

    def connect(self) -> None:
        if self._connected:
            return
        self._connect()
        done: list[Device] = []
        try:
            for part in self._parts():
                part.connect()
                done.append(part)
        except BaseException:
            for part in reversed(done):
                part.disconnect()
            self._disconnect()
            raise
        self._connected = True

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            for part in reversed(self._parts()):
                part.disconnect()
        finally:
            try:
                self._disconnect()
            finally:
                self._connected = False

    def now(self) -> float:
        """The backend clock, in seconds (sim time in simulation)."""
        self._require_connected("now")
        return self._now()

    def reset(self, seed: int | None = None) -> None:
        """Put the robot and scene in their initial state; seeded resets are deterministic."""
        self._require_connected("reset")
        self._reset(seed)

    def task_state(self) -> dict[str, Any]:
        """Observable task quantities (e.g. `erased_fraction`, `plug_inserted`)."""
        self._require_connected("task_state")
        return self._task_state()

    def object_pose(self, name: str) -> Pose:
        """Pose of scene object `name` in the base frame: what a person watching the scene sees
        (scripted operators use it). Simulated robots only; unknown names raise KeyError."""
        self._require_connected("object_pose")
        return self._object_pose(name)

    def scene_snapshot(self) -> SceneSnapshot:
        """The state a renderer needs to draw the scene now (simulated robots only): what the
        controller hands to camera processes and render workers."""
        self._require_connected("scene_snapshot")
        return self._scene_snapshot()

    def show_snapshot(self, snapshot: SceneSnapshot) -> None:
        """Pose the scene as `snapshot` says, for rendering only (no physics is stepped; the
        next `arm.write` would continue from this pose). Simulated robots only."""
        self._require_connected("show_snapshot")
        self._show_snapshot(snapshot)

    def _scene_snapshot(self) -> SceneSnapshot:
        raise self._unsupported("scene_snapshot", "only simulated robots have a scene to render from a snapshot")

    def _show_snapshot(self, snapshot: SceneSnapshot) -> None:
        raise self._unsupported("show_snapshot", "only simulated robots have a scene to render from a snapshot")

    def _reset(self, seed: int | None) -> None:
        raise self._unsupported("reset", "only simulated robots can be reset")

    def _object_pose(self, name: str) -> Pose:
        raise self._unsupported("object_pose", "only simulated robots can see scene objects")

    def _task_state(self) -> dict[str, Any]:
        return {}

    @abc.abstractmethod
    def _now(self) -> float: ...
