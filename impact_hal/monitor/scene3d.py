"""The scene in 3D, from the engine-neutral scene description (`impact_hal.scene`).

Every body is drawn from its primitive geoms under ``world/scene/<body>``: fixed bodies once,
static; free bodies (eraser, plug) get a `Transform3D` per drawn state when their pose is known.
The wipe task's ink is drawn as flat cells on the board, ``world/scene/ink`` (still there) and
``world/scene/ink_erased`` (wiped off, faint), re-logged only when the erased mask changes.

Where free-body poses come from: the in-process demo reads them from the simulator
(`Robot.object_pose`); a monitor on Zenoh only hears the robot, so `GraspFollower` moves a body
with the hand while the gripper holds it (picked by the grasp pose nearest the TCP at closing)
and leaves it where it was released. Which ink is gone it hears from the controller's
`TaskState` in simulation; until a mask arrives (and never from a real robot) it draws no ink
(``ink=False``: ink that may be gone is not drawn as still there).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from impact_hal.scene import Geom, Scene, SceneBody
from impact_hal.types import Pose

__all__ = ["GraspFollower", "SceneDrawer"]

SCENE_ROOT = "world/scene"
INK_RGBA = (25, 45, 170, 255)
ERASED_RGBA = (120, 140, 220, 40)
INK_THICKNESS = 0.0006  # m: cells sit this thick on the board's top
GRASP_CAPTURE = 0.05  # m: a body is taken as held if its grasp pose is this close to the TCP at closing


def _rgba(geom: Geom) -> tuple[int, int, int, int]:
    return tuple(round(255 * min(max(c, 0.0), 1.0)) for c in geom.rgba)  # type: ignore[return-value]


def _box(rr: Any, g: Geom) -> Any:
    return rr.Boxes3D(half_sizes=[g.size], colors=[_rgba(g)], fill_mode=rr.components.FillMode.Solid)


def _cylinder(rr: Any, g: Geom) -> Any:
    return rr.Cylinders3D(
        radii=[g.size[0]], lengths=[2 * g.size[1]], colors=[_rgba(g)], fill_mode=rr.components.FillMode.Solid
    )


def _sphere(rr: Any, g: Geom) -> Any:
    return rr.Ellipsoids3D(radii=[g.size[0]], colors=[_rgba(g)], fill_mode=rr.components.FillMode.Solid)


PRIMITIVES: dict[str, Callable[[Any, Geom], Any]] = {"box": _box, "cylinder": _cylinder, "sphere": _sphere}


def _transform(rr: Any, pose: Pose) -> Any:
    return rr.Transform3D(translation=pose.position, quaternion=rr.Quaternion(xyzw=pose.quaternion))


class SceneDrawer:
    """Logs a `Scene`'s bodies (static geometry), free-body poses and the ink's erasure. `ink`
    False: no ink at the start (the source cannot tell yet which is gone), only from a mask."""

    def __init__(self, scene: Scene, root: str = SCENE_ROOT, *, ink: bool = True) -> None:
        self.scene = scene
        self.root = root
        self.ink = ink
        self._erased: tuple[bool, ...] | None = None
        task = scene.wipe
        self.cells = (
            np.concatenate([m.cells for m in task.marks]) if task is not None and task.marks else np.zeros((0, 2))
        )
        self.cell = task.marks[0].cell if task is not None and task.marks else 0.01

    @property
    def free_bodies(self) -> tuple[SceneBody, ...]:
        return tuple(b for b in self.scene.bodies if not b.fixed)

    def log_static(self, rec: Any) -> None:
        """Every body's geoms (static), fixed bodies' poses, free bodies at their start pose."""
        import rerun as rr

        for body in self.scene.bodies:
            path = f"{self.root}/{body.name}"
            rec.log(path, _transform(rr, body.pose), static=body.fixed)
            for i, g in enumerate(body.geoms):
                gpath = f"{path}/{g.name or f'geom_{i}'}"
                rec.log(gpath, _transform(rr, g.pose), static=True)
                rec.log(gpath, PRIMITIVES[g.kind](rr, g), static=True)
        if self.ink and len(self.cells):
            self.log_ink(rec, [False] * len(self.cells))

    def log_body(self, rec: Any, name: str, pose: Pose) -> None:
        """A free body's pose at the current time."""
        import rerun as rr

        rec.log(f"{self.root}/{name}", _transform(rr, pose))

    def log_ink(self, rec: Any, erased: Sequence[bool]) -> None:
        """The ink cells, split into still there and erased; logged only when the mask changes.
        A mask is drawn even with ``ink=False`` (which only leaves the unknown start undrawn):
        whoever passes one knows which ink is gone."""
        import rerun as rr

        mask = tuple(bool(e) for e in erased)
        if mask == self._erased or len(mask) != len(self.cells) or self.scene.wipe is None:
            return
        self._erased = mask
        on = np.array(mask, dtype=bool)
        z = self.scene.wipe.board_top_z + INK_THICKNESS / 2
        half = [self.cell / 2, self.cell / 2, INK_THICKNESS / 2]
        for path, sel, rgba in (("ink", ~on, INK_RGBA), ("ink_erased", on, ERASED_RGBA)):
            cells = self.cells[sel]
            centers = np.column_stack([cells, np.full(len(cells), z)]) if len(cells) else np.zeros((0, 3))
            rec.log(
                f"{self.root}/{path}",
                rr.Boxes3D(
                    centers=centers,
                    half_sizes=[half] * len(cells),
                    colors=[rgba] * len(cells),
                    fill_mode=rr.components.FillMode.Solid,
                ),
            )


class GraspFollower:
    """Where the free bodies are, seen from the robot alone: a body moves with the TCP while the
    gripper holds it, and stays where it was let go."""

    def __init__(self, scene: Scene) -> None:
        self.poses = {b.name: b.pose for b in scene.bodies if not b.fixed}
        self._grasps = {b.name: b.grasp for b in scene.bodies if not b.fixed and b.grasp is not None}
        self.held: str | None = None
        self._offset: Pose | None = None  # body pose in the TCP frame while held

    def update(self, tcp: Pose, holding: bool) -> dict[str, Pose]:
        """Take in one state (TCP pose, gripper holds an object); returns the free bodies' poses."""
        if holding and self.held is None:
            best, dist = None, GRASP_CAPTURE
            for name, grasp in self._grasps.items():
                d = float(np.linalg.norm(self.poses[name].compose(grasp).position - tcp.position))
                if d <= dist:
                    best, dist = name, d
            if best is not None:
                self.held, self._offset = best, tcp.inverse().compose(self.poses[best])
        elif not holding:
            self.held, self._offset = None, None
        if self.held is not None and self._offset is not None:
            self.poses[self.held] = tcp.compose(self._offset)
        return dict(self.poses)
