"""The simulation one `PyBulletRobot` owns: its DIRECT-mode client, the control-period step, reset and
task state.

Every call names this simulation's `physicsClientId`, so several robots can live in one process.
The arm is torque controlled: the default velocity motors are disabled (force 0) once, then each
physics step applies `tau + g(q)` with TORQUE_CONTROL, `g(q)` from `calculateInverseDynamics` at
zero velocity and acceleration (the commands exclude gravity, as on FCI). The joint state is read
once per physics step into preallocated arrays; it serves both the next step's gravity
compensation and `read()`.

`reset` is `resetSimulation` plus a full rebuild (about 10 ms): Bullet's broadphase, contact caches
and warm starts then start from nothing, so equal seeds give bit-identical trajectories.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import pkgutil
from collections.abc import Iterator
from typing import Any

import numpy as np
import pybullet as pb

from impact_hal.backends.contact_models import SocketContacts, StribeckFriction
from impact_hal.backends.simulation import FINGER_OPEN, FingerServo, SimState
from impact_hal.errors import DeviceError
from impact_hal.geometry import quat_to_matrix
from impact_hal.model import PANDA_HOME
from impact_hal.scene import WipeTracker, build_scene
from impact_hal.types import CameraSpec, GripperCommand, Pose

from .builder import Layout, body_pose, build_world, bullet_friction

__all__ = ["RENDERER_ENV", "FingerServo", "PyBulletSim"]

log = logging.getLogger(__name__)

RENDERER_ENV = "IMPACT_PYBULLET_RENDERER"  # "egl" | "tiny" | unset (EGL where it loads, else TinyRenderer)
GRAVITY = (0.0, 0.0, -9.81)
FINGER_KP = 0.1  # PyBullet position-motor gains (fraction of the position error closed per step)
FINGER_KD = 1.0
SOLVER_ITERATIONS = 50
HIDDEN = (0.0, 0.0, -10.0)  # where erased mark cells go


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level prints (the EGL plugin's banner) on file descriptor 1."""
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class PyBulletSim(SimState):
    """One PyBullet DIRECT client with the Panda and a scene, stepped one control period at a time."""

    def __init__(
        self,
        scene: str = "empty",
        seed: int = 0,
        control_period: float = 1e-3,
        substeps: int = 1,
        cameras: tuple[CameraSpec, ...] = (),
        render: bool = True,
    ) -> None:
        super().__init__(scene, seed, control_period, substeps, cameras)
        self.render = bool(render)
        self.client = -1
        self.layout: Layout | None = None
        self.renderer = "none"  # "egl" | "tiny" | "none" (render=False)
        self.ticks = 0
        self.last_wipe_force = 0.0
        n = 9  # movable joints: 7 arm, 2 fingers
        self._zeros = [0.0] * n
        # (position, velocity, reaction, applied motor torque) of every movable joint, read once
        # per physics step; positions also as a list, the next step's gravity-compensation input.
        self._states: tuple[Any, ...] = ((0.0, 0.0, (), 0.0),) * n
        self._q_list: list[float] = [0.0] * n
        self._state_joints: list[int] = []  # movable joints, then the F/T (hand) joint
        self._hand_reaction: tuple[float, ...] = (0.0,) * 6
        self._tau: list[float] = [0.0] * 7  # command + gravity compensation, last physics step
        self._tcp_in_hand = np.eye(4)
        self._tcp_offset = (0.0, 0.0, 0.0)
        self._hidden_marks = np.zeros(0, dtype=bool)
        self._eraser = -1
        self._board = -1
        # task physics (contact_models): the felt's Stribeck friction, the socket's spring leaves
        self._felt_link = -1
        self._felt_scale = 1.0  # Bullet multiplies the pair's coefficients: felt stores mu / board's
        self._felt_mu = math.nan
        self._felt_law: StribeckFriction | None = None
        self._board_normal = (0.0, 0.0, 1.0)
        self.socket: SocketContacts | None = None
        self._plug = -1

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def loaded(self) -> bool:
        return self.layout is not None

    def load(self) -> None:
        """Open the client and build the world (once), then reset to the current seed."""
        if self.client < 0:
            self.client = pb.connect(pb.DIRECT)
            if self.client < 0:
                raise DeviceError("pybullet backend: could not open a DIRECT physics client")
            self.renderer = self._load_renderer() if self.render else "none"
        if self.layout is None:
            self.reset(None)

    def close(self) -> None:
        if self.client >= 0:
            with contextlib.suppress(pb.error):
                pb.disconnect(physicsClientId=self.client)
        self.client = -1
        self.layout = None

    def _load_renderer(self) -> str:
        """EGL (hardware OpenGL, headless) where its plugin loads, else TinyRenderer (CPU)."""
        choice = os.environ.get(RENDERER_ENV, "").strip().lower()
        if choice not in ("", "egl", "tiny"):
            log.warning("%s=%r is not 'egl' or 'tiny'; choosing automatically", RENDERER_ENV, choice)
            choice = ""
        if choice != "tiny":
            loader = pkgutil.get_loader("eglRenderer")
            plugin = -1
            if loader is not None:
                with _quiet_stdout():
                    plugin = pb.loadPlugin(loader.get_filename(), "_eglRendererPlugin", physicsClientId=self.client)  # type: ignore[attr-defined]
            if plugin >= 0:
                log.info("pybullet backend: rendering with the EGL plugin (ER_BULLET_HARDWARE_OPENGL)")
                return "egl"
            log.info("pybullet backend: EGL renderer plugin did not load; using TinyRenderer")
        else:
            log.info("pybullet backend: rendering with TinyRenderer (%s=tiny)", RENDERER_ENV)
        return "tiny"

    def require(self) -> tuple[int, Layout]:
        if self.layout is None or self.client < 0:
            raise DeviceError("pybullet backend: the simulation is not loaded; connect() the robot first")
        return self.client, self.layout

    def _build(self) -> Layout:
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(*GRAVITY, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.control_period / self.substeps,
            numSubSteps=0,
            numSolverIterations=SOLVER_ITERATIONS,
            deterministicOverlappingPairs=1,
            enableConeFriction=1,  # the default, stated: implicit friction cones, not pyramids
            physicsClientId=c,
        )
        layout = build_world(c, self.scene, self.cameras, self.render)
        robot = layout.robot
        # Disable the default velocity motors (they hold every joint with a finite force), so the
        # arm only feels what TORQUE_CONTROL applies.
        pb.setJointMotorControlArray(
            robot, list(layout.arm_joints), pb.VELOCITY_CONTROL, forces=[0.0] * 7, physicsClientId=c
        )
        pb.enableJointForceTorqueSensor(robot, layout.hand_joint, True, physicsClientId=c)
        self._state_joints = [*layout.movable, layout.hand_joint]
        # Couple the fingers (the URDF's mimic joint; PyBullet ignores <mimic>): q2 = q1.
        gear = pb.createConstraint(
            robot,
            layout.finger_joints[0],
            robot,
            layout.finger_joints[1],
            pb.JOINT_GEAR,
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            physicsClientId=c,
        )
        pb.changeConstraint(gear, gearRatio=-1.0, erp=0.1, maxForce=100.0, physicsClientId=c)
        hand = pb.getLinkState(robot, layout.hand_link, computeForwardKinematics=1, physicsClientId=c)
        tcp = pb.getLinkState(robot, layout.tcp_link, computeForwardKinematics=1, physicsClientId=c)
        self._tcp_in_hand = np.linalg.inv(_matrix(hand[4], hand[5])) @ _matrix(tcp[4], tcp[5])
        x, y, z = (float(v) for v in self._tcp_in_hand[:3, 3])
        self._tcp_offset = (x, y, z)
        wipe = self.scene.wipe
        self.tracker = WipeTracker(wipe) if wipe is not None else None
        if wipe is not None:
            board = self.scene.body(wipe.board)
            self._eraser, self._board = layout.bodies[wipe.eraser].uid, layout.bodies[board.name].uid
        else:
            self._eraser = self._board = -1
        self._felt_link = -1
        if wipe is not None:
            handle = layout.bodies[wipe.eraser]
            self._felt_link = handle.links[wipe.felt]
            board_geom = next(g for g in board.geoms if g.name == "board_surface")
            self._felt_scale = 1.0 / bullet_friction(board_geom.friction)
            self._board_normal = tuple(board.pose.rotation()[:, 2].tolist())  # type: ignore[assignment]
            self._felt_law = wipe.felt_friction
            self._felt_mu = math.nan
        self.socket, self._plug = None, -1
        plug = self.scene.plug
        if plug is not None:
            self.socket = self.socket_contacts(self.control_period / self.substeps)
            self._plug = layout.bodies[plug.plug].uid
        self._hidden_marks = np.zeros(len(layout.marks), dtype=bool)
        self.generation += 1
        return layout

    def _felt_step(self) -> None:
        """Stribeck law: the felt's friction from its sliding speed over the board, for the next step."""
        c = self.client
        v, _ = pb.getBaseVelocity(self._eraser, physicsClientId=c)
        mu = self._felt_law.mu_on_surface(v, self._board_normal)  # type: ignore[union-attr]
        last = self._felt_mu
        if abs(mu - last) > 1e-4 or last != last:
            self._felt_mu = mu
            pb.changeDynamics(self._eraser, self._felt_link, lateralFriction=mu * self._felt_scale, physicsClientId=c)

    def _socket_step(self) -> None:
        """The socket's spring leaves: their wrench on the plug, applied for the next step (Bullet
        clears external forces after each step)."""
        socket, c = self.socket, self.client
        pos, quat = pb.getBasePositionAndOrientation(self._plug, physicsClientId=c)
        if not socket.near(pos[0], pos[1], pos[2]):  # type: ignore[union-attr]
            if socket.engaged:  # type: ignore[union-attr]
                socket.reset()  # type: ignore[union-attr]
            return
        rot = pb.getMatrixFromQuaternion(quat)
        w = socket.wrench(list(pos), list(rot), list(pos))  # type: ignore[union-attr]
        if w is None:
            return
        pb.applyExternalForce(self._plug, -1, w[:3], pos, pb.WORLD_FRAME, physicsClientId=c)
        pb.applyExternalTorque(self._plug, -1, w[3:], pb.WORLD_FRAME, physicsClientId=c)

    def reset(self, seed: int | None) -> None:
        """Arm at home, gripper open, scene bodies at their start poses, time 0. Deterministic:
        the world is rebuilt from scratch."""
        if seed is not None and int(seed) != self.seed:
            self.scene, self.seed = build_scene(self.scene_name, int(seed)), int(seed)
        if self.client < 0:
            return
        self.layout = None
        layout = self._build()
        c, robot = self.client, layout.robot
        for j, v in zip(layout.movable, (*PANDA_HOME, FINGER_OPEN, FINGER_OPEN), strict=True):
            pb.resetJointState(robot, j, float(v), 0.0, physicsClientId=c)
        self.gripper = FingerServo()
        self._drive_fingers(layout)
        self.ticks = 0
        self.last_wipe_force = 0.0
        if self.tracker is not None:
            self.tracker.reset()
        self.layout = layout
        self._read_joints()
        self._tau = list(self.gravity_at(self._q_list))

    # -- hot path ----------------------------------------------------------------------------

    def _read_joints(self) -> None:
        assert self.layout is not None
        states = pb.getJointStates(self.layout.robot, self._state_joints, physicsClientId=self.client)
        self._hand_reaction = states[-1][2]  # the last one is the F/T joint
        self._states = states = states[:-1]  # the movable joints
        self._q_list = [st[0] for st in states]

    def gravity_at(self, q: list[float]) -> tuple[float, ...]:
        """g(q) of the arm joints (fingers at their current positions)."""
        assert self.layout is not None
        g = pb.calculateInverseDynamics(self.layout.robot, q, self._zeros, self._zeros, physicsClientId=self.client)
        return g[:7]

    @property
    def q(self) -> np.ndarray:
        """Positions of the 9 movable joints (arm, then fingers), after the last physics step."""
        return np.array(self._q_list)

    @property
    def dq(self) -> np.ndarray:
        return np.array([st[1] for st in self._states])

    def arm_q(self) -> np.ndarray:
        """The 7 arm joint positions (a fresh array)."""
        return np.array(self._q_list[:7])

    def arm_dq(self) -> np.ndarray:
        states = self._states
        return np.array([states[i][1] for i in range(7)])

    def arm_values(self) -> list[float]:
        """[q (7), dq (7), tau (7)] of the arm after the last physics step, as a fresh list of
        floats (the hot-path read: no numpy)."""
        s0, s1, s2, s3, s4, s5, s6 = self._states[0:7]
        return [
            *self._q_list[0:7],
            *(s0[1], s1[1], s2[1], s3[1], s4[1], s5[1], s6[1]),
            *self._tau,
        ]

    @property
    def hand_reaction_raw(self) -> tuple[float, ...]:
        """The flange-hand joint's reaction 6-vector of the last physics step, read with the joint
        states (one `getJointStates` per step serves the arm, the fingers and the F/T sensor)."""
        return self._hand_reaction

    @property
    def tau(self) -> np.ndarray:
        """Arm motor torques of the last physics step: the command plus gravity compensation."""
        return np.array(self._tau)

    def fingers(self) -> tuple[float, float, float, float, float, float]:
        """(q1, q2, dq1, dq2, f1, f2): finger positions, velocities and applied motor forces."""
        a, b = self._states[7], self._states[8]
        return a[0], b[0], a[1], b[1], a[3], b[3]

    def finger_reading(self) -> tuple[float, float, float]:
        """(width, velocity, squeeze force) of the fingers: total opening, its rate, minus the mean
        finger motor force."""
        self.require()
        a, b = self._states[7], self._states[8]
        return max(0.0, a[0] + b[0]), a[1] + b[1], -0.5 * (a[3] + b[3])

    def _drive_fingers(self, layout: Layout) -> None:
        half = 0.5 * self.gripper.reference
        f = self.gripper.force
        pb.setJointMotorControlArray(
            layout.robot,
            layout.finger_joints,
            pb.POSITION_CONTROL,
            targetPositions=(half, half),
            forces=(f, f),
            positionGains=(FINGER_KP, FINGER_KP),
            velocityGains=(FINGER_KD, FINGER_KD),
            physicsClientId=self.client,
        )

    def step(self, tau: np.ndarray) -> None:
        """Apply arm torques (gravity excluded) and advance exactly one control period."""
        layout, c = self.layout, self.client
        assert layout is not None
        robot, arm = layout.robot, layout.arm_joints
        if self.gripper.advance(self.control_period):
            self._drive_fingers(layout)
        command = tau.tolist()
        for _ in range(self.substeps):
            g = pb.calculateInverseDynamics(robot, self._q_list, self._zeros, self._zeros, physicsClientId=c)
            total = [t + gi for t, gi in zip(command, g, strict=False)]  # g also has the 2 finger entries
            pb.setJointMotorControlArray(robot, arm, pb.TORQUE_CONTROL, forces=total, physicsClientId=c)
            if self._felt_link >= 0:
                self._felt_step()
            if self.socket is not None:
                self._socket_step()
            pb.stepSimulation(physicsClientId=c)
            states = pb.getJointStates(robot, self._state_joints, physicsClientId=c)
            self._hand_reaction = states[-1][2]  # the last one is the F/T joint
            self._states = states = states[:-1]  # the movable joints
            self._q_list = [st[0] for st in states]
            self._tau = total
        self.ticks += 1
        if self.tracker is not None:
            self._update_wipe()

    def _update_wipe(self) -> None:
        contacts = pb.getContactPoints(self._eraser, self._board, physicsClientId=self.client)
        force = 0.0
        for cp in contacts:
            force += cp[9]
        self.last_wipe_force = force
        tracker = self.tracker
        if tracker is not None and force >= tracker.task.force_threshold:
            pos, quat = pb.getBasePositionAndOrientation(self._eraser, physicsClientId=self.client)
            tracker.update(Pose(np.array(pos), np.array(quat)), force)

    def apply_gripper_command(self, cmd: GripperCommand) -> None:
        _, layout = self.require()
        self.gripper.command(cmd)
        self._drive_fingers(layout)

    @property
    def time(self) -> float:
        return self.ticks * self.control_period

    # -- reads -------------------------------------------------------------------------------

    def tcp_state(self) -> tuple[Any, ...]:
        """(position, quaternion xyzw, linear velocity, angular velocity) of the TCP, base frame."""
        _, layout = self.require()
        s = pb.getLinkState(
            layout.robot,
            layout.tcp_link,
            computeLinkVelocity=1,
            computeForwardKinematics=1,
            physicsClientId=self.client,
        )
        return s[4], s[5], s[6], s[7]

    def hand_matrix(self) -> np.ndarray:
        """4x4 pose of the `panda_hand` link frame (the flange, rotated -45 deg) in the base frame."""
        c, layout = self.require()
        s = pb.getLinkState(layout.robot, layout.hand_link, computeForwardKinematics=1, physicsClientId=c)
        return _matrix(s[4], s[5])

    def hand_reaction(self) -> np.ndarray:
        """The raw 6-vector PyBullet reports for the flange-hand joint (see `PyBulletForceTorque`)."""
        c, layout = self.require()
        return np.asarray(pb.getJointState(layout.robot, layout.hand_joint, physicsClientId=c)[2])

    @property
    def tcp_in_hand(self) -> np.ndarray:
        """4x4 pose of the TCP in the hand link frame (from the URDF)."""
        return self._tcp_in_hand

    @property
    def tcp_offset(self) -> tuple[float, float, float]:
        """The TCP position in the hand link frame."""
        return self._tcp_offset

    def sync_marks(self) -> None:
        """Move erased mark cells out of sight (called before rendering)."""
        tracker, layout = self.tracker, self.layout
        if tracker is None or layout is None or not layout.marks:
            return
        newly = tracker.erased & ~self._hidden_marks
        for i in np.flatnonzero(newly):
            pb.resetBasePositionAndOrientation(
                layout.marks[i], HIDDEN, (0.0, 0.0, 0.0, 1.0), physicsClientId=self.client
            )
        self._hidden_marks |= newly

    # -- task state --------------------------------------------------------------------------

    def eraser_board_force(self) -> float:
        """Normal force (N) between the eraser and the board in the last step; 0 outside wipe."""
        return max(0.0, self.last_wipe_force)

    def body_frame(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, 3x3 rotation) of scene body `name` in the world (= base) frame."""
        c, layout = self.require()
        pose = body_pose(c, layout.bodies[name])
        return pose.position, pose.rotation()

    # -- model queries (tests, conformance, tools) -------------------------------------------

    def set_arm(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Teleport the arm (zero or given velocity)."""
        c, layout = self.require()
        vel = np.zeros(7) if dq is None else np.asarray(dq, dtype=float)
        for j, qi, vi in zip(layout.arm_joints, q, vel, strict=True):
            pb.resetJointState(layout.robot, j, float(qi), float(vi), physicsClientId=c)
        self._read_joints()

    def mass_matrix(self) -> np.ndarray:
        """The arm block (7x7) of PyBullet's joint-space inertia at the current state."""
        c, layout = self.require()
        m = np.asarray(pb.calculateMassMatrix(layout.robot, self._q_list, physicsClientId=c))
        return m[:7, :7].copy()

    def gravity(self) -> np.ndarray:
        """g(q) of the arm joints, what the backend's gravity compensation supplies."""
        self.require()
        return self.gravity_at(self._q_list)

    def tcp_jacobian(self) -> np.ndarray:
        """6x7 TCP Jacobian [linear; angular], both in the base frame."""
        c, layout = self.require()
        jl, ja = pb.calculateJacobian(
            layout.robot, layout.tcp_link, [0.0, 0.0, 0.0], self._q_list, self._zeros, self._zeros, physicsClientId=c
        )
        return np.vstack([np.asarray(jl), np.asarray(ja)])[:, :7]

    def tcp_matrix(self) -> np.ndarray:
        """4x4 TCP transform in the base frame."""
        pos, quat, _, _ = self.tcp_state()
        return _matrix(pos, quat)

    def body_pose(self, name: str) -> Pose:
        """World (= base) pose of a scene body."""
        c, layout = self.require()
        return body_pose(c, layout.bodies[name])

    def joint_positions(self) -> np.ndarray:
        """The 7 arm joints, then the 2 fingers (a fresh array)."""
        self.require()
        return np.array(self._q_list)

    def pose_for_render(self, joints: np.ndarray, bodies: dict[str, Pose]) -> None:
        """Reset the movable joints and free bodies to the given poses (zero velocity: this
        client only renders from it)."""
        c, layout = self.require()
        for j, v in zip(layout.movable, joints, strict=True):
            pb.resetJointState(layout.robot, j, float(v), 0.0, physicsClientId=c)
        for name, pose in bodies.items():
            uid = layout.bodies[name].uid
            pb.resetBasePositionAndOrientation(uid, list(pose.position), list(pose.quaternion), physicsClientId=c)
        self._read_joints()

    def set_free_body(self, name: str, pose: Pose) -> None:
        """Teleport a free scene body (zero velocity)."""
        c, layout = self.require()
        uid = layout.bodies[name].uid
        pb.resetBasePositionAndOrientation(uid, list(pose.position), list(pose.quaternion), physicsClientId=c)
        pb.resetBaseVelocity(uid, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=c)


def _matrix(pos: Any, quat: Any) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(np.asarray(quat))
    t[:3, 3] = pos
    return t
