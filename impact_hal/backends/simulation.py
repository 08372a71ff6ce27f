"""Engine-neutral pieces the simulated backends (`mujoco`, `pybullet`) share.

Constructor option validation (`SimOptions`), where the named cameras sit (`CAMERA_MOUNTS`) and
their pinhole intrinsics, the Franka Hand drive (`FingerServo`) and its object-detection rule
(`SimGripper`), the plug-insertion rule, the task-state dict, and the constructor and `Robot`
hooks every simulated robot implements the same way (`SimRobot`). Nothing here imports an engine;
each backend keeps its own physics, rendering and model building in its folder.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from impact_hal.backends.contact_models import SocketContacts
from impact_hal.errors import ConfigError, DeviceError, ValidationError
from impact_hal.geometry import look_at, transform
from impact_hal.interfaces import Arm, Camera, ForceTorqueSensor, Gripper, Robot
from impact_hal.model import panda_spec
from impact_hal.scene import Geom, PlugTask, Scene, WipeTracker, build_scene
from impact_hal.types import CameraSpec, GripperCommand, GripperSpec, GripperState, Pose, RobotSpec, SceneSnapshot

__all__ = [
    "CAMERA_MOUNTS",
    "DEFAULT_CAMERAS",
    "FINGER_OPEN",
    "HAND_FRAME",
    "HOLE_HALF",
    "PLUG_XY_TOLERANCE",
    "CameraMount",
    "EngineSim",
    "FingerServo",
    "SimArm",
    "SimDevices",
    "SimGripper",
    "SimOptions",
    "SimRobot",
    "SimState",
    "camera_mount",
    "check_control_period",
    "check_substeps",
    "fovy_intrinsics",
    "geom_volume",
    "plug_insertion",
]

HAND_FRAME = "panda_hand"  # the wrist camera's parent (a MuJoCo body, a PyBullet link)
FINGER_OPEN = 0.04  # m per finger: the URDF's upper limit, 8 cm total opening
HOLE_HALF = 0.0025  # m: half width of the socket holes (scene.py: 4 mm pins + 1 mm clearance)
PLUG_XY_TOLERANCE = 0.0015  # m: a pin tip counts as over its hole within HOLE_HALF + this
DEFAULT_CAMERAS = (CameraSpec("wrist"), CameraSpec("back"))


# -- constructor options ---------------------------------------------------------------------


def check_substeps(backend: str, substeps: Any) -> int:
    """`substeps` as an int >= 1, else ConfigError naming the backend."""
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise ConfigError(f"{backend} backend: substeps must be an integer >= 1, got {substeps!r}")
    return substeps


def check_control_period(backend: str, control_period: Any) -> float:
    """`control_period` as seconds in [1e-5, 0.1], else ConfigError naming the backend."""
    if isinstance(control_period, bool) or not isinstance(control_period, (int, float)):
        raise ConfigError(f"{backend} backend: control_period must be a number of seconds, got {control_period!r}")
    if not 1e-5 <= control_period <= 0.1:
        raise ConfigError(f"{backend} backend: control_period must be in [1e-5, 0.1] s, got {control_period!r}")
    return float(control_period)


@dataclass(frozen=True)
class SimOptions:
    """The validated options every simulated robot takes (the scene name is checked on build)."""

    scene: str
    seed: int
    substeps: int
    control_period: float
    cameras: tuple[CameraSpec, ...]

    @classmethod
    def validate(
        cls,
        backend: str,
        scene: str,
        seed: Any,
        substeps: Any,
        control_period: Any,
        cameras: Any,
    ) -> SimOptions:
        """Check the options, raising ConfigError naming `backend` and the bad value."""
        substeps = check_substeps(backend, substeps)
        control_period = check_control_period(backend, control_period)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ConfigError(f"{backend} backend: seed must be an integer, got {seed!r}")
        cameras = tuple(cameras)
        for cam in cameras:
            if not isinstance(cam, CameraSpec):
                raise ConfigError(f"{backend} backend: cameras must be CameraSpec entries, got {cam!r}")
            camera_mount(backend, cam.name)
        return cls(scene, int(seed), substeps, control_period, cameras)


# -- cameras ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraMount:
    """Where a named camera sits: parent frame (a body / link name, or `world`), eye and target in
    that frame, up hint, vertical field of view (degrees)."""

    parent: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fovy: float

    def rotation(self) -> np.ndarray:
        """3x3 camera rotation in the parent frame, OpenCV axes (x right, y down, z forward)."""
        return look_at(np.array(self.eye), np.array(self.target), np.array(self.up))

    def matrix(self) -> np.ndarray:
        """4x4 camera pose in the parent frame, OpenCV axes."""
        return transform(np.array(self.eye), self.rotation())


CAMERA_MOUNTS: dict[str, CameraMount] = {
    # A RealSense on the hand, 6.5 cm behind its z axis (on the robot side at home), looking down
    # past the fingertips; image top = away from the robot.
    "wrist": CameraMount(HAND_FRAME, (-0.065, 0.0, 0.03), (0.0, 0.0, 0.15), (1.0, 0.0, 0.0), 70.0),
    # The paper's fixed third-person camera, behind and beside the robot, looking at the workspace.
    "back": CameraMount("world", (-0.05, 0.41, 0.56), (0.5, 0.0, 0.05), (0.0, 0.0, 1.0), 58.0),
}


def camera_mount(backend: str, name: str) -> CameraMount:
    """The mount of camera `name`, else ConfigError listing the valid cameras."""
    try:
        return CAMERA_MOUNTS[name]
    except KeyError:
        raise ConfigError(f"{backend} backend has no camera {name!r}; valid cameras: {sorted(CAMERA_MOUNTS)}") from None


def fovy_intrinsics(fovy_deg: float, height: int, width: int, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    """3x3 pinhole K for a vertical field of view: square pixels, principal point at the image
    centre ((W - 1) / 2, (H - 1) / 2: pixel centres at integer coordinates) shifted by (du, dv)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0 + du], [0.0, f, (height - 1) / 2.0 + dv], [0.0, 0.0, 1.0]])


