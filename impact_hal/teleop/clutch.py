"""Clutch mapping: teleop samples -> impedance targets, as the paper's VR interface (Sec. IV-B).

A grip button is a clutch for relative control. On engagement the mapper stores the device
pose ``D0`` and a robot reference ``T0`` (the last target it produced, or the measured TCP
pose on the first engagement, or always when `ClutchConfig.anchor_to_tcp`). While engaged,

    p_target = p_T0 + s R_rd (p_D - p_D0)
    R_target = (R_rd (R_D R_D0^T) R_rd^T)^a R_T0      (rotation about the TCP, base-frame axes)

with ``R_rd`` the device->robot rotation (`ClutchConfig.device_to_robot`), ``s`` the
translation scale and ``a`` the rotation scale. Releasing the clutch pauses target updates
and recording and keeps the last target, so the operator can reposition the hand. The
analog trigger sets the gripper aperture, ``width = max_width (1 - trigger)``; the retain and
discard buttons end the episode (rising edges; discard wins if both rise together).

Targets carry no stiffness: the controller's law chooses k_st during demonstrations.
Deterministic, no I/O, no clock: time comes from the samples (or the caller's `stamp`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from impact_hal import geometry
from impact_hal.types import GripperCommand, ImpedanceTarget, Pose, TeleopSample, Twist

__all__ = [
    "OPENXR_TO_ROBOT",
    "ClutchConfig",
    "ClutchMapper",
    "ClutchOutput",
    "EpisodeEvent",
    "EpisodeOutcome",
]

# An OpenXR / WebXR stage frame (x right, y up, z toward the operator) for an operator who
# faces the robot's +x: forward (-z) -> +x, right (+x) -> -y, up (+y) -> +z.
OPENXR_TO_ROBOT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class EpisodeOutcome(StrEnum):
    """How the operator ended the episode."""

    RETAIN = "retain"
    DISCARD = "discard"


@dataclass(frozen=True, slots=True)
class EpisodeEvent:
    """The operator pressed retain or discard (emitted once per press)."""

    outcome: EpisodeOutcome
    stamp: float

    @property
    def retain(self) -> bool:
        return self.outcome is EpisodeOutcome.RETAIN


def _identity3() -> np.ndarray:
    return np.eye(3)


@dataclass(frozen=True)
class ClutchConfig:
    """How device motion maps to the robot.

    `device_to_robot` rotates device-frame vectors into the robot base frame (a session's
    calibration); `translation_scale` scales hand translation, `rotation_scale` hand rotation
    angle. `max_step` caps how far the target may move in one update (m; a tracking glitch
    then shows as a slow catch-up, never as a jump the controller would reject).
    `gripper_deadband` suppresses new gripper commands for width changes below it (m), so
    trigger noise does not flood the gripper. `twist_smoothing` in [0, 1) is the weight of
    the previous twist estimate (exponential smoothing of the finite difference);
    `max_twist_linear` (m/s) and `max_twist_angular` (rad/s) cap that feed-forward estimate
    (norm scaled down, direction kept), below the controller's hard twist limits (0.9 m/s,
    2.5 rad/s, docs/safety.md): two device samples that arrive a millisecond apart (a burst
    on a loaded machine) would otherwise estimate metres per second and be rejected.
    """

    device_to_robot: np.ndarray = field(default_factory=_identity3)
    translation_scale: float = 1.0
    rotation_scale: float = 1.0
    max_width: float = 0.08
    gripper_speed: float = 0.1
    gripper_force: float = 40.0
    gripper_deadband: float = 5e-4
    max_step: float = 0.05
    anchor_to_tcp: bool = False
    estimate_twist: bool = True
    twist_smoothing: float = 0.5
    max_twist_linear: float = 0.8
    max_twist_angular: float = 2.0

    def __post_init__(self) -> None:
        r = np.array(self.device_to_robot, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0.0:
            raise ValueError("device_to_robot must be a 3x3 rotation matrix (orthonormal, det +1)")
        r.setflags(write=False)
        object.__setattr__(self, "device_to_robot", r)
        for name in ("translation_scale", "max_width", "max_step", "max_twist_linear", "max_twist_angular"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("rotation_scale", "gripper_speed", "gripper_force", "gripper_deadband"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.twist_smoothing < 1.0:
            raise ValueError(f"twist_smoothing must be in [0, 1), got {self.twist_smoothing}")

    @classmethod
    def from_rotation(cls, device_to_robot: np.ndarray, **kwargs: object) -> ClutchConfig:
        """Shorthand: a config with this device->robot rotation."""
        return cls(device_to_robot=np.asarray(device_to_robot, dtype=np.float64), **kwargs)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class ClutchOutput:
    """One update's result: the target to send (None before the first engagement), whether
    this sample is recorded, whether the clutch is engaged, and an episode event if a button rose."""

    target: ImpedanceTarget | None
    recording_active: bool
    engaged: bool
    event: EpisodeEvent | None = None


def _scaled_rotation(r: np.ndarray, scale: float) -> np.ndarray:
    return r if scale == 1.0 else geometry.so3_exp(scale * geometry.so3_log(r))


class ClutchMapper:
    """Relative (clutched) pose mapping, trigger -> gripper, retain/discard edges. See the module doc."""

    def __init__(self, config: ClutchConfig | None = None) -> None:
        self.config = config or ClutchConfig()
        self.reset()

    def reset(self) -> None:
        """Forget references, the last target and button history (a new episode)."""
        self._engaged = False
        self._device_ref: Pose | None = None
        self._robot_ref: Pose | None = None
        self._target: ImpedanceTarget | None = None
        self._gripper: GripperCommand | None = None
        self._prev_retain = False
        self._prev_discard = False
        self._last_stamp: float | None = None
        self._twist = np.zeros(6)
        self.engagements = 0

    def reanchor(self, tcp_pose: Pose) -> None:
        """Re-anchor on the measured TCP (after a controller hold): the last target becomes
        `tcp_pose` at rest and the next engaged sample anchors there, so the next target is
        within the controller's jump limit. Button history and the gripper command are kept, so
        a held retain button does not fire again and a held object is not dropped."""
        if self._target is not None:
            self._target = replace(self._target, pose=tcp_pose, twist=Twist())
        self._twist = np.zeros(6)
        self._engaged = False
        self._device_ref = self._robot_ref = None

    # ---------------------------------------------------------------- queries

    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def recording_active(self) -> bool:
        """True while the clutch is engaged: the recorder stores frames only then."""
        return self._engaged

    @property
    def target(self) -> ImpedanceTarget | None:
        """The last target (kept while the clutch is released)."""
        return self._target

    # ----------------------------------------------------------------- update

    def update(self, sample: TeleopSample, tcp_pose: Pose | None = None, stamp: float | None = None) -> ClutchOutput:
        """Map one sample. `tcp_pose` is the measured TCP (needed for the first engagement, or
        every engagement with `anchor_to_tcp`); `stamp` the target's stamp in the controller's
        clock (defaults to the sample's)."""
        now = float(sample.stamp if stamp is None else stamp)
        event = self._edges(sample, now)
        if sample.clutch and not self._engaged:
            self._engage(sample.pose, tcp_pose)
        elif not sample.clutch and self._engaged:
            self._engaged = False
        pose = self._map(sample.pose) if self._engaged else None
        gripper = self._gripper_command(sample.trigger)
        if pose is not None or self._target is not None:
            self._target = self._make_target(pose, gripper, now)
        self._last_stamp = now
        return ClutchOutput(self._target, self._engaged, self._engaged, event)

    def _edges(self, sample: TeleopSample, now: float) -> EpisodeEvent | None:
        rose_retain = sample.retain and not self._prev_retain
        rose_discard = sample.discard and not self._prev_discard
        self._prev_retain, self._prev_discard = sample.retain, sample.discard
        if rose_discard:  # discard wins when both rise together
            return EpisodeEvent(EpisodeOutcome.DISCARD, now)
        return EpisodeEvent(EpisodeOutcome.RETAIN, now) if rose_retain else None

    def _engage(self, device_pose: Pose, tcp_pose: Pose | None) -> None:
        use_tcp = self.config.anchor_to_tcp or self._target is None
        ref = tcp_pose if use_tcp else self._target.pose  # type: ignore[union-attr]
        if ref is None:  # nothing to anchor to yet: stay released until a TCP pose is given
            return
        self._device_ref, self._robot_ref = device_pose, ref
        self._engaged = True
        self._twist = np.zeros(6)
        self.engagements += 1

    def _map(self, device_pose: Pose) -> Pose:
        cfg = self.config
        d0, t0 = self._device_ref, self._robot_ref
        assert d0 is not None
        assert t0 is not None
        r = cfg.device_to_robot
        position = t0.position + cfg.translation_scale * (r @ (device_pose.position - d0.position))
        delta_dev = device_pose.rotation() @ d0.rotation().T
        delta = _scaled_rotation(r @ delta_dev @ r.T, cfg.rotation_scale)
        rotation = delta @ t0.rotation()
        prev = self._target.pose.position if self._target is not None else None
        if prev is not None:
            step = position - prev
            n = float(np.linalg.norm(step))
            if n > cfg.max_step:
                position = prev + step * (cfg.max_step / n)
        return Pose.from_rotation(position, rotation)

    def _gripper_command(self, trigger: float) -> GripperCommand:
        cfg = self.config
        width = cfg.max_width * (1.0 - trigger)
        last = self._gripper
        if last is not None and abs(last.width - width) < cfg.gripper_deadband and 0.0 < width < cfg.max_width:
            return last
        self._gripper = GripperCommand(width, cfg.gripper_speed, cfg.gripper_force)
        return self._gripper

    def _make_target(self, pose: Pose | None, gripper: GripperCommand, now: float) -> ImpedanceTarget:
        prev = self._target
        if pose is None:  # paused: same pose, zero twist (the gripper still follows the trigger)
            assert prev is not None
            self._twist = np.zeros(6)
            return ImpedanceTarget(prev.pose, now, Twist(), gripper)
        twist = self._estimate_twist(prev.pose if prev is not None else None, pose, now)
        return ImpedanceTarget(pose, now, twist, gripper)

    def _estimate_twist(self, prev: Pose | None, pose: Pose, now: float) -> Twist:
        dt = None if self._last_stamp is None else now - self._last_stamp
        if not self.config.estimate_twist or prev is None or dt is None or dt <= 1e-6:
            return Twist()
        raw = np.concatenate(
            [(pose.position - prev.position) / dt, geometry.so3_log(pose.rotation() @ prev.rotation().T) / dt]
        )
        a = self.config.twist_smoothing
        self._twist = a * self._twist + (1.0 - a) * raw
        if not math.isfinite(float(self._twist @ self._twist)):
            self._twist = np.zeros(6)
        for part, cap in ((slice(0, 3), self.config.max_twist_linear), (slice(3, 6), self.config.max_twist_angular)):
            n = float(np.linalg.norm(self._twist[part]))
            if n > cap:
                self._twist[part] *= cap / n
        return Twist(self._twist[:3], self._twist[3:])
