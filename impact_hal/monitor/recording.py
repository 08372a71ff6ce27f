"""`MonitorView`: what the monitor node and the in-process demo draw in rerun, in one place.

Called at display rate (tens of Hz), never from the 1 kHz thread. It owns the recording stream:
where it goes (a saved .rrd, a spawned viewer, a served web viewer, any of them at once), the
blueprint it sends first (`blueprint.build_blueprint`), the one ``sim_time`` timeline (rerun's
own wall-clock ``log_time`` and ``log_tick`` are off, so the viewer's time is the robot's), and
on `close` the compaction of the saved file (``rerun rrd optimize``: a few large chunks instead of
thousands of small ones). Camera images are stored JPEG-compressed.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from impact_hal.geometry import matrix_to_quat
from impact_hal.monitor import blueprint as bp
from impact_hal.scene import Scene
from impact_hal.types import ArmState, CameraFrame, GripperState, Pose, Wrench

__all__ = ["MonitorView", "compact_recording", "rerun_command", "stiffness_ellipsoid"]

log = logging.getLogger(__name__)

TRAIL_SECONDS = 20.0  # s of TCP trail shown
TRAIL_CHECKPOINT = 0.5  # s between re-logs of the whole trail; in between only its newest part is logged
JPEG_QUALITY = 85
WEB_PORT = 9090  # the web viewer's HTTP port with `serve` (rerun's default); WebGL: WebGPU crashes without a GPU


def stiffness_ellipsoid(k_trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axes (m, `ELLIPSOID_M_PER_N_PER_M` per N/m) and orientation (x, y, z, w) of the 3x3 K."""
    k = np.asarray(k_trans, dtype=np.float64)
    eig, vec = np.linalg.eigh(0.5 * (k + k.T))
    if np.linalg.det(vec) < 0:
        vec[:, 2] = -vec[:, 2]
    return np.clip(eig, 0.0, None) * bp.ELLIPSOID_M_PER_N_PER_M, matrix_to_quat(vec)


def rerun_command() -> list[str]:
    """The ``rerun`` CLI: the binary the rerun-cli wheel ships (what ``python -m rerun`` wraps, without
    a Python interpreter's start-up in between), else ``python -m rerun``."""
    if os.environ.get("RERUN_CLI_PATH"):
        return [os.environ["RERUN_CLI_PATH"]]
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return [str(binary)]
    except ImportError:
        pass
    return [sys.executable, "-m", "rerun"]


def _store_count(path: Path) -> int:
    import rerun.chunk as rc

    try:
        reader = rc.RrdReader(path)
        return len(reader.recordings()) + len(reader.blueprints())
    except Exception:  # rerun's own error types: a file it cannot read
        return 0


