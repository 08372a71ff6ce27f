"""Compile the MuJoCo model: the `example-robot-data` Panda URDF plus one engine-neutral `Scene`.

The URDF is the same file Pinocchio loads. Its visual meshes are COLLADA (.dae), which MuJoCo
cannot read, so they are dropped and the collision STLs are drawn instead. The URDF text is
compiled with `mujoco.MjSpec`, then edited in Python: gravity compensation, joint torque motors,
the gripper drive, sensors, cameras, and the scene bodies built from `impact_hal.scene`.

Nothing here steps physics; `sim.py` does. `Layout` records every id and address the hot path
needs, so the step and the reads are plain slices.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import mujoco
import numpy as np

from impact_hal import geometry
from impact_hal.backends.contact_models import PadCompliance
from impact_hal.backends.simulation import (
    CAMERA_MOUNTS,
    CameraMount,
    camera_mount,
    check_control_period,
    check_substeps,
    geom_volume,
)
from impact_hal.errors import ConfigError
from impact_hal.model import PANDA_ARM_JOINTS, PANDA_FINGER_JOINTS, PANDA_TAU_MAX, find_panda_description
from impact_hal.scene import Scene, SceneBody
from impact_hal.types import CameraSpec

__all__ = [
    "CAMERA_MOUNTS",
    "FINGER_KP",
    "CameraMount",
    "Layout",
    "build_model",
    "build_spec",
    "pad_solimp",
    "pad_solref",
    "panda_mjspec",
]

# Collision filtering (a pair collides when (contype1 & conaffinity2) or (contype2 & conaffinity1)).
# Each geom's contype is its category bit; only free objects list other categories in conaffinity:
#
#                     surfaces  objects  robot  proximal  floor
#   surfaces (fixed)      -        x       x       -        -     table, board, socket, cradle
#   objects (free)        x        x       x       x        x     eraser, plug
#   robot                 x        x       -       -        -     link0, links 4-7, hand, fingers
#   proximal              -        x       -       -        -     links 1-3
#   floor                 -        x       -       -        -     decorative plane 0.75 m down
#
# Robot geoms never collide with each other (no self-collision, as before). Pairs that cannot
# touch are not tested at all (each costs a mesh narrowphase per step, the table being in every
# link's bounding sphere): links 1-3 stay >= 0.11 m above the table top over their whole joint
# range (gridded over q2, q3; the tallest fixed scene body, the socket, is 4.5 cm), so they only
# meet free objects (a held object swung back); the floor lies below the table, out of the arm's
# reach, and only catches objects that fall off. Link0 collides with objects pushed against it
# (never with the fixed scene: MuJoCo skips pairs of bodies that are both welded to the world).
SURFACE_BIT, OBJECT_BIT, ROBOT_BIT, PROXIMAL_BIT, FLOOR_BIT = 1, 2, 4, 8, 16
SURFACE_CONTYPE, SURFACE_CONAFFINITY = SURFACE_BIT, 0
OBJECT_CONTYPE, OBJECT_CONAFFINITY = OBJECT_BIT, SURFACE_BIT | OBJECT_BIT | ROBOT_BIT | PROXIMAL_BIT | FLOOR_BIT
ROBOT_CONTYPE, ROBOT_CONAFFINITY = ROBOT_BIT, SURFACE_BIT
PROXIMAL_CONTYPE, PROXIMAL_CONAFFINITY = PROXIMAL_BIT, 0
FLOOR_CONTYPE, FLOOR_CONAFFINITY = FLOOR_BIT, 0
PROXIMAL_BODIES = ("panda_link1", "panda_link2", "panda_link3")
HIDDEN_GROUP = 5  # sites and helper geoms: not drawn by the default visualisation options

# Contact parameters (measured in tests/test_mujoco_backend.py and the backend report).
# MuJoCo's default contact (solref 20 ms, solimp 0.9-0.95) is far too soft for these light objects
# pressed by the arm: a plug pushed with 20 N sinks 36 mm through the socket, an eraser 0.9 mm into
# the board. 10 ms / 0.95-0.99 keeps both under 0.25 mm. Much stiffer (4 ms / 0.99-0.999) makes
# sliding contacts chatter, so only the finger pads go a bit stiffer. They take precedence over
# any object (a higher geom priority: MuJoCo then uses the pads' solref, solimp, friction and
# condim for the pair instead of mixing both geoms'), so a pinched object is held firmly. Until
# MuJoCo 4.0 this was solmix 100 (a 100:1 weighted mix, solref 5.05 ms instead of 5 ms; friction
# and condim were the pair's maximum, which is the pads' for every scene object); 4.1 removed solmix.
SCENE_SOLREF = (0.01, 1.0)
SCENE_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
SCENE_TORSION, SCENE_ROLL = 0.005, 0.0001  # torsional / rolling friction (m) of scene geoms
# A compliant pad (scene `Geom.compliance`, the eraser felt) sets its contacts' solref/solimp (a
# geom priority above the scene's and the finger pads'). With a constant impedance d (solimp d, d)
# and solref (timeconst tc, dampratio 1), MuJoCo's soft contact has, per contact point, the static
# stiffness d^2 k / ((1 - d) invweight) with k = 1 / (d^2 tc^2) and invweight the free body's
# inverse mass (the board is fixed), and box-on-face contact has 4 points: so
# tc = sqrt(4 m / ((1 - d) K)) gives the pad's stiffness K over its face (measured in
# tests/test_task_physics.py; 12 ms for the felt, above the 2-step floor MuJoCo needs). The
# direct form (solref -k, -b) reaches K too, but only at d <= 0.9, where friction goes viscous (a
# stuck pad creeps at 3 mm/s near breakaway, one dragged at 2 cm/s meets 0.8 N instead of mu N =
# 4 N), and at d >= 0.95 it rings at 1 ms. MuJoCo's reference dynamics fix
# the pad's damping (about 20x critical here: no bounce); PyBullet takes the pad's damping ratio.
PAD_IMPEDANCE = 0.99
PAD_CONTACT_POINTS = 4
PAD_PRIORITY = 2  # above the scene (0) and the finger pads (1)
FREE_FRICTION_SOLREF = (0.002, 1.0)
FREE_FRICTION_SOLIMP = (0.999, 0.999, 0.001, 0.5, 2.0)
FINGER_SOLREF = (0.005, 1.0)
FINGER_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
FINGER_PRIORITY = 1  # scene and other robot geoms keep MuJoCo's default 0
FINGER_FRICTION = (1.2, 0.01, 0.0001)  # rubber pads: sliding, torsional (m), rolling (m)
GRASP_CONDIM = 4  # torsional friction, so a pinched object cannot pivot about the finger axis

# Gripper drive: a PD servo on the total opening (tendon q1 + q2), force-limited per command.
FINGER_KP = 8000.0  # N/m: 5 mm of squeeze error saturates a 40 N force limit
FINGER_KV = 40.0  # N s/m, integrated implicitly (implicitfast), about critically damped
FINGER_ARMATURE = 0.05  # kg reflected drive inertia per finger: keeps the 15 g fingers well conditioned

RENDER_SAMPLES = 2  # offscreen multisampling

BASE_BODY = "panda_link0"
FLANGE_BODY = "panda_link8"
HAND_BODY = "panda_hand"
TCP_BODY = "panda_hand_tcp"


@dataclass(frozen=True)
class FreeBody:
    """A free scene body: its name, body id and qpos/qvel addresses."""

    name: str
    body_id: int
    qpos_adr: int
    qvel_adr: int


@dataclass(frozen=True)
class Layout:
    """Ids and addresses into a compiled model, resolved once so the hot path only slices."""

    n_arm: int
    arm_qpos: slice
    arm_qvel: slice
    finger_qpos: tuple[int, int]
    finger_qvel: tuple[int, int]
    arm_actuators: slice
    gripper_actuator: int
    tcp_site: int
    ft_site: int
    hand_body: int
    sensor_arm: slice  # arm joint positions n, velocities n, motor forces n
    sensor_tcp: slice  # framepos 3, framequat 4 (w, x, y, z), framelinvel 3, frameangvel 3
    sensor_ft: slice  # force 3, torque 3, in the ft site frame
    sensor_ft_frame: slice  # right after sensor_ft: ft site x, y, z axes 9, hand subtree com 3, site pos 3
    sensor_wipe: int | None  # contact sensor: found, net force (world) 3
    felt_geom: int  # the eraser felt's geom id (-1 outside wipe): its friction follows the Stribeck law
    cameras: dict[str, int]
    free_bodies: dict[str, FreeBody]
    scene_bodies: dict[str, int]


def _sensor_slice(model: mujoco.MjModel, first: str, last: str) -> slice:
    a, b = model.sensor(first), model.sensor(last)
    return slice(int(a.adr[0]), int(b.adr[0] + b.dim[0]))


def _urdf_text() -> str:
    """The Panda URDF with visuals dropped and mesh paths made loadable by MuJoCo."""
    desc = find_panda_description()
    text = (desc / "urdf" / "panda.urdf").read_text()
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    text = re.sub(r'filename="[^"]*/meshes/collision/([^"/]+)"', r'filename="\1"', text)
    compiler = (
        f'<mujoco><compiler meshdir="{desc / "meshes" / "collision"}" fusestatic="false" '
        'discardvisual="false" balanceinertia="false" strippath="false"/></mujoco>'
    )
    text, n = re.subn(r"(<robot\b[^>]*>)", lambda m: m.group(1) + compiler, text, count=1)
    if n != 1:
        raise ConfigError("Panda URDF has no <robot> element; is the example-robot-data install intact?")
    return text


def panda_mjspec() -> mujoco.MjSpec:
    """The Panda as an MjSpec, from the same URDF Pinocchio loads; no scene, no actuators yet."""
    return mujoco.MjSpec.from_string(_urdf_text())


def _wxyz_from_matrix(r: np.ndarray) -> list[float]:
    """MuJoCo's scalar-first quaternion of a rotation matrix."""
    return list(_wxyz(geometry.matrix_to_quat(r)))