# -- scene geometry --------------------------------------------------------------------------


def geom_volume(g: Geom) -> float:
    """Volume of a scene geom (box half extents, cylinder radius + half height, sphere radius)."""
    if g.kind == "box":
        return 8.0 * g.size[0] * g.size[1] * g.size[2]
    if g.kind == "cylinder":
        return math.pi * g.size[0] ** 2 * 2.0 * g.size[1]
    return 4.0 / 3.0 * math.pi * g.size[0] ** 3


def plug_insertion(task: PlugTask, position: np.ndarray, rotation: np.ndarray) -> tuple[bool, float]:
    """(inserted, depth) for the plug at `position` / `rotation` (3x3, world): depth (m) of the
    shallower pin tip below the socket top, counted only while both tips are over their holes."""
    holes = np.asarray(task.hole_centers)
    spacing = float(np.linalg.norm(holes[1] - holes[0]))
    tips = position + np.outer(np.array([-0.5, 0.5]) * spacing, rotation[:, 1])  # pins at y = -/+ spacing/2
    aligned = all(np.abs(holes - tip[:2]).max(axis=1).min() <= HOLE_HALF + PLUG_XY_TOLERANCE for tip in tips)
    depth = task.socket_top_z - float(tips[:, 2].max())
    depth = max(0.0, depth) if aligned else 0.0
    return depth >= task.insert_depth, depth


# -- gripper ---------------------------------------------------------------------------------


@dataclass
class FingerServo:
    """The Franka Hand drive: the width reference moves toward the commanded width at the commanded
    speed; the engine's force-limited servo tracks it with the commanded force."""

    target: float = 2 * FINGER_OPEN
    reference: float = 2 * FINGER_OPEN
    speed: float = 0.1
    force: float = 40.0

    def command(self, cmd: GripperCommand) -> None:
        self.target, self.speed, self.force = cmd.width, cmd.speed, cmd.force

    def advance(self, dt: float) -> bool:
        """Move the reference one control period toward the target; True if it moved."""
        err = self.target - self.reference
        if err == 0.0:
            return False
        step = self.speed * dt
        self.reference = self.target if abs(err) <= step else self.reference + math.copysign(step, err)
        return True


