"""Cameras on the real rig: `RealSenseCamera` (wrist D435i, pyrealsense2) and `UVCCamera` (the USB
back camera, OpenCV), both `StreamingCamera`s over a `FrameSource`.

A reader thread grabs frames as they come and keeps only the newest, stamped on arrival with the
robot clock when one is given (else ``time.monotonic``); `read()` returns it at once, so reading
never blocks the control loop. `read()` raises `StaleFrameError` when no frame came for
`stale_after` s, and re-raises a failure of the reader thread. `on_frame`, when given, is called
with every new frame on the reader thread (a camera node publishes each frame once, as it comes).

Intrinsics: from the device where it knows them (the RealSense colour stream profile), else from
the config (fx, fy, cx, cy), else from a nominal field of view. Extrinsics (the camera pose in the
base frame, OpenCV axes) come from the config: `pose` in the `mount` frame, ``"base"`` (fixed) or
``"flange"`` (moves with the arm; composed with the flange pose at each frame).

pyrealsense2 and OpenCV are optional: they are imported in `connect()`, and a missing one raises
`DeviceNotFoundError` with the pip command.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np

from impact_hal import geometry
from impact_hal.backends.fci.errors import StaleFrameError
from impact_hal.backends.fci.frames import KinematicsSource, parse_transform
from impact_hal.backends.fci.sched import normal_scheduling
from impact_hal.errors import ConfigError, DeviceError, DeviceNotFoundError
from impact_hal.interfaces import Camera
from impact_hal.types import CameraFrame, CameraSpec

__all__ = [
    "CAMERA_KINDS",
    "CameraDeviceConfig",
    "FrameSource",
    "OpenCVSource",
    "RealSenseCamera",
    "RealSenseSource",
    "StreamingCamera",
    "SyntheticSource",
    "UVCCamera",
    "build_cameras",
    "intrinsics_from_fov",
    "make_camera",
]

log = logging.getLogger(__name__)


def intrinsics_from_fov(width: int, height: int, diagonal_fov_deg: float) -> np.ndarray:
    """Pinhole K for square pixels and a diagonal field of view, principal point at the centre."""
    half_diag = 0.5 * math.hypot(width, height)
    f = half_diag / math.tan(math.radians(diagonal_fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


class FrameSource(Protocol):
    """Where frames come from: a device, or a fake in tests."""

    def open(self, spec: CameraSpec) -> np.ndarray | None:
        """Start streaming at the spec's size and rate; return K if the device knows it."""
        ...

    def grab(self, timeout: float) -> np.ndarray | None:
        """The next (H, W, 3) uint8 RGB frame, waiting at most `timeout` s; None if none came."""
        ...

    def close(self) -> None: ...