def _mj_camera_quat(mount: CameraMount) -> list[float]:
    """MuJoCo cameras look along their -z with y up: the OpenCV look-at rotation times diag(1, -1, -1)."""
    return _wxyz_from_matrix(mount.rotation() @ np.diag([1.0, -1.0, -1.0]))


def _wxyz(q: np.ndarray) -> tuple[float, float, float, float]:
    """MuJoCo's scalar-first quaternion from our scalar-last (x, y, z, w)."""
    return (float(q[3]), float(q[0]), float(q[1]), float(q[2]))


_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
}


def _add_scene_body(spec: mujoco.MjSpec, body: SceneBody) -> None:
    """One scene body: fixed bodies hang off the world; free ones get a free joint and their mass
    spread over their geoms by volume."""
    b = spec.worldbody.add_body(name=body.name, pos=list(body.pose.position), quat=list(_wxyz(body.pose.quaternion)))
    if not body.fixed:
        joint = b.add_freejoint(name=f"{body.name}_free")
        # dry friction on a free body's dofs (the socket leaves' grip on the plug, sim.py sets it
        # per step) must stick: MuJoCo's default 20 ms / 0.9 lets a plug creep ~1 cm/s under its
        # weight; 2 ms (the 2-step floor) and 0.99 cut that to ~0.1 mm/s
        joint.solref_friction = list(FREE_FRICTION_SOLREF)
        joint.solimp_friction = list(FREE_FRICTION_SOLIMP)
    total = sum(geom_volume(g) for g in body.geoms)
    for i, g in enumerate(body.geoms):
        geom = b.add_geom(
            name=f"{body.name}/{g.name or i}",
            type=_GEOM_TYPES[g.kind],
            size=[*g.size, *([0.0] * (3 - len(g.size)))],
            pos=list(g.pose.position),
            quat=list(_wxyz(g.pose.quaternion)),
            rgba=list(g.rgba),
            friction=[g.friction, SCENE_TORSION, SCENE_ROLL],
            contype=SURFACE_CONTYPE if body.fixed else OBJECT_CONTYPE,
            conaffinity=SURFACE_CONAFFINITY if body.fixed else OBJECT_CONAFFINITY,
            solref=list(SCENE_SOLREF),
            solimp=list(SCENE_SOLIMP),
        )
        if body.mass is not None:
            geom.mass = body.mass * geom_volume(g) / total
        if g.compliance is not None:
            if body.mass is None:
                raise ConfigError(f"scene geom {geom.name!r}: a compliant pad must be on a free body")
            geom.solref, geom.solimp = pad_solref(g.compliance, body.mass), pad_solimp()
            geom.priority = PAD_PRIORITY