class EngineSim(Protocol):
    """What the shared devices need of an engine's simulation."""

    scene: Scene
    gripper: FingerServo

    @property
    def time(self) -> float: ...

    def load(self) -> None: ...

    def reset(self, seed: int | None) -> None: ...

    def step(self, tau: np.ndarray) -> None: ...

    def task_state(self) -> dict[str, Any]: ...

    def finger_reading(self) -> tuple[float, float, float]: ...

    def apply_gripper_command(self, cmd: GripperCommand) -> None: ...

    def snapshot(self) -> SceneSnapshot: ...

    def show(self, snapshot: SceneSnapshot) -> None: ...


class SimArm(Arm):
    """The simulated Panda arm's engine-neutral part: `write` steps the simulation one control
    period with the torque; each engine implements `_read`."""

    def __init__(self, sim: EngineSim, spec: RobotSpec) -> None:
        super().__init__()
        self._sim = sim
        self._spec = spec

    @property
    def spec(self) -> RobotSpec:
        return self._spec

    def _connect(self) -> None:
        self._sim.load()

    def _write(self, tau: np.ndarray) -> None:
        self._sim.step(tau)

    def _raise_if_diverged(self, q_sum: float) -> None:
        """After a state failed validation: DeviceError if the joint positions (their sum
        `q_sum`) are not finite, i.e. the simulation diverged and needs a reset."""
        if not math.isfinite(q_sum):
            raise DeviceError(
                f"{self.backend} backend: the simulation diverged (non-finite joint positions); reset() it"
            ) from None


class SimGripper(Gripper):
    """The Franka Hand: two coupled fingers driven by a force-limited width servo.

    `width` is the total opening, `velocity` its rate, `force` the drive force on the fingers
    (positive when squeezing: the motor-current proxy; the engine's `finger_reading`),
    `object_detected` is true when the fingers have stalled on something while closing: well
    above the commanded width, not moving, and squeezing with a good part of the commanded force.
    """

    DETECT_GAP = 0.002  # m: stalled at least this far above the commanded width
    DETECT_MIN_WIDTH = 0.002  # m: an empty close ends below this
    DETECT_MAX_SPEED = 0.005  # m/s
    DETECT_FORCE_FRACTION = 0.25  # of the commanded force

    def __init__(self, sim: EngineSim, spec: GripperSpec) -> None:
        super().__init__()
        self._sim = sim
        self._spec = spec

    @property
    def spec(self) -> GripperSpec:
        return self._spec

    def _connect(self) -> None:
        self._sim.load()

    def _read(self) -> GripperState:
        sim = self._sim
        width, velocity, force = sim.finger_reading()
        servo = sim.gripper
        detected = (
            width > self.DETECT_MIN_WIDTH
            and width - servo.target > self.DETECT_GAP
            and abs(velocity) < self.DETECT_MAX_SPEED
            and force > self.DETECT_FORCE_FRACTION * servo.force
            and servo.force > 0.0
        )
        return GripperState(width, velocity, force, bool(detected), sim.time)

    def _command(self, cmd: GripperCommand) -> None:
        self._sim.apply_gripper_command(cmd)


# -- simulation and robot --------------------------------------------------------------------


