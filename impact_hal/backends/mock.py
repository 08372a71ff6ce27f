"""A kinematic, dependency-free robot for testing the layers above the backends.

Not a simulator: each joint is a damped unit inertia driven by the commanded torque, so a
controller's torques move the arm in the right direction, and the TCP pose is Pinocchio's FK
of q (the reference model). There is no contact, so the F/T sensor reads a wrench you set, and
the gripper closes on an object only if you place one (`place_object`). Cameras render a
synthetic image that depends on the TCP pose, so "frames change when the arm moves" holds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from impact_hal.geometry import look_at
from impact_hal.interfaces import Arm, Camera, ForceTorqueSensor, Gripper, Robot
from impact_hal.model import RobotModel, default_model, panda_spec
from impact_hal.scene import Scene, build_scene
from impact_hal.types import (
    ArmState,
    CameraFrame,
    CameraSpec,
    GripperCommand,
    GripperSpec,
    GripperState,
    Pose,
    RobotSpec,
    Wrench,
)

BACK_CAMERA_POSITION = (-0.05, 0.41, 0.56)  # the paper's back camera, base frame

__all__ = ["MockArm", "MockCamera", "MockForceTorque", "MockGripper", "MockRobot"]


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0
        self.ticks = 0

    def advance(self, dt: float) -> None:
        self.ticks += 1
        self.t = self.ticks * dt


class MockArm(Arm):
    """Each joint: inertia `inertia`, viscous damping `damping`; q clamps at the limits."""

    backend = "mock"

    def __init__(
        self,
        spec: RobotSpec,
        clock: _Clock,
        model: RobotModel,
        inertia: float = 0.5,
        damping: float = 5.0,
        substeps: int = 1,
    ) -> None:
        super().__init__()
        self.substeps = substeps
        self._spec = spec
        self._clock = clock
        self._model = model
        self.inertia = inertia
        self.damping = damping
        self.q = spec.q_home.copy()
        self.dq = np.zeros(spec.dof)
        self.tau = np.zeros(spec.dof)

    @property
    def spec(self) -> RobotSpec:
        return self._spec

    def reset(self) -> None:
        self.q = self._spec.q_home.copy()
        self.dq[:] = 0.0
        self.tau[:] = 0.0

    def _read(self) -> ArmState:
        kin = self._model.tcp_pose_twist(self.q, self.dq)
        return ArmState._from_engine(np.concatenate([self.q, self.dq, self.tau, kin]), self._spec.dof, self._clock.t)

    def _write(self, tau: np.ndarray) -> None:
        h = self._spec.control_period / self.substeps
        self.tau = tau.copy()
        for _ in range(self.substeps):  # semi-implicit Euler
            self.dq = self.dq + h * (tau - self.damping * self.dq) / self.inertia
            self.q = self.q + h * self.dq
            hit = (self.q < self._spec.q_lower) | (self.q > self._spec.q_upper)
            self.q = np.clip(self.q, self._spec.q_lower, self._spec.q_upper)
            self.dq[hit] = 0.0
        self._clock.advance(self._spec.control_period)


class MockGripper(Gripper):
    """Fingers move at the commanded speed; they stop on a placed object of a given width."""

    backend = "mock"

    def __init__(self, spec: GripperSpec, clock: _Clock) -> None:
        super().__init__()
        self._spec = spec
        self._clock = clock
        self.width = spec.max_width
        self._cmd = GripperCommand(spec.max_width)
        self._last_t = 0.0
        self.object_width: float | None = None

    @property
    def spec(self) -> GripperSpec:
        return self._spec

    def reset(self) -> None:
        self.width = self._spec.max_width
        self._cmd = GripperCommand(self._spec.max_width)
        self._last_t = 0.0

    def _command(self, cmd: GripperCommand) -> None:
        self._advance()
        self._cmd = cmd

    def _advance(self) -> None:
        dt = self._clock.t - self._last_t
        self._last_t = self._clock.t
        goal = self._cmd.width
        if self.object_width is not None and goal < self.object_width <= self.width + 1e-9:
            goal = self.object_width
        step = max(self._cmd.speed, 1e-3) * dt
        self.width += float(np.clip(goal - self.width, -step, step))

    def _read(self) -> GripperState:
        self._advance()
        blocked = self.object_width is not None and self._cmd.width < self.object_width - 1e-4
        holding = blocked and abs(self.width - self.object_width) < 1e-4  # type: ignore[operator]
        force = self._cmd.force if holding else 0.0
        return GripperState(self.width, 0.0, force, bool(holding), self._clock.t)


class MockForceTorque(ForceTorqueSensor):
    """Reads `wrench` (set it in tests) minus the tare bias."""

    backend = "mock"

    def __init__(self, clock: _Clock) -> None:
        super().__init__()
        self._clock = clock
        self.wrench = np.zeros(6)
        self._bias = np.zeros(6)

    def _read(self) -> Wrench:
        w = self.wrench - self._bias
        return Wrench(w[:3], w[3:], self._clock.t)

    def _tare(self) -> None:
        self._bias = self.wrench.copy()


class MockCamera(Camera):
    """A synthetic image: a colour field that shifts with the TCP position, plus a gradient."""

    backend = "mock"

    def __init__(self, spec: CameraSpec, clock: _Clock, arm: MockArm, mount: Pose | None) -> None:
        super().__init__()
        self._spec = spec
        self._clock = clock
        self._arm = arm
        self._mount = mount
        f = 0.5 * spec.height / np.tan(np.radians(58.0) / 2)
        self._k = np.array([[f, 0.0, spec.width / 2], [0.0, f, spec.height / 2], [0.0, 0.0, 1.0]])
        yy, xx = np.mgrid[0 : spec.height, 0 : spec.width]
        self._grad = ((xx + yy) % 256).astype(np.uint8)

    @property
    def spec(self) -> CameraSpec:
        return self._spec

    def _read(self) -> CameraFrame:
        p = self._arm._model.fk(self._arm.q).position
        shift = (p * 1000.0).astype(np.int64)
        img = np.empty((self._spec.height, self._spec.width, 3), dtype=np.uint8)
        for c in range(3):
            img[..., c] = (self._grad.astype(np.int64) + shift[c]) % 256
        extr = self._mount.matrix() if self._mount is not None else self._arm._model.frame_matrix(self._arm.q)
        return CameraFrame(self._spec.name, img, self._k, extr, self._clock.t)


class MockRobot(Robot):
    """The mock bundle. `scene` only describes the world (there is no contact)."""

    backend = "mock"

    def __init__(
        self,
        scene: str = "empty",
        seed: int = 0,
        control_period: float = 1e-3,
        substeps: int = 1,
        cameras: Sequence[CameraSpec] = (CameraSpec("wrist"), CameraSpec("back")),
    ) -> None:
        model = default_model()
        spec = panda_spec(control_period=control_period, cameras=tuple(cameras), gripper=GripperSpec())
        self._spec = spec
        self._clock = _Clock()
        self._scene_name = scene
        self._scene = build_scene(scene, seed)
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be a positive int, got {substeps!r}")
        arm = MockArm(spec, self._clock, model, substeps=substeps)
        eye = np.array(BACK_CAMERA_POSITION)
        back = Pose.from_rotation(eye, look_at(eye, np.array([0.5, 0.0, 0.05])))
        cams = {c.name: MockCamera(c, self._clock, arm, None if c.name == "wrist" else back) for c in cameras}
        self._mock_arm = arm
        self._mock_gripper = MockGripper(GripperSpec(), self._clock)
        super().__init__(arm, MockForceTorque(self._clock), self._mock_gripper, cams)

    @property
    def scene(self) -> Scene:
        return self._scene

    def _now(self) -> float:
        return self._clock.t

    def _reset(self, seed: int | None) -> None:
        if seed is not None:
            self._scene = build_scene(self._scene_name, seed)
        self._clock.t = 0.0
        self._clock.ticks = 0
        self._mock_arm.reset()
        self._mock_gripper.reset()