def pad_solref(pad: PadCompliance, mass: float) -> list[float]:
    """MuJoCo solref (timeconst, dampratio 1) giving a pad on a free body of `mass` its stiffness."""
    return [math.sqrt(PAD_CONTACT_POINTS * mass / ((1.0 - PAD_IMPEDANCE) * pad.stiffness)), 1.0]


def pad_solimp() -> list[float]:
    """A constant impedance PAD_IMPEDANCE (so the stiffness does not depend on the penetration)."""
    return [PAD_IMPEDANCE, PAD_IMPEDANCE, 0.001, 0.5, 2.0]


def _configure_robot(spec: mujoco.MjSpec) -> None:
    """Gravity compensation, collision filtering, colours, finger contact and drive properties."""
    robot_bodies = [b for b in spec.bodies if b.name.startswith("panda_")]
    for b in robot_bodies:
        b.gravcomp = 1.0  # the backend's g(q): torque commands exclude gravity, as on FCI
        finger = "finger" in b.name
        proximal = b.name in PROXIMAL_BODIES
        for g in b.geoms:
            if proximal:
                g.contype, g.conaffinity = PROXIMAL_CONTYPE, PROXIMAL_CONAFFINITY
            else:
                g.contype, g.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
            g.rgba = [0.25, 0.25, 0.27, 1.0] if finger or b.name == HAND_BODY else [0.92, 0.92, 0.92, 1.0]
            if finger:
                g.friction = list(FINGER_FRICTION)
                g.condim = GRASP_CONDIM
                g.solref = list(FINGER_SOLREF)
                g.solimp = list(FINGER_SOLIMP)
                g.priority = FINGER_PRIORITY
    for name in PANDA_FINGER_JOINTS:
        spec.joint(name).armature = FINGER_ARMATURE
    # The URDF mimic became a joint equality (finger2 = finger1); make it stiff, as the real linkage is.
    for eq in spec.equalities:
        if eq.type == mujoco.mjtEq.mjEQ_JOINT:
            eq.solref = [0.004, 1.0]