def compact_recording(path: str | Path) -> tuple[int, int]:
    """Compact a saved .rrd in place with ``rerun rrd optimize``; returns (bytes before, after).

    The result goes to a temporary file next to it and replaces the original only if it holds
    the same stores (``optimize`` turns an unreadable file into an empty one and exits 0), so a
    failed run leaves the original as it was, and logs why."""
    path = Path(path)
    before = path.stat().st_size
    tmp = path.with_name(path.name + ".optimizing")
    stores = _store_count(path)
    if stores == 0:
        log.warning("not compacted: %s is not a recording rerun can read", path)
        return before, before
    done = subprocess.run(
        [*rerun_command(), "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True, text=True, check=False
    )
    if done.returncode != 0 or not tmp.is_file() or _store_count(tmp) != stores:
        tmp.unlink(missing_ok=True)
        log.warning("not compacted: rerun rrd optimize failed on %s (exit %d)", path, done.returncode)
        return before, before
    os.replace(tmp, path)
    return before, path.stat().st_size


class _Trail:
    """The TCP trail as two strips: the last `seconds` up to a checkpoint (re-logged every
    `checkpoint` s) and the points since (a handful per frame), so a long trail costs little."""

    def __init__(self, seconds: float, checkpoint: float) -> None:
        self.seconds, self.checkpoint = seconds, checkpoint
        self.points: deque[tuple[float, np.ndarray]] = deque()
        self._last_checkpoint = -float("inf")
        self._head_start = 0

    def add(self, stamp: float, p: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """Add a point; returns (the whole trail if a checkpoint is due, else None; the newest part)."""
        self.points.append((stamp, np.array(p, dtype=np.float64)))
        while self.points and self.points[0][0] < stamp - self.seconds:
            self.points.popleft()
            self._head_start = max(0, self._head_start - 1)
        tail = None
        if stamp >= self._last_checkpoint + self.checkpoint:
            self._last_checkpoint = stamp
            tail = np.array([q for _, q in self.points])
            self._head_start = len(self.points) - 1
        head = np.array([q for _, q in list(self.points)[self._head_start :]])
        return tail, head


class MonitorView:
    """A rerun recording of one robot with the monitor's blueprint. `save`, `spawn` and `serve`
    pick where it goes; `scene` (the engine-neutral description) adds the bodies, and the ink
    at the start unless `ink` is False (a source that cannot tell yet which ink is gone should
    not draw it as still there: it appears with the first `log_task` that carries its mask);
    `robot` False leaves the arm's meshes out."""

    def __init__(
        self,
        app_id: str = "impact_hal",
        save: str | Path | None = None,
        spawn: bool = False,
        serve: bool = False,
        *,
        layout: bp.Layout | None = None,
        scene: Scene | None = None,
        robot: bool = True,
        ink: bool = True,
        compact: bool = True,
        jpeg_quality: int | None = JPEG_QUALITY,
    ) -> None:
        import rerun as rr  # optional dependency, imported only by the monitor and the demo

        self.rr = rr
        self.layout = layout or bp.Layout()
        self.blueprint = bp.build_blueprint(self.layout)
        self.rec = rr.RecordingStream(app_id)
        self.rec.set_log_time_enabled(False)  # one timeline: sim_time
        self.rec.set_log_tick_enabled(False)
        self.save_path = Path(save) if save is not None else None
        self.compact = compact
        self.jpeg_quality = jpeg_quality
        self.compaction: tuple[int, int] | None = None
        self.web_url: str | None = None
        sinks: list[Any] = []
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path)))
        if spawn:
            rr.spawn(connect=False, recording=self.rec)
            sinks.append(rr.GrpcSink())
        if serve:
            server = rr.GrpcServerSink()
            sinks.append(server)
            uri = server.uri.replace("//0.0.0.0:", "//127.0.0.1:")  # it listens everywhere; a browser wants an address
            rr.serve_web_viewer(web_port=WEB_PORT, connect_to=uri, open_browser=False)
            self.web_url = f"http://127.0.0.1:{WEB_PORT}/?url={quote(uri, safe='')}&renderer=webgl"
            log.info("web viewer: %s", self.web_url)
        if sinks:
            self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(self.blueprint, make_active=True, make_default=True)
        self._scene = None
        self._robot = None
        self._static(scene, robot, ink)
        self._trail = _Trail(TRAIL_SECONDS, TRAIL_CHECKPOINT)
        self._finger_width = 0.08
        self._bodies: dict[str, np.ndarray] = {}

    # ---------------------------------------------------------------- static content

    def _static(self, scene: Scene | None, robot: bool, ink: bool) -> None:
        rr, rec = self.rr, self.rec
        rec.log(bp.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for path, name, color in bp.series_styles():
            if self.layout.force_band is None and path.startswith(f"{bp.FORCE}/band"):
                continue
            rec.log(path, rr.SeriesLines(names=name, colors=[color], widths=[2.0]), static=True)
        if robot:
            from impact_hal.monitor.robot3d import RobotDrawer

            self._robot = RobotDrawer()
            self._robot.log_static(rec)
        if scene is not None:
            from impact_hal.monitor.scene3d import SceneDrawer

            self._scene = SceneDrawer(scene, ink=ink)
            self._scene.log_static(rec)

    # ---------------------------------------------------------------- per-state content

    def set_time(self, stamp: float) -> None:
        self.rec.set_time(bp.TIMELINE, duration=float(stamp))

    def _pose(self, path: str, pose: Pose, axis_length: float) -> None:
        rr = self.rr
        self.rec.log(
            path,
            rr.Transform3D(translation=pose.position, quaternion=rr.Quaternion(xyzw=pose.quaternion)),
            rr.TransformAxes3D(axis_length),
        )

    def log_arm(self, state: ArmState) -> None:
        """Sets the time to the state's stamp; the arm's links, TCP, trail and joints."""
        rr, rec = self.rr, self.rec
        self.set_time(state.stamp)
        self._pose(bp.TCP, state.tcp_pose, 0.06)
        tail, head = self._trail.add(state.stamp, state.tcp_pose.position)
        if tail is not None and len(tail) > 1:
            rec.log(f"{bp.TRAIL}/tail", rr.LineStrips3D([tail], radii=0.002, colors=[(255, 200, 40)]))
        if len(head) > 1:
            rec.log(f"{bp.TRAIL}/head", rr.LineStrips3D([head], radii=0.002, colors=[(255, 200, 40)]))
        if self._robot is not None:
            self._robot.log_pose(rec, state.q, self._finger_width)
        for i, v in enumerate(state.q):
            rec.log(f"{bp.JOINTS}/q{i + 1}", rr.Scalars(float(v)))

    def log_target(self, pose: Pose) -> None:
        self._pose(bp.TARGET, pose, 0.04)

    def log_stiffness(self, k_c: np.ndarray, k_st: float, at: np.ndarray) -> None:
        """The translational stiffness ellipsoid at the TCP, and k_st, K_x, K_y, K_z."""
        rr, rec = self.rr, self.rec
        k = np.asarray(k_c, dtype=np.float64)
        half, quat = stiffness_ellipsoid(k[:3, :3])
        rec.log(
            bp.ELLIPSOID,
            rr.Ellipsoids3D(
                centers=[at],
                half_sizes=[half],
                quaternions=[rr.Quaternion(xyzw=quat)],
                colors=[(230, 60, 200, 90)],
                fill_mode=rr.components.FillMode.Solid,
            ),
        )
        rec.log(f"{bp.STIFFNESS}/k_st", rr.Scalars(float(k_st)))
        for axis, value in zip("xyz", np.diag(k)[:3], strict=True):
            rec.log(f"{bp.STIFFNESS}/K_{axis}", rr.Scalars(float(value)))

    def log_wrench(self, wrench: Wrench, at: np.ndarray) -> None:
        """F_ext as an arrow at the TCP, |F| and F_z (with the force band), and its six components."""
        rr, rec = self.rr, self.rec
        rec.log(
            bp.WRENCH_ARROW,
            rr.Arrows3D(origins=[at], vectors=[wrench.force * bp.WRENCH_M_PER_N], colors=[(255, 120, 0)], radii=0.004),
        )
        rec.log(f"{bp.FORCE}/norm", rr.Scalars(float(np.linalg.norm(wrench.force))))
        rec.log(f"{bp.FORCE}/F_z", rr.Scalars(float(wrench.force[2])))
        band = self.layout.force_band
        if band is not None:
            rec.log(f"{bp.FORCE}/band_low", rr.Scalars(float(band[0])))
            rec.log(f"{bp.FORCE}/band_high", rr.Scalars(float(band[1])))
        for name, value in zip(("fx", "fy", "fz", "tx", "ty", "tz"), wrench.vector(), strict=True):
            rec.log(f"{bp.WRENCH}/{name}", rr.Scalars(float(value)))

    def log_gripper(self, state: GripperState) -> None:
        """Width (cm), force and holding; the next `log_arm` draws the fingers at this width."""
        self._finger_width = float(state.width)
        self.log_scalar(f"{bp.GRIPPER}/width_cm", 100.0 * state.width)
        self.log_scalar(f"{bp.GRIPPER}/force", state.force)
        self.log_scalar(f"{bp.GRIPPER}/object_detected", float(state.object_detected))

    def log_camera(self, frame: CameraFrame) -> None:
        """The image (JPEG unless `jpeg_quality` is None) and the camera's frustum in 3D."""
        rr, rec = self.rr, self.rec
        image = rr.Image(frame.rgb)
        rec.log(f"{bp.CAMERAS}/{frame.name}", image.compress(self.jpeg_quality) if self.jpeg_quality else image)
        t = np.asarray(frame.extrinsics, dtype=np.float64)
        rec.log(
            f"{bp.CAMERA_POSES}/{frame.name}",
            rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]),
            rr.Pinhole(
                image_from_camera=frame.intrinsics,
                resolution=[frame.width, frame.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.06,
            ),
        )

    def log_task(self, task_state: Mapping[str, Any]) -> None:
        """Task progress from a backend's `task_state()` (or a `TaskState` message's
        `as_task_state()`): erased fraction and ink, insertion depth."""
        if "erased_fraction" in task_state:
            self.log_scalar(f"{bp.TASK}/erased_fraction", float(task_state["erased_fraction"]))
        if "insertion_depth" in task_state:
            self.log_scalar(f"{bp.TASK}/insertion_depth_cm", 100.0 * float(task_state["insertion_depth"]))
        ink = task_state.get("ink_erased")
        if self._scene is not None and isinstance(ink, Sequence):
            self._scene.log_ink(self.rec, ink)

    def log_bodies(self, poses: Mapping[str, Pose]) -> None:
        """Free scene bodies' poses; a body is logged only when it has moved."""
        if self._scene is None:
            return
        for name, pose in poses.items():
            m = pose.matrix()
            last = self._bodies.get(name)
            if last is None or not np.allclose(last, m, atol=1e-5):
                self._bodies[name] = m
                self._scene.log_body(self.rec, name, pose)

    def log_fault(self, text: str, level: str = "WARN") -> None:
        """A hold, rejection or reflex on the fault timeline."""
        self.log_text(f"{bp.EVENTS}/faults", text, level=level)

    def log_scalar(self, path: str, value: float) -> None:
        self.rec.log(path, self.rr.Scalars(float(value)))

    def log_text(self, path: str, text: str, **kw: Any) -> None:
        """A text log line; a bare name (``health``, ``episode``) goes under ``events/``."""
        self.rec.log(path if "/" in path else f"{bp.EVENTS}/{path}", self.rr.TextLog(text, **kw))

    def close(self) -> None:
        """Flush, disconnect, and compact the saved file."""
        self.rec.flush()
        self.rec.disconnect()
        if self.save_path is not None and self.compact and self.save_path.is_file():
            self.compaction = compact_recording(self.save_path)
            log.info("compacted %s: %d -> %d bytes", self.save_path, *self.compaction)