class StreamingCamera(Camera):
    """A camera read by a background thread; `read` returns the newest frame."""

    backend = "fci"

    def __init__(
        self,
        spec: CameraSpec,
        source: FrameSource,
        *,
        intrinsics: np.ndarray | None = None,
        diagonal_fov_deg: float = 69.0,
        pose: Any = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
        mount: str = "base",
        kinematics: KinematicsSource | None = None,
        clock: Callable[[], float] = time.monotonic,
        stale_after: float = 1.0,
        first_frame_timeout: float = 5.0,
        on_frame: Callable[[CameraFrame], None] | None = None,
    ) -> None:
        super().__init__()
        if mount not in MOUNTS:
            raise ConfigError(f"camera {spec.name!r}: mount must be one of {sorted(MOUNTS)}, got {mount!r}")
        if mount == "flange" and kinematics is None:
            raise ConfigError(f"camera {spec.name!r}: mount = 'flange' needs the arm's kinematics")
        self._spec = spec
        self.source = source
        self._config_k = None if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
        self._fov = diagonal_fov_deg
        self._pose = parse_transform(pose, f"camera {spec.name!r} pose")
        self._mount = mount
        self._kinematics = kinematics
        self._clock = clock
        self._stale_after = stale_after
        self._first_timeout = first_frame_timeout
        self._on_frame = on_frame
        self._k = np.eye(3)
        self._latest: tuple[CameraFrame, float] | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.dropped = 0

    @property
    def spec(self) -> CameraSpec:
        return self._spec

    @property
    def intrinsics(self) -> np.ndarray:
        return self._k.copy()

    def _extrinsics(self) -> np.ndarray:
        if self._mount == "flange":
            kin = self._kinematics() if self._kinematics is not None else None
            if kin is not None:
                return kin.o_t_flange @ self._pose
        return self._pose

    def _connect(self) -> None:
        device_k = self.source.open(self._spec)
        s = self._spec
        if self._config_k is not None:
            self._k = self._config_k
        elif device_k is not None:
            self._k = np.asarray(device_k, dtype=np.float64)
        else:
            self._k = intrinsics_from_fov(s.width, s.height, self._fov)
        self._latest, self._error = None, None
        self._stop.clear()
        self._first.clear()
        self._thread = threading.Thread(target=self._reader, name=f"camera-{s.name}", daemon=True)
        self._thread.start()
        if not self._first.wait(self._first_timeout):
            error = self._error
            self._disconnect()
            raise DeviceError(f"camera {s.name!r}: no frame within {self._first_timeout} s: {error or 'timeout'}")

    def _disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        try:
            self.source.close()
        except Exception as exc:
            log.warning("camera %s: close failed: %s", self._spec.name, exc)

    def _read(self) -> CameraFrame:
        if self._error is not None:
            raise DeviceError(f"camera {self._spec.name!r} failed: {self._error}") from self._error
        latest = self._latest
        if latest is None:
            raise StaleFrameError(f"camera {self._spec.name!r}: no frame yet")
        age = time.monotonic() - latest[1]
        if age > self._stale_after:
            raise StaleFrameError(f"camera {self._spec.name!r}: newest frame is {age:.2f} s old (unplugged?)")
        return latest[0]

    def _reader(self) -> None:
        normal_scheduling()  # never at the SCHED_FIFO of the thread that connected the camera
        s = self._spec
        while not self._stop.is_set():
            try:
                rgb = self.source.grab(0.5)
            except Exception as exc:
                self._error = exc
                return
            if rgb is None:
                continue
            if rgb.dtype != np.uint8 or rgb.shape != (s.height, s.width, 3):
                self.dropped += 1
                log.debug("camera %s: dropped a %s %s frame", s.name, rgb.shape, rgb.dtype)
                continue
            stamp = self._clock()  # first: the pose read next is at least as new as the stamp
            frame = CameraFrame(s.name, rgb, self._k, self._extrinsics(), stamp)
            self._latest = (frame, time.monotonic())
            self.frames += 1
            self._first.set()
            if self._on_frame is not None:
                try:
                    self._on_frame(frame)
                except Exception:  # a failing consumer must not stop the reader
                    log.exception("camera %s: on_frame failed", s.name)


# -- devices ------------------------------------------------------------------------------------