def _add_drives(spec: mujoco.MjSpec) -> None:
    """Seven joint torque motors with the Panda limits, and the force-limited finger servo."""
    for name, limit in zip(PANDA_ARM_JOINTS, PANDA_TAU_MAX, strict=True):
        spec.add_actuator(
            name=f"{name}_motor",
            target=name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            gainprm=[1.0] + [0.0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_NONE,
            ctrllimited=1,
            ctrlrange=[-float(limit), float(limit)],
        )
    width = spec.add_tendon(name="finger_width")
    for name in PANDA_FINGER_JOINTS:
        width.wrap_joint(name, 1.0)
    spec.add_actuator(
        name="gripper",
        target="finger_width",
        trntype=mujoco.mjtTrn.mjTRN_TENDON,
        gaintype=mujoco.mjtGain.mjGAIN_FIXED,
        gainprm=[FINGER_KP] + [0.0] * 9,
        biastype=mujoco.mjtBias.mjBIAS_AFFINE,
        biasprm=[0.0, -FINGER_KP, -FINGER_KV] + [0.0] * 7,
        ctrllimited=1,
        ctrlrange=[0.0, 0.08],
        forcelimited=1,
        forcerange=[-70.0, 70.0],
    )


def _add_sensors(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Arm joints and motor forces, TCP pose and twist (world = base frame), the flange-hand
    wrench with the frame it is expressed in, the eraser-board contact.

    The sensors only copy what MuJoCo computes anyway (qpos, qvel, actuator_force, site frames,
    subtree_com), so every value is bit-identical to the `MjData` field. Their point is the
    layout: one `ArmState` read is one gather from `sensordata` (plus the gravity compensation)
    and one F/T read one contiguous slice, instead of a concatenation of many small views.
    """
    sens, obj = mujoco.mjtSensor, mujoco.mjtObj
    for suffix, kind in (("pos", sens.mjSENS_JOINTPOS), ("vel", sens.mjSENS_JOINTVEL)):
        for name in PANDA_ARM_JOINTS:
            spec.add_sensor(name=f"{name}_{suffix}", type=kind, objtype=obj.mjOBJ_JOINT, objname=name)
    for name in PANDA_ARM_JOINTS:  # actuator_force of the arm motors (the applied, clipped command)
        motor = f"{name}_motor"
        spec.add_sensor(name=f"{motor}_force", type=sens.mjSENS_ACTUATORFRC, objtype=obj.mjOBJ_ACTUATOR, objname=motor)
    tcp_body = spec.body(TCP_BODY)
    tcp_body.add_site(name="tcp", group=HIDDEN_GROUP)
    # The F/T sensor measures the interaction between the hand and its parent (the flange). Its
    # site sits on the hand at the TCP, so MuJoCo reports the torque about the TCP directly.
    spec.body(HAND_BODY).add_site(name="ft", pos=list(tcp_body.pos), quat=list(tcp_body.quat), group=HIDDEN_GROUP)
    site = obj.mjOBJ_SITE
    for name, kind in (
        ("tcp_pos", sens.mjSENS_FRAMEPOS),
        ("tcp_quat", sens.mjSENS_FRAMEQUAT),
        ("tcp_linvel", sens.mjSENS_FRAMELINVEL),
        ("tcp_angvel", sens.mjSENS_FRAMEANGVEL),
    ):
        spec.add_sensor(name=name, type=kind, objtype=site, objname="tcp")
    spec.add_sensor(name="ft_force", type=sens.mjSENS_FORCE, objtype=site, objname="ft")
    spec.add_sensor(name="ft_torque", type=sens.mjSENS_TORQUE, objtype=site, objname="ft")
    # right after the wrench: its frame (site x, y, z axes = the columns of site_xmat), the hand
    # subtree's centre of mass and the site position, for the weight compensation (robot.py)
    spec.add_sensor(name="ft_xaxis", type=sens.mjSENS_FRAMEXAXIS, objtype=site, objname="ft")
    spec.add_sensor(name="ft_yaxis", type=sens.mjSENS_FRAMEYAXIS, objtype=site, objname="ft")
    spec.add_sensor(name="ft_zaxis", type=sens.mjSENS_FRAMEZAXIS, objtype=site, objname="ft")
    spec.add_sensor(name="hand_com", type=sens.mjSENS_SUBTREECOM, objtype=obj.mjOBJ_BODY, objname=HAND_BODY)
    spec.add_sensor(name="ft_pos", type=sens.mjSENS_FRAMEPOS, objtype=site, objname="ft")
    if scene.wipe is not None:
        board = scene.body(scene.wipe.board)
        # found + net contact force of the board on the eraser (all its geoms), world frame;
        # intprm = (data fields: found|force, reduce: netforce, num: 1)
        spec.add_sensor(
            name="wipe_contact",
            type=sens.mjSENS_CONTACT,
            objtype=obj.mjOBJ_BODY,
            objname=board.name,
            reftype=obj.mjOBJ_BODY,
            refname=scene.wipe.eraser,
            intprm=[3, 3, 1],
        )


def _add_cameras(spec: mujoco.MjSpec, cameras: tuple[CameraSpec, ...]) -> None:
    for cam in cameras:
        mount = camera_mount("mujoco", cam.name)
        parent = spec.worldbody if mount.parent == "world" else spec.body(mount.parent)
        parent.add_camera(name=cam.name, pos=list(mount.eye), quat=_mj_camera_quat(mount), fovy=mount.fovy)


def _add_environment(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Lights, a floor for looks, visual options and the offscreen buffer size."""
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 0.05],
        pos=[0.0, 0.0, scene.table_top_z - 0.75],
        rgba=[0.35, 0.37, 0.4, 1.0],
        contype=FLOOR_CONTYPE,
        conaffinity=FLOOR_CONAFFINITY,
    )
    # No shadows and light multisampling: with software OpenGL (llvmpipe) shadow maps cost
    # ~100 ms a frame, without them a 240x320 frame renders in a few ms.
    spec.worldbody.add_light(
        name="key", pos=[0.4, -0.6, 1.8], dir=[-0.1, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7], castshadow=False
    )
    spec.worldbody.add_light(
        name="fill", pos=[-0.8, 0.8, 1.5], dir=[0.6, -0.5, -1.0], diffuse=[0.35, 0.35, 0.35], castshadow=False
    )
    spec.visual.quality.offsamples = RENDER_SAMPLES
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.75, 0.8, 0.88],
        rgb2=[0.3, 0.33, 0.38],
        width=64,
        height=64,
    )
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]