class SimState(abc.ABC):
    """The engine-neutral state of one simulation: options, scene, gripper drive, wipe tracker,
    and the task-state dict built from the engine's `eraser_board_force` and `body_frame`."""

    def __init__(
        self,
        scene: str,
        seed: int,
        control_period: float,
        substeps: int,
        cameras: tuple[CameraSpec, ...],
    ) -> None:
        self.scene_name = scene
        self.seed = int(seed)
        self.scene: Scene = build_scene(scene, self.seed)  # raises ConfigError listing the valid scenes
        self.control_period = float(control_period)
        self.substeps = int(substeps)
        self.cameras = tuple(cameras)
        self.generation = 0  # bumped on every rebuild, so renderers and caches know to refresh
        self.gripper = FingerServo()
        self.tracker: WipeTracker | None = None

    @property
    @abc.abstractmethod
    def time(self) -> float:
        """Simulated time (s) since the last reset."""

    @abc.abstractmethod
    def reset(self, seed: int | None) -> None:
        """Arm at home, scene at its start (the variation of `seed`, or the current one), time 0."""

    @abc.abstractmethod
    def eraser_board_force(self) -> float:
        """Normal force (N) between the eraser and the board in the last step; 0 outside wipe."""

    @abc.abstractmethod
    def body_frame(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, 3x3 rotation) of scene body `name` in the world (= base) frame."""

    @abc.abstractmethod
    def body_pose(self, name: str) -> Pose:
        """World (= base) pose of a scene body."""

    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray:
        """The arm's 7 joint positions, then the 2 fingers' (a fresh array)."""

    @abc.abstractmethod
    def pose_for_render(self, joints: np.ndarray, bodies: dict[str, Pose]) -> None:
        """Teleport the arm and fingers to `joints` and each named free body to its pose, and
        update what rendering reads (no physics step, velocities untouched)."""

    @property
    def free_bodies(self) -> tuple[str, ...]:
        """The scene's free (movable) bodies, in the order a `SceneSnapshot` lists them."""
        return tuple(b.name for b in self.scene.bodies if not b.fixed)

    def snapshot(self) -> SceneSnapshot:
        """The state a renderer needs to draw this instant (see `SceneSnapshot`)."""
        rows = np.zeros((len(self.free_bodies), 7))
        for row, name in zip(rows, self.free_bodies, strict=True):
            pose = self.body_pose(name)
            row[:3], row[3:] = pose.position, pose.quaternion
        erased = self.tracker.erased.copy() if self.tracker is not None else np.zeros(0, dtype=bool)
        return SceneSnapshot(self.time, self.seed, self.joint_positions(), rows, erased)  # type: ignore[attr-defined]

    def show(self, snapshot: SceneSnapshot) -> None:
        """Pose this simulation as `snapshot` says, for rendering. Another seed rebuilds the task
        variation first; so does a snapshot that un-erases mark cells (a new episode), because
        an engine may have removed erased marks from its world. A snapshot taken from another
        scene (joint, body or mark counts differ) raises ValidationError."""
        if snapshot.seed != self.seed or (
            self.tracker is not None
            and self.tracker.erased.shape == snapshot.erased.shape
            and bool(np.any(self.tracker.erased & ~snapshot.erased))
        ):
            self.reset(snapshot.seed)
        names = self.free_bodies
        cells = len(self.tracker.erased) if self.tracker is not None else 0
        joints = len(self.joint_positions())
        if (len(snapshot.joints), len(snapshot.bodies), len(snapshot.erased)) != (joints, len(names), cells):
            raise ValidationError(
                f"scene snapshot does not fit scene {self.scene_name!r} (seed {self.seed}): it has "
                f"{len(snapshot.joints)} joints, {len(snapshot.bodies)} free bodies and {len(snapshot.erased)} mark "
                f"cells; this scene has {joints}, {len(names)} and {cells}"
            )
        poses = {n: Pose(row[:3], row[3:]) for n, row in zip(names, snapshot.bodies, strict=True)}
        self.pose_for_render(snapshot.joints, poses)
        if self.tracker is not None:
            self.tracker.erased[:] = snapshot.erased

    def socket_contacts(self, dt: float, explicit_friction: bool = True) -> SocketContacts | None:
        """The socket's spring-leaf law for this scene's plug task, stepped every `dt` s (None
        outside the plug scene); `explicit_friction` False when the engine sticks the pins itself."""
        task = self.scene.plug
        if task is None:
            return None
        (x0, y0), (x1, y1) = np.asarray(task.hole_centers, dtype=float).tolist()
        spacing = math.hypot(x1 - x0, y1 - y0)
        return SocketContacts(task.socket, ((x0, y0), (x1, y1)), task.socket_top_z, spacing, dt, explicit_friction)

    def plug_insertion(self) -> tuple[bool, float]:
        """(inserted, depth): depth (m) of the shallower pin tip below the socket top, counted only
        while both tips are over their holes; (False, 0) outside the plug scene."""
        task = self.scene.plug
        if task is None:
            return False, 0.0
        position, rotation = self.body_frame(task.plug)
        return plug_insertion(task, position, rotation)

    def task_state(self) -> dict[str, Any]:
        """Scene, seed, and the wipe / plug progress where the scene has that task."""
        state: dict[str, Any] = {"scene": self.scene_name, "seed": self.seed}
        if self.tracker is not None:
            state["erased_fraction"] = self.tracker.erased_fraction
            state["eraser_board_force"] = self.eraser_board_force()
            state["ink_erased"] = tuple(self.tracker.erased.tolist())  # per mark cell, WipeTracker order
        if self.scene.plug is not None:
            inserted, depth = self.plug_insertion()
            state["plug_inserted"] = bool(inserted)
            state["insertion_depth"] = float(depth)
        return state


