"""The simulation one `MujocoRobot` owns: model, data, the control-period step, reset and task state.

Stepping uses the split `mj_step2` / `mj_step1` order: a write applies the command and integrates
(`mj_step2`), then `mj_step1` computes positions, velocities and position/velocity sensors for
the new state. So every read after a write sees kinematics consistent with `qpos`, with no extra
`mj_forward`. Force-like quantities (F/T, contact forces, applied torques) are those of the last
physics step.

Hot path: the numpy views and indices of `MjData` the per-tick reads and writes touch are made
once per compiled model (`_views`): `MjData` arrays never move for the life of the `MjData`, and
every `data.<field>` access otherwise builds a new array object (~0.3-0.5 us each). The model's
sensors (builder.py) lay out what a read needs in `sensordata`: the arm block is one gather
(`sensordata[index]`, a fresh array) plus the gravity compensation added onto its torque slice,
the F/T reading one contiguous slice's `tolist`. The clock is a Python float kept equal to
`data.time` without reading it (a cold pybind property read costs ~1.5 us in the loop): set from
it on compile and reset, then advanced in `step` by the same float addition MuJoCo's `mj_advance`
makes (`time += opt.timestep` per physics step), so it stays bit-identical. So the clock assumes
only `step` advances the simulation (and `opt.timestep` is left as compiled); `forward()`
resyncs it. Per tick the reads make 3 numpy calls (were ~14) and no `MjData` attribute read.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from impact_hal.backends.contact_models import SocketContacts, StribeckFriction
from impact_hal.backends.simulation import FINGER_OPEN, FingerServo, SimState
from impact_hal.errors import DeviceError
from impact_hal.model import PANDA_HOME
from impact_hal.scene import SceneBody, WipeTracker, build_scene
from impact_hal.types import CameraSpec, GripperCommand, Pose

from .builder import Layout, build_model

__all__ = ["FingerServo", "MujocoSim"]

WIPE_UPDATE_MOVE = 5e-4  # m (and quaternion units): eraser motion that re-runs the wipe tracker


_add = np.add
_step1 = mujoco.mj_step1
_step2 = mujoco.mj_step2


def _wxyz(q: np.ndarray) -> list[float]:
    return [float(q[3]), float(q[0]), float(q[1]), float(q[2])]


def _structure(body: SceneBody) -> tuple[Any, ...]:
    """What must match for a reseed to reuse the compiled model (everything but the body pose)."""
    geoms = tuple((g.kind, g.size, tuple(g.pose.position), tuple(g.pose.quaternion), g.friction) for g in body.geoms)
    return (body.name, body.mass, body.graspable, geoms)


class MujocoSim(SimState):
    """Model + data for one scene, stepped one control period (`substeps` physics steps) at a time."""

    def __init__(
        self,
        scene: str = "empty",
        seed: int = 0,
        control_period: float = 1e-3,
        substeps: int = 1,
        cameras: tuple[CameraSpec, ...] = (),
    ) -> None:
        super().__init__(scene, seed, control_period, substeps, cameras)
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.layout: Layout | None = None
        self._wipe_force = -1
        self._eraser_body = -1
        self._wipe_last: tuple[float, ...] | None = None
        self.hand_weight = (0.0, 0.0, 0.0)  # N, world frame: weight of hand + fingers, for the F/T
        self._arm_index: np.ndarray | None = None  # see arm_block()
        self._tau_slot = slice(14, 21)
        self._gravcomp = np.zeros(7)
        self._ft_view: np.ndarray | None = None  # see ft_raw()
        self._time = 0.0  # data.time as a Python float (see the module doc)
        self._timestep = 1e-3
        self._n_arm = 7
        self._ctrl_arm: np.ndarray | None = None
        self._ctrl = np.zeros(0)
        self._gripper_ctrl = 0
        self._gripper_written = math.nan  # the gripper ctrl last written (step skips rewriting it)
        self._sensordata = np.zeros(0)
        # task physics (contact_models): the felt's Stribeck friction, the socket's spring leaves
        self._felt_friction: np.ndarray | None = None  # view of geom_friction[felt]
        self._eraser_vel: np.ndarray | None = None  # view of the eraser's linear qvel (world)
        self._board_normal = (0.0, 0.0, 1.0)
        self._felt_law: StribeckFriction | None = None
        self._felt_mu = math.nan  # the coefficient last written
        self.socket: SocketContacts | None = None
        self._plug_views: tuple[np.ndarray, ...] = ()  # xpos, xmat, xipos, xfrc_applied of the plug
        self._socket_on = False

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def loaded(self) -> bool:
        return self.model is not None

    def load(self) -> None:
        """Compile the model (once) and reset to the current seed."""
        if self.model is None:
            self._compile()
            self.reset(None)

    def _compile(self) -> None:
        model, layout = build_model(self.scene, self.control_period, self.substeps, self.cameras)
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)  # a diverged sim must fail loudly
        self.model, self.layout = model, layout
        self.data = mujoco.MjData(model)
        self.generation += 1
        wipe = self.scene.wipe
        self.tracker = WipeTracker(wipe) if wipe is not None else None
        self._wipe_force = layout.sensor_wipe + 3 if layout.sensor_wipe is not None else -1
        self._eraser_body = layout.scene_bodies[wipe.eraser] if wipe is not None else -1
        self.hand_weight = tuple((model.body_subtreemass[layout.hand_body] * model.opt.gravity).tolist())
        self._views(model, self.data, layout)

    def _views(self, model: mujoco.MjModel, data: mujoco.MjData, layout: Layout) -> None:
        """The hot path's views of `data` (valid for the life of this `MjData`; see the module doc)."""
        n = layout.n_arm
        self._n_arm = n
        sd = data.sensordata
        a = layout.sensor_arm.start  # joint positions n, velocities n, motor forces n
        t = layout.sensor_tcp.start  # framepos 3, framequat w x y z 4, framelinvel 3, frameangvel 3
        # arm_block() = sensordata[this]: q, dq, motor force (+ gravity compensation, added by
        # arm_block), TCP position, quaternion x y z w, linear and angular velocity
        self._arm_index = np.array(
            [*range(a, a + 3 * n), t, t + 1, t + 2, t + 4, t + 5, t + 6, t + 3, *range(t + 7, t + 13)], dtype=np.intp
        )
        self._tau_slot = slice(2 * n, 3 * n)
        self._gravcomp = data.qfrc_gravcomp[layout.arm_qvel]
        f = layout.sensor_ft.start  # force 3, torque 3, then (sensor_ft_frame) axes 9, com 3, pos 3
        self._ft_view = sd[f : layout.sensor_ft_frame.stop]
        self._time = float(data.time)
        self._timestep = float(model.opt.timestep)
        self._ctrl = data.ctrl
        self._ctrl_arm = data.ctrl[layout.arm_actuators]
        self._gripper_ctrl = layout.gripper_actuator
        self._sensordata = sd
        self._task_physics(model, data, layout)

    def _task_physics(self, model: mujoco.MjModel, data: mujoco.MjData, layout: Layout) -> None:
        """Views and constants of the per-step contact laws for the current scene (and seed)."""
        wipe, plug = self.scene.wipe, self.scene.plug
        self._felt_friction = self._eraser_vel = None
        if wipe is not None and layout.felt_geom >= 0:
            fb = layout.free_bodies[wipe.eraser]
            self._felt_friction = model.geom_friction[layout.felt_geom]
            self._eraser_vel = data.qvel[fb.qvel_adr : fb.qvel_adr + 3]
            nx, ny, nz = self.scene.body(wipe.board).pose.rotation()[:, 2].tolist()
            self._board_normal = (nx, ny, nz)
            self._felt_law = wipe.felt_friction
            self._felt_mu = math.nan
        self.socket = None
        self._plug_views = ()
        self._socket_on = False
        if plug is not None:
            self.socket = self.socket_contacts(float(model.opt.timestep), explicit_friction=False)
            b = layout.scene_bodies[plug.plug]
            z_dof = layout.free_bodies[plug.plug].qvel_adr + 2
            # the leaves' axial friction: MuJoCo's own dry friction (frictionloss) on the plug's
            # vertical dof, a constraint that sticks, instead of an explicit stick spring (that one
            # rings with the arm's mass when the plug is held; the pins are within 10 deg of vertical)
            self._plug_views = (
                data.xpos[b],
                data.xmat[b],
                data.xipos[b],
                data.xfrc_applied[b],
                model.dof_frictionloss[z_dof : z_dof + 1],
            )

    def _felt_step(self) -> None:
        """Stribeck law: the felt's friction from its sliding speed over the board, for the next
        contact solve. The felt's geom priority makes its coefficient the pair's (builder.py)."""
        mu = self._felt_law.mu_on_surface(self._eraser_vel.tolist(), self._board_normal)  # type: ignore[union-attr]
        last = self._felt_mu
        if abs(mu - last) > 1e-5 or last != last:
            self._felt_friction[0] = self._felt_mu = mu  # type: ignore[index]

    def _socket_step(self) -> None:
        """The socket's spring leaves: their wrench on the plug for the next physics step."""
        socket = self.socket
        xpos, xmat, xipos, xfrc, frictionloss = self._plug_views
        x, y, z = xpos.tolist()
        if not socket.near(x, y, z):  # type: ignore[union-attr]
            if self._socket_on:
                xfrc[:] = 0.0
                frictionloss[0] = 0.0
                self._socket_on = False
                socket.reset()  # type: ignore[union-attr]
            return
        w = socket.wrench([x, y, z], xmat.tolist(), xipos.tolist())  # type: ignore[union-attr]
        if w is None:
            if self._socket_on:
                xfrc[:] = 0.0
                frictionloss[0] = 0.0
                self._socket_on = False
            return
        xfrc[:] = w
        frictionloss[0] = socket.friction_limit  # type: ignore[union-attr]
        self._socket_on = True

    def require(self) -> tuple[mujoco.MjModel, mujoco.MjData, Layout]:
        if self.model is None or self.data is None or self.layout is None:
            raise DeviceError("mujoco backend: the simulation is not loaded; connect() the robot first")
        return self.model, self.data, self.layout

    def reseed(self, seed: int) -> None:
        """Rebuild the task variation for `seed`: move fixed bodies and free-body start poses in the
        compiled model when only poses changed (the usual case), else recompile."""
        scene = build_scene(self.scene_name, seed)
        same = len(scene.bodies) == len(self.scene.bodies) and all(
            _structure(a) == _structure(b) for a, b in zip(scene.bodies, self.scene.bodies, strict=True)
        )
        self.scene, self.seed = scene, int(seed)
        if self.model is None:
            return
        if not same:
            self._compile()
            return
        model, _, layout = self.require()
        for body in scene.bodies:
            if body.fixed:
                bid = layout.scene_bodies[body.name]
                model.body_pos[bid] = body.pose.position
                model.body_quat[bid] = _wxyz(body.pose.quaternion)
        if scene.wipe is not None:
            self.tracker = WipeTracker(scene.wipe)
        self._task_physics(model, self.data, layout)  # type: ignore[arg-type]

    def reset(self, seed: int | None) -> None:
        """Arm at home, gripper open, scene bodies at their start poses, time 0. Deterministic."""
        if seed is not None and int(seed) != self.seed:
            self.reseed(int(seed))
        model, data, layout = self.require()
        mujoco.mj_resetData(model, data)
        data.qpos[layout.arm_qpos] = PANDA_HOME
        data.qpos[list(layout.finger_qpos)] = FINGER_OPEN
        for body in self.scene.bodies:
            fb = layout.free_bodies.get(body.name)
            if fb is not None:
                data.qpos[fb.qpos_adr : fb.qpos_adr + 3] = body.pose.position
                data.qpos[fb.qpos_adr + 3 : fb.qpos_adr + 7] = _wxyz(body.pose.quaternion)
        self.gripper = FingerServo()
        self.apply_gripper_command(GripperCommand(width=2 * FINGER_OPEN))
        self.gripper.reference = self.gripper.target
        data.ctrl[layout.gripper_actuator] = self._gripper_written = self.gripper.reference
        if self.tracker is not None:
            self.tracker.reset()
        self._wipe_last = None
        self._felt_mu = math.nan
        if self._felt_friction is not None:
            self._felt_friction[0] = self.scene.wipe.felt_friction.mu_static  # type: ignore[union-attr]
        if self.socket is not None:
            self.socket.reset()
            self._plug_views[4][0] = 0.0
        self._socket_on = False
        mujoco.mj_forward(model, data)
        self._time = float(data.time)

    def forward(self) -> None:
        """Recompute everything derived from qpos/qvel after editing them directly (tests, tools)."""
        model, data, _ = self.require()
        mujoco.mj_forward(model, data)
        self._time = float(data.time)

    # -- hot path ----------------------------------------------------------------------------

    def arm_block(self) -> np.ndarray:
        """A fresh float64 array [q, dq, tau, tcp position, tcp quaternion x y z w, tcp linear and
        angular velocity] of the current state (the layout `ArmState._from_engine` takes), with
        tau = motor force + gravity compensation: one gather from `sensordata` and one add.

        The values are the `MjData` fields' (the sensors copy qpos, qvel, actuator_force), as of
        the last step or `forward()`: edit qpos/qvel directly and call `forward()` before reading."""
        index = self._arm_index
        if index is None:
            self.require()  # raises: not loaded
            raise AssertionError
        block = self._sensordata[index]
        tau = block[self._tau_slot]
        _add(tau, self._gravcomp, tau)
        return block

    def ft_raw(self) -> list[float]:
        """21 Python floats, for the F/T sensor's scalar math: force 3 and torque 3 in the F/T site
        frame, the site's x, y and z axes in the world (the columns of its rotation) 9, the hand
        subtree's centre of mass 3, the site position 3."""
        view = self._ft_view
        if view is None:
            self.require()  # raises: not loaded
            raise AssertionError
        return view.tolist()

    def step(self, tau: np.ndarray) -> None:
        """Apply arm torques (gravity excluded) and advance exactly one control period."""
        model, data, ctrl_arm = self.model, self.data, self._ctrl_arm
        if model is None or data is None or ctrl_arm is None:
            raise DeviceError("mujoco backend: the simulation is not loaded; connect() the robot first")
        ctrl_arm[:] = tau
        servo = self.gripper
        if servo.reference != servo.target or servo.reference != self._gripper_written:
            servo.advance(self.control_period)
            self._gripper_written = ref = servo.reference
            self._ctrl[self._gripper_ctrl] = ref
        dt = self._timestep
        felt, socket = self._felt_friction is not None, self.socket is not None
        if socket:
            self._socket_step()
        _step2(model, data)
        t = self._time + dt  # mj_step2 advances data.time by exactly this addition
        if self.substeps > 1:
            for _ in range(self.substeps - 1):
                if felt:
                    self._felt_step()
                _step1(model, data)
                if socket:
                    self._socket_step()
                _step2(model, data)
                t += dt
        if felt:
            self._felt_step()
        _step1(model, data)
        self._time = t
        if self._wipe_force >= 0:
            self._update_wipe(data)

    def _update_wipe(self, data: mujoco.MjData) -> None:
        """Feed the tracker the eraser pose while it presses on the board hard enough.

        The tracker is only re-run once the eraser has moved (WIPE_UPDATE_MOVE in x/y/quaternion)
        since its last update during this contact: erasure only grows, so re-running at the same
        pose changes nothing, and this keeps a pressing eraser cheap at 1 kHz.
        """
        tracker = self.tracker
        force = self._sensordata.item(self._wipe_force)  # a Python float, no numpy scalar
        if tracker is None or force < tracker.task.force_threshold:
            self._wipe_last = None
            return
        b = self._eraser_body
        x, y, z = data.xpos[b].tolist()
        qw, qx, qy, qz = data.xquat[b].tolist()
        last = self._wipe_last
        tol = WIPE_UPDATE_MOVE
        if (
            last is not None
            and abs(x - last[0]) < tol
            and abs(y - last[1]) < tol
            and abs(qz - last[2]) < tol
            and abs(qx - last[3]) < tol
            and abs(qy - last[4]) < tol
        ):
            return
        self._wipe_last = (x, y, qz, qx, qy)
        tracker.update(Pose(np.array([x, y, z]), np.array([qx, qy, qz, qw])), force)

    def apply_gripper_command(self, cmd: GripperCommand) -> None:
        model, _, layout = self.require()
        self.gripper.command(cmd)
        model.actuator_forcerange[layout.gripper_actuator] = (-cmd.force, cmd.force)

    def finger_reading(self) -> tuple[float, float, float]:
        """(width, velocity, squeeze force) of the fingers: total opening, its rate, minus the
        servo's actuator force."""
        data, lay = self.data, self.layout
        if data is None or lay is None:
            self.require()  # raises: not loaded
            raise AssertionError
        i, j = lay.finger_qpos
        vi, vj = lay.finger_qvel
        width = max(0.0, float(data.qpos[i] + data.qpos[j]))
        return width, float(data.qvel[vi] + data.qvel[vj]), -float(data.actuator_force[lay.gripper_actuator])

    @property
    def time(self) -> float:
        """Simulated seconds (MuJoCo's `data.time`, cached as a float; 0 before loading)."""
        return self._time

    @property
    def n_arm(self) -> int:
        """Number of arm joints (7)."""
        return self._n_arm

    # -- task state --------------------------------------------------------------------------

    def eraser_board_force(self) -> float:
        """Normal force (N) between the eraser felt and the board in the last step; 0 outside wipe."""
        if self._wipe_force < 0 or self.data is None:
            return 0.0
        return max(0.0, float(self.data.sensordata[self._wipe_force]))

    def body_frame(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, 3x3 rotation) of scene body `name` in the world (= base) frame."""
        _, data, layout = self.require()
        bid = layout.scene_bodies[name]
        return data.xpos[bid], data.xmat[bid].reshape(3, 3)

    # -- model queries (tests, conformance, tools) -------------------------------------------

    def set_arm(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Teleport the arm (and zero or set its velocity), then recompute the derived quantities."""
        _, data, layout = self.require()
        data.qpos[layout.arm_qpos] = q
        data.qvel[layout.arm_qvel] = 0.0 if dq is None else dq
        self.forward()

    def mass_matrix(self) -> np.ndarray:
        """The arm block (7x7) of MuJoCo's joint-space inertia at the current state."""
        model, data, layout = self.require()
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        return full[layout.arm_qvel, layout.arm_qvel].copy()

    def gravity(self) -> np.ndarray:
        """g(q) of the arm joints, what the backend's gravity compensation supplies."""
        _, data, layout = self.require()
        return data.qfrc_gravcomp[layout.arm_qvel].copy()

    def tcp_jacobian(self) -> np.ndarray:
        """6x7 TCP Jacobian [linear; angular], both in the base frame."""
        model, data, layout = self.require()
        jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jp, jr, layout.tcp_site)
        return np.vstack([jp, jr])[:, layout.arm_qvel]

    def tcp_matrix(self) -> np.ndarray:
        """4x4 TCP transform in the base frame."""
        _, data, layout = self.require()
        t = np.eye(4)
        t[:3, :3] = data.site_xmat[layout.tcp_site].reshape(3, 3)
        t[:3, 3] = data.site_xpos[layout.tcp_site]
        return t

    def body_pose(self, name: str) -> Pose:
        """World (= base) pose of a scene or robot body."""
        model, data, _ = self.require()
        bid = model.body(name).id
        q = data.xquat[bid]
        return Pose(data.xpos[bid], (q[1], q[2], q[3], q[0]))

    def joint_positions(self) -> np.ndarray:
        """The 7 arm joints, then the 2 fingers (a fresh array)."""
        _, data, layout = self.require()
        return np.concatenate([data.qpos[layout.arm_qpos], data.qpos[list(layout.finger_qpos)]])

    def pose_for_render(self, joints: np.ndarray, bodies: dict[str, Pose]) -> None:
        """Write the joints and free-body poses into qpos, then one kinematics pass (what the
        renderer reads: body, geom and camera frames)."""
        model, data, layout = self.require()
        data.qpos[layout.arm_qpos] = joints[:7]
        data.qpos[list(layout.finger_qpos)] = joints[7:9]
        for name, pose in bodies.items():
            adr = layout.free_bodies[name].qpos_adr
            data.qpos[adr : adr + 3] = pose.position
            data.qpos[adr + 3 : adr + 7] = _wxyz(pose.quaternion)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)

    def set_free_body(self, name: str, pose: Pose) -> None:
        """Teleport a free scene body (zero velocity), then recompute the derived quantities."""
        _, data, layout = self.require()
        fb = layout.free_bodies[name]
        data.qpos[fb.qpos_adr : fb.qpos_adr + 3] = pose.position
        data.qpos[fb.qpos_adr + 3 : fb.qpos_adr + 7] = _wxyz(pose.quaternion)
        data.qvel[fb.qvel_adr : fb.qvel_adr + 6] = 0.0
        self.forward()