def _set_options(spec: mujoco.MjSpec, control_period: float, substeps: int) -> None:
    opt = spec.option
    opt.timestep = control_period / substeps
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    # Elliptic cones with impratio > 1 (MuJoCo's documented remedy for slip): a pinched object
    # creeps far less, and sliding contacts chatter less than with pyramidal cones.
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0  # 30+ makes light objects pressed on thin plates unstable
    opt.iterations = 50
    opt.ls_iterations = 20
    # Sleeping islands (MuJoCo >= 3.3): a free object that has rested (every velocity under
    # sleep_tolerance, 1 mm/s, for mjMINAWAKE = 10 steps) is frozen and skipped (its contacts with
    # fixed bodies and its dynamics) until something awake touches it, its qpos/qvel are set or a
    # force is applied (xfrc_applied): an eraser on the table costs ~9 us of the ~50 us step.
    # Its sensors keep their last values (the eraser-board force of a resting eraser stays its
    # weight). The arm and fingers never sleep: actuated trees get the compiler's "never" policy.
    opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)


def build_spec(
    scene: Scene,
    control_period: float = 1e-3,
    substeps: int = 1,
    cameras: tuple[CameraSpec, ...] = (),
) -> mujoco.MjSpec:
    """The whole editable model: robot, drives, sensors, cameras and scene."""
    substeps = check_substeps("mujoco", substeps)
    control_period = check_control_period("mujoco", control_period)
    spec = panda_mjspec()
    spec.modelname = f"impact_panda_{scene.name}"
    _configure_robot(spec)
    _add_drives(spec)
    _add_sensors(spec, scene)
    _add_cameras(spec, cameras)
    for body in scene.bodies:
        _add_scene_body(spec, body)
    _add_environment(spec, scene)
    _set_options(spec, float(control_period), substeps)
    # The offscreen buffer just fits the largest camera: every frame clears the whole buffer, and
    # at 640x480 for 320x240 cameras that cost ~10% of a frame on llvmpipe (same pixels, tested).
    width = max((c.width for c in cameras), default=640)
    height = max((c.height for c in cameras), default=480)
    spec.visual.global_.offwidth = width
    spec.visual.global_.offheight = height
    return spec