@dataclass(frozen=True)
class SimDevices:
    """The devices of one simulated robot, made by its engine on its simulation."""

    arm: SimArm
    ft: ForceTorqueSensor
    gripper: SimGripper
    cameras: dict[str, Camera]


class SimRobot(Robot):
    """A Franka Panda with the Franka Hand, a flange F/T sensor and cameras, in a simulated scene:
    the constructor and the `Robot` hooks every engine shares, on its `_sim`. An engine makes its
    simulation (`_make_sim`) and its devices on it (`_make_devices`).

    Args:
        scene: `empty`, `wipe` or `plug` (see `impact_hal.scene`).
        seed: task variation (mark shapes, plug start pose); `reset(seed)` changes it.
        substeps: physics steps per control period (timestep = control_period / substeps).
        control_period: seconds advanced by each `arm.write` (1 ms: 1 kHz, as FCI).
        cameras: which cameras to render and at what size (names: `wrist`, `back`).
        render: False skips all rendering work; camera reads then raise.
    """

    has_physics = True
    _sim: EngineSim

    def __init__(
        self,
        scene: str = "empty",
        seed: int = 0,
        substeps: int = 1,
        control_period: float = 1e-3,
        cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS,
        render: bool = True,
    ) -> None:
        opts = SimOptions.validate(self.backend, scene, seed, substeps, control_period, cameras)
        spec = panda_spec(control_period=opts.control_period, cameras=opts.cameras)
        self._sim = self._make_sim(opts, bool(render))
        devices = self._make_devices(spec, bool(render))
        super().__init__(arm=devices.arm, ft=devices.ft, gripper=devices.gripper, cameras=devices.cameras)

    @abc.abstractmethod
    def _make_sim(self, opts: SimOptions, render: bool) -> EngineSim:
        """The engine's simulation of the scene (not loaded yet: connecting loads it)."""

    @abc.abstractmethod
    def _make_devices(self, spec: RobotSpec, render: bool) -> SimDevices:
        """The arm, F/T sensor, gripper and cameras (`spec.cameras`) on `self._sim`."""

    @property
    def scene(self) -> Scene:
        return self._sim.scene

    def _connect(self) -> None:
        self._sim.load()

    def _now(self) -> float:
        return self._sim.time

    def _reset(self, seed: int | None) -> None:
        self._sim.reset(seed)

    def _object_pose(self, name: str) -> Pose:
        bodies = [b.name for b in self._sim.scene.bodies]
        if name not in bodies:
            raise KeyError(f"scene {self._sim.scene.name!r} has no object {name!r}; objects: {bodies}")
        position, rotation = self._sim.body_frame(name)
        return Pose.from_rotation(np.array(position), np.array(rotation))

    def _task_state(self) -> dict[str, Any]:
        return self._sim.task_state()

    def _scene_snapshot(self) -> SceneSnapshot:
        return self._sim.snapshot()

    def _show_snapshot(self, snapshot: SceneSnapshot) -> None:
        self._sim.show(snapshot)