class RealSenseSource:
    """The colour stream of an Intel RealSense (pyrealsense2)."""

    def __init__(self, serial: str = "") -> None:
        self.serial = serial
        self._pipeline: Any = None

    def open(self, spec: CameraSpec) -> np.ndarray | None:
        try:
            import pyrealsense2 as rs  # optional dependency
        except ImportError as exc:
            raise DeviceNotFoundError(
                f"camera {spec.name!r} needs pyrealsense2: pip install pyrealsense2 ({exc})"
            ) from exc
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, spec.width, spec.height, rs.format.rgb8, round(spec.fps))
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise DeviceNotFoundError(
                f"RealSense {self.serial or '(any)'} for camera {spec.name!r}: {exc}; check the USB 3 cable and "
                f"that {spec.width}x{spec.height}@{round(spec.fps)} is a supported colour mode"
            ) from exc
        self._pipeline = pipeline
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        return np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])

    def grab(self, timeout: float) -> np.ndarray | None:
        try:
            frames = self._pipeline.wait_for_frames(int(timeout * 1000))
        except RuntimeError:  # pyrealsense2 signals a timeout with RuntimeError
            return None
        color = frames.get_color_frame()
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy()

    def close(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None


class OpenCVSource:
    """A UVC webcam through OpenCV (V4L2 on Linux), MJPG, converted to RGB."""

    def __init__(self, device: int | str = 0) -> None:
        self.device = device
        self._cap: Any = None
        self._cv2: Any = None

    def open(self, spec: CameraSpec) -> np.ndarray | None:
        try:
            import cv2  # optional dependency
        except ImportError as exc:
            raise DeviceNotFoundError(
                f"camera {spec.name!r} needs OpenCV: pip install opencv-python-headless ({exc})"
            ) from exc
        backend = getattr(cv2, "CAP_V4L2", 0) if isinstance(self.device, int) else getattr(cv2, "CAP_ANY", 0)
        cap = cv2.VideoCapture(self.device, backend)
        if not cap.isOpened():
            raise DeviceNotFoundError(f"camera {spec.name!r}: cannot open UVC device {self.device!r}")
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, spec.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, spec.height)
        cap.set(cv2.CAP_PROP_FPS, spec.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap, self._cv2 = cap, cv2
        self._size = (spec.width, spec.height)
        return None

    def grab(self, timeout: float) -> np.ndarray | None:
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            time.sleep(min(timeout, 0.01))
            return None
        if (bgr.shape[1], bgr.shape[0]) != self._size:
            bgr = self._cv2.resize(bgr, self._size, interpolation=self._cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class SyntheticSource:
    """A moving test pattern at the spec's rate: dry runs without cameras."""

    def __init__(self) -> None:
        self._spec: CameraSpec | None = None
        self._n = 0
        self._next = 0.0

    def open(self, spec: CameraSpec) -> np.ndarray | None:
        self._spec, self._next = spec, time.monotonic()
        return None

    def grab(self, timeout: float) -> np.ndarray | None:
        assert self._spec is not None
        wait = self._next - time.monotonic()
        if wait > timeout:
            time.sleep(timeout)
            return None
        if wait > 0:
            time.sleep(wait)
        self._next += 1.0 / self._spec.fps
        self._n += 1
        s = self._spec
        img = np.zeros((s.height, s.width, 3), dtype=np.uint8)
        img[:, :, 0] = (np.arange(s.width) + self._n) % 256
        img[:, :, 1] = (np.arange(s.height)[:, None] * 2) % 256
        img[:, :, 2] = self._n % 256
        return img

    def close(self) -> None:
        self._spec = None


class RealSenseCamera(StreamingCamera):
    """Intel RealSense colour stream; intrinsics from the stream profile unless configured."""

    def __init__(self, spec: CameraSpec, *, serial: str = "", **kwargs: Any) -> None:
        super().__init__(spec, RealSenseSource(serial), **kwargs)


class UVCCamera(StreamingCamera):
    """A USB (UVC) webcam via OpenCV; intrinsics from the config or a nominal field of view."""

    def __init__(self, spec: CameraSpec, *, device: int | str = 0, **kwargs: Any) -> None:
        super().__init__(spec, OpenCVSource(device), **kwargs)


# -- config -------------------------------------------------------------------------------------

MOUNTS = ("base", "flange")


@dataclass(frozen=True)
class CameraDeviceConfig:
    """One camera's device table in ``[backend] camera_devices.<name>``.

    `kind` is ``"realsense"``, ``"uvc"`` or ``"synthetic"``; `serial` (RealSense) or `device` (UVC
    index or /dev/v4l/by-id path); intrinsics `fx`, `fy`, `cx`, `cy` (all or none); `diagonal_fov_deg`
    for the nominal K; extrinsics `pose` ([x, y, z, qx, qy, qz, qw] or 4x4, OpenCV axes) in the
    `mount` frame, or, for a base-mounted camera, `position` + `look_at` (base frame points).
    """

    kind: str
    serial: str = ""
    device: int | str = 0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    diagonal_fov_deg: float = 69.0
    mount: str = "base"
    pose: Any = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    position: Any = None
    look_at: Any = None
    stale_after: float = 1.0
    first_frame_timeout: float = 5.0

    @classmethod
    def from_table(cls, name: str, table: Mapping[str, Any]) -> CameraDeviceConfig:
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise ConfigError(f"camera_devices.{name}: unknown key(s) {unknown}; valid keys: {valid}")
        if "kind" not in table:
            raise ConfigError(f"camera_devices.{name}: needs kind = one of {sorted(CAMERA_KINDS)}")
        cfg = cls(**table)
        if cfg.kind not in CAMERA_KINDS:
            raise ConfigError(f"camera_devices.{name}: kind must be one of {sorted(CAMERA_KINDS)}, got {cfg.kind!r}")
        given = [v is not None for v in (cfg.fx, cfg.fy, cfg.cx, cfg.cy)]
        if any(given) and not all(given):
            raise ConfigError(f"camera_devices.{name}: give all of fx, fy, cx, cy or none")
        if (cfg.position is None) != (cfg.look_at is None):
            raise ConfigError(f"camera_devices.{name}: position and look_at go together")
        return cfg

    def intrinsics(self) -> np.ndarray | None:
        if self.fx is None:
            return None
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def transform(self) -> np.ndarray:
        if self.position is not None:
            eye = np.asarray(self.position, dtype=np.float64)
            return geometry.transform(eye, geometry.look_at(eye, np.asarray(self.look_at, dtype=np.float64)))
        try:
            return parse_transform(self.pose, "pose")
        except ValueError as exc:
            raise ConfigError(f"camera pose: {exc}") from None


def _realsense(spec: CameraSpec, cfg: CameraDeviceConfig, **kw: Any) -> StreamingCamera:
    return RealSenseCamera(spec, serial=cfg.serial, **kw)


def _uvc(spec: CameraSpec, cfg: CameraDeviceConfig, **kw: Any) -> StreamingCamera:
    return UVCCamera(spec, device=cfg.device, **kw)


def _synthetic(spec: CameraSpec, cfg: CameraDeviceConfig, **kw: Any) -> StreamingCamera:
    return StreamingCamera(spec, SyntheticSource(), **kw)


CAMERA_KINDS: dict[str, Callable[..., StreamingCamera]] = {
    "realsense": _realsense,
    "uvc": _uvc,
    "synthetic": _synthetic,
}


def make_camera(
    spec: CameraSpec,
    cfg: CameraDeviceConfig,
    *,
    kinematics: KinematicsSource | None,
    clock: Callable[[], float],
    on_frame: Callable[[CameraFrame], None] | None = None,
) -> StreamingCamera:
    """Build the camera `cfg.kind` names (not connected)."""
    return CAMERA_KINDS[cfg.kind](
        spec,
        cfg,
        intrinsics=cfg.intrinsics(),
        diagonal_fov_deg=cfg.diagonal_fov_deg,
        pose=cfg.transform(),
        mount=cfg.mount,
        kinematics=kinematics,
        clock=clock,
        stale_after=cfg.stale_after,
        first_frame_timeout=cfg.first_frame_timeout,
        on_frame=on_frame,
    )


def build_cameras(
    specs: Sequence[CameraSpec],
    devices: Mapping[str, Mapping[str, Any]],
    *,
    kinematics: KinematicsSource | None,
    clock: Callable[[], float],
    names: Sequence[str] | None = None,
    on_frame: Callable[[CameraFrame], None] | None = None,
    where: str = "the real robot",
) -> dict[str, StreamingCamera]:
    """The cameras of ``[cameras]`` (`specs`) from their ``camera_devices`` tables, built and not
    connected; only `names` of them when given. Every camera of ``[cameras]`` needs a device table
    and every table a camera (one error line naming what to add or remove, `where` says whose)."""
    known = [s.name for s in specs]
    extra = sorted(set(devices) - set(known))
    if extra:
        raise ConfigError(f"camera_devices has {extra}, which are not in [cameras] ({known})")
    if names is not None:
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ConfigError(f"no camera {unknown} in [cameras]; its cameras: {known}")
    cams: dict[str, StreamingCamera] = {}
    for spec in specs:
        if spec.name not in devices:
            kinds = " | ".join(f'"{k}"' for k in CAMERA_KINDS)
            raise ConfigError(
                f"camera {spec.name!r} of [cameras] has no device on {where}: "
                f"add camera_devices.{spec.name} = {{ kind = {kinds}, ... }} to [backend], "
                f"or remove [cameras.{spec.name}]"
            )
        cfg = CameraDeviceConfig.from_table(spec.name, devices[spec.name])
        if names is not None and spec.name not in names:
            continue
        cams[spec.name] = make_camera(spec, cfg, kinematics=kinematics, clock=clock, on_frame=on_frame)
    return cams