def _layout(model: mujoco.MjModel, scene: Scene, cameras: tuple[CameraSpec, ...]) -> Layout:
    arm_j = [model.joint(n) for n in PANDA_ARM_JOINTS]
    qadr = [int(j.qposadr[0]) for j in arm_j]
    vadr = [int(j.dofadr[0]) for j in arm_j]
    n = len(arm_j)
    if qadr != list(range(qadr[0], qadr[0] + n)) or vadr != list(range(vadr[0], vadr[0] + n)):
        raise RuntimeError("mujoco backend: arm joints are not contiguous in qpos/qvel")
    fingers = [model.joint(nm) for nm in PANDA_FINGER_JOINTS]
    motors = [model.actuator(f"{nm}_motor").id for nm in PANDA_ARM_JOINTS]
    if motors != list(range(motors[0], motors[0] + n)):
        raise RuntimeError("mujoco backend: arm motors are not contiguous")
    sensor_arm = _sensor_slice(model, f"{PANDA_ARM_JOINTS[0]}_pos", f"{PANDA_ARM_JOINTS[-1]}_motor_force")
    sensor_ft = _sensor_slice(model, "ft_force", "ft_torque")
    sensor_ft_frame = _sensor_slice(model, "ft_xaxis", "ft_pos")
    if sensor_arm.stop - sensor_arm.start != 3 * n or sensor_ft_frame != slice(sensor_ft.stop, sensor_ft.stop + 15):
        raise RuntimeError("mujoco backend: the arm / F/T sensors are not laid out as the hot path reads them")
    free: dict[str, FreeBody] = {}
    for b in scene.bodies:
        if not b.fixed:
            j = model.joint(f"{b.name}_free")
            free[b.name] = FreeBody(b.name, model.body(b.name).id, int(j.qposadr[0]), int(j.dofadr[0]))
    return Layout(
        n_arm=n,
        arm_qpos=slice(qadr[0], qadr[0] + n),
        arm_qvel=slice(vadr[0], vadr[0] + n),
        finger_qpos=(int(fingers[0].qposadr[0]), int(fingers[1].qposadr[0])),
        finger_qvel=(int(fingers[0].dofadr[0]), int(fingers[1].dofadr[0])),
        arm_actuators=slice(motors[0], motors[-1] + 1),
        gripper_actuator=model.actuator("gripper").id,
        tcp_site=model.site("tcp").id,
        ft_site=model.site("ft").id,
        hand_body=model.body(HAND_BODY).id,
        sensor_arm=sensor_arm,
        sensor_tcp=_sensor_slice(model, "tcp_pos", "tcp_angvel"),
        sensor_ft=sensor_ft,
        sensor_ft_frame=sensor_ft_frame,
        sensor_wipe=int(model.sensor("wipe_contact").adr[0]) if scene.wipe is not None else None,
        felt_geom=model.geom(f"{scene.wipe.eraser}/{scene.wipe.felt}").id if scene.wipe is not None else -1,
        cameras={c.name: model.camera(c.name).id for c in cameras},
        free_bodies=free,
        scene_bodies={b.name: model.body(b.name).id for b in scene.bodies},
    )


def build_model(
    scene: Scene,
    control_period: float = 1e-3,
    substeps: int = 1,
    cameras: tuple[CameraSpec, ...] = (),
) -> tuple[mujoco.MjModel, Layout]:
    """Compile the model and resolve its `Layout`."""
    model = build_spec(scene, control_period, substeps, cameras).compile()
    return model, _layout(model, scene, cameras)
