"""The robot in 3D: the collision geometry of the URDF Pinocchio and the engines load, posed by FK.

The Panda's visual meshes are COLLADA (.dae), which rerun cannot draw (its `Asset3D` takes glTF,
GLB, OBJ, STL); its collision meshes are STL, and they are what MuJoCo and PyBullet simulate. So
each link's collision geometry is logged once, static, under ``world/robot/<link>`` (meshes as
`Asset3D`, primitives as boxes / cylinders / spheres), and every drawn state logs one
`Transform3D` per link: its pose in the base frame from Pinocchio's forward kinematics of the
full URDF, fingers included (each finger at half the gripper's width).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from impact_hal.geometry import rpy_to_matrix
from impact_hal.model import panda_urdf

__all__ = ["LinkGeometry", "RobotDrawer", "urdf_collision_geometry"]

ROBOT_ROOT = "world/robot"
LINK_RGBA = (225, 225, 228, 255)  # the Panda's white
HAND_RGBA = (70, 70, 75, 255)  # hand and fingers: dark grey


@dataclass(frozen=True)
class LinkGeometry:
    """One <collision> of a URDF link: `kind` mesh (file), box (size: full extents), cylinder
    (radius, length) or sphere (radius), at `origin` (4x4) in the link frame."""

    link: str
    kind: str
    origin: np.ndarray
    size: tuple[float, ...] = ()
    mesh: Path | None = None


def _origin(elem: ET.Element | None) -> np.ndarray:
    t = np.eye(4)
    if elem is None:
        return t
    xyz = [float(v) for v in elem.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in elem.get("rpy", "0 0 0").split()]
    t[:3, :3] = rpy_to_matrix(*rpy)
    t[:3, 3] = xyz
    return t


def _resolve(filename: str, urdf: Path) -> Path:
    """A mesh path of the URDF as a file: ``package://<pkg>/.../<description>/rest`` maps to the
    description folder (the URDF's grandparent) + rest; a relative path is relative to the URDF."""
    description = urdf.parent.parent
    if filename.startswith("package://"):
        marker = f"/{description.name}/"
        if marker in filename:
            return description / filename.split(marker, 1)[1]
        return description / filename.removeprefix("package://").split("/", 1)[-1]
    path = Path(filename.removeprefix("file://"))
    return path if path.is_absolute() else urdf.parent / path


def urdf_collision_geometry(urdf: Path) -> list[LinkGeometry]:
    """Every link's collision geometry, in file order."""
    root = ET.parse(urdf).getroot()
    out: list[LinkGeometry] = []
    for link in root.iter("link"):
        name = link.get("name", "")
        for col in link.findall("collision"):
            geom = col.find("geometry")
            if geom is None or len(geom) == 0:
                continue
            shape, origin = geom[0], _origin(col.find("origin"))
            if shape.tag == "mesh":
                out.append(LinkGeometry(name, "mesh", origin, mesh=_resolve(shape.get("filename", ""), urdf)))
            elif shape.tag == "box":
                out.append(LinkGeometry(name, "box", origin, tuple(float(v) for v in shape.get("size", "").split())))
            elif shape.tag == "cylinder":
                size = (float(shape.get("radius", "0")), float(shape.get("length", "0")))
                out.append(LinkGeometry(name, "cylinder", origin, size))
            elif shape.tag == "sphere":
                out.append(LinkGeometry(name, "sphere", origin, (float(shape.get("radius", "0")),)))
    return out


def _shape(rr: Any, g: LinkGeometry, rgba: tuple[int, int, int, int]) -> Any:
    """The rerun archetype of one collision geometry, in its own (origin) frame."""
    if g.kind == "mesh":
        assert g.mesh is not None
        return rr.Asset3D(path=g.mesh, albedo_factor=rgba)
    solid = rr.components.FillMode.Solid
    if g.kind == "box":
        return rr.Boxes3D(half_sizes=[np.array(g.size) / 2], colors=[rgba], fill_mode=solid)
    if g.kind == "cylinder":
        return rr.Cylinders3D(radii=[g.size[0]], lengths=[g.size[1]], colors=[rgba], fill_mode=solid)
    return rr.Ellipsoids3D(radii=[g.size[0]], colors=[rgba], fill_mode=solid)


class RobotDrawer:
    """Logs the robot's geometry once and its link poses per state (Pinocchio FK of the URDF)."""

    def __init__(self, urdf: Path | None = None, root: str = ROBOT_ROOT) -> None:
        import pinocchio as pin  # core dependency; heavy, so imported when a monitor starts

        self._pin = pin
        self.urdf = Path(urdf) if urdf is not None else panda_urdf()
        self.root = root
        self.model = pin.buildModelFromUrdf(str(self.urdf))
        self.data = self.model.createData()
        self.geometry = urdf_collision_geometry(self.urdf)
        self.links = tuple(dict.fromkeys(g.link for g in self.geometry))
        self._frames = {link: self.model.getFrameId(link) for link in self.links}
        # prismatic joints (the fingers) take half the gripper width each; the rest are the arm's
        prismatic = [
            j for j in range(1, self.model.njoints) if self.model.joints[j].shortname().startswith("JointModelP")
        ]
        self._finger_q = [self.model.joints[j].idx_q for j in prismatic]
        self._arm_q = [self.model.joints[j].idx_q for j in range(1, self.model.njoints) if j not in prismatic]

    def log_static(self, rec: Any) -> None:
        """The links' geometry, static: each under ``<root>/<link>/collision_<i>``."""
        import rerun as rr

        for i, g in enumerate(self.geometry):
            rgba = HAND_RGBA if ("hand" in g.link or "finger" in g.link) else LINK_RGBA
            path = f"{self.root}/{g.link}/collision_{i}"
            pose = g.origin
            rec.log(path, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]), static=True)
            rec.log(path, _shape(rr, g, rgba), static=True)

    def link_poses(self, q: np.ndarray, finger_width: float = 0.08) -> dict[str, np.ndarray]:
        """Each drawn link's 4x4 pose in the base frame at arm joints `q` and gripper opening."""
        pin = self._pin
        full = pin.neutral(self.model)
        q = np.asarray(q, dtype=np.float64)
        n = min(len(q), len(self._arm_q))
        full[self._arm_q[:n]] = q[:n]
        if self._finger_q:
            full[self._finger_q] = min(max(finger_width / 2.0, 0.0), 0.04)
        pin.framesForwardKinematics(self.model, self.data, full)
        return {link: np.array(self.data.oMf[fid].homogeneous) for link, fid in self._frames.items()}

    def log_pose(self, rec: Any, q: np.ndarray, finger_width: float = 0.08) -> None:
        """One `Transform3D` per link at the current time."""
        import rerun as rr

        for link, t in self.link_poses(q, finger_width).items():
            rec.log(f"{self.root}/{link}", rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
