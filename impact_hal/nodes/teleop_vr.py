"""``impact teleop vr``: the WebXR page served as a teleop node of the graph.

``impact teleop vr [--config CFG] [--host 127.0.0.1] [--port 8443] [--band LOW HIGH] ...``

One process, two parts:

- the **teleop node** itself, unchanged: `impact_hal.nodes.teleop.TeleopNode` stepping a
  `ClutchOperator` over the `WebXRTeleop` device at the headset's rate (72 Hz, wall-paced), so
  targets, command claims, episode events (START on the first engagement, RETAIN on A,
  DISCARD on B, PAUSE / RESUME on the clutch), hold re-anchoring, episode numbering and the
  terminal screen are exactly those of ``--operator keyboard`` or ``vr``;
- the **page feed** (`PageFeed`): a second node object on the same Zenoh session (its own
  subscribers and counters, no health of its own) that listens to ``state``, ``diagnostics``,
  ``health``, ``episode``, ``target`` and ``camera/<name>`` and sends the page, at 30 Hz, the
  ``feed`` message (gauge, haptic intensity, F_ext and the stiffness ellipsoid in the headset
  frame, the controller's status as the teleop screen words it), and the camera's frames as
  JPEG while the page shows its panel.

It sits with the nodes (it composes them); the WebXR device, its certificate and the feedback math
are drivers in `impact_hal.teleop.webxr`. The node modules are imported inside functions, so that
`impact --help` (which registers this command) stays light.
"""

from __future__ import annotations

import argparse
import io
import ipaddress
import logging
import math
import secrets
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from impact_hal.errors import ConfigError
from impact_hal.teleop.clutch import OPENXR_TO_ROBOT, ClutchConfig
from impact_hal.teleop.webxr.certs import Certificate, ensure_certificate
from impact_hal.teleop.webxr.feedback import Calibration, ForceBand, ellipsoid
from impact_hal.teleop.webxr.server import WebXRTeleop

if TYPE_CHECKING:
    from impact_hal.config import ImpactConfig
    from impact_hal.nodes.teleop import TeleopNode
    from impact_hal.nodes.teleop_screen import StatusTracker
    from impact_hal.transport.messages import ControllerDiagnostics, EpisodeEvent, RobotObservation
    from impact_hal.transport.node import Node
    from impact_hal.types import CameraFrame, ImpedanceTarget

__all__ = [
    "DEFAULT_PORT",
    "PageFeed",
    "VRTeleop",
    "add_arguments",
    "add_teleop_parser",
    "build",
    "build_parser",
    "main",
]

log = logging.getLogger(__name__)

DEFAULT_PORT = 8443
DEFAULT_RATE = 72.0  # Hz: the Quest 3's controller rate, as in the paper
FEED_RATE = 30.0  # Hz of feed messages to the page
PANEL_SIZE = (240, 320)  # (height, width) of the frames sent to the page
FORCE_TAU = 0.05  # s: smoothing of the F_ext shown (the 1 kHz contact chatter is not a cue)
MAX_CALIBRATION_POINTS = 8
TASK = "teleoperation (vr)"  # the LeRobot task string, as --operator vr gives it


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def lan_address() -> str | None:
    """This machine's address on its default route (a UDP socket's local end; nothing is sent)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))
            return str(s.getsockname()[0])
    except OSError:
        return None


# ---------------------------------------------------------------------------- the page feed


class PageFeed:
    """Turns what the graph says into what the page draws (module doc); also takes the page's
    ``calibrate`` control messages (`on_control`; ``panel`` is the server's, per page).

    Args:
        band: the gauge's band on |F_ext|.
        calibration: the headset -> robot-base calibration to start from (its rotation is the
            clutch mapping's ``device_to_robot``).
        camera: the camera whose frames the panel shows ("" for none).
        camera_fps: the most frames per second sent to the page.
        jpeg_quality: Pillow's JPEG quality of those frames.
    """

    def __init__(
        self,
        band: ForceBand,
        calibration: Calibration,
        camera: str = "wrist",
        camera_fps: float = 30.0,
        jpeg_quality: int = 75,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.band = band
        self.calibration = calibration
        self._rotation = calibration.rotation
        self.camera = camera
        self.camera_fps = float(camera_fps)
        self.jpeg_quality = int(jpeg_quality)
        self.clock = clock
        self._points: list[tuple[np.ndarray, np.ndarray]] = []
        self._lock = threading.Lock()
        self._obs: RobotObservation | None = None
        self._diag: ControllerDiagnostics | None = None
        self._force = np.zeros(3)
        self._force_t: float | None = None
        self._frame: CameraFrame | None = None
        self._frame_new = threading.Event()
        self._frames_sent = 0
        self._next_frame = 0.0
        self.tracker: StatusTracker | None = None
        self.device: WebXRTeleop | None = None
        self.node: Node | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ inputs (Zenoh threads)

    def on_state(self, obs: RobotObservation) -> None:
        f = np.asarray(obs.wrench.force, dtype=np.float64)
        t = obs.stamp
        with self._lock:
            if self._force_t is None or t <= self._force_t:
                self._force = f.copy()
            else:
                self._force += (1.0 - math.exp(-(t - self._force_t) / FORCE_TAU)) * (f - self._force)
            self._force_t = t
            self._obs = obs
        if self.tracker is not None:
            self.tracker.on_observation(obs)

    def on_diagnostics(self, diag: ControllerDiagnostics) -> None:
        self._diag = diag
        if self.tracker is not None:
            self.tracker.on_diagnostics(diag)

    def on_episode(self, event: EpisodeEvent) -> None:
        from impact_hal.transport.messages import EpisodeKind

        # the tracker takes the episode's start and end; PAUSE / RESUME are the clutch, shown from the device
        if self.tracker is not None and event.kind in (EpisodeKind.START, EpisodeKind.RETAIN, EpisodeKind.DISCARD):
            self.tracker.on_episode(event.kind, event.episode, event.stamp)

    def on_target(self, target: ImpedanceTarget) -> None:
        if self.tracker is not None:
            self.tracker.on_target(target)

    def on_frame(self, frame: CameraFrame) -> None:
        self._frame = frame
        self._frame_new.set()

    # ------------------------------------------------------------------ page controls (a feed thread)

    def on_control(self, msg: dict[str, Any]) -> None:
        """``{"type": "calibrate", "position": [x, y, z]}``
        (the controller's ray origin, headset frame, held on the gripper's fingertips) or
        ``{"type": "calibrate", "reset": true}``; anything else raises ValueError (dropped, counted)."""
        kind = msg.get("type")
        if kind != "calibrate":
            raise ValueError(f"unknown control message type {kind!r}")
        if msg.get("reset") is True:
            with self._lock:
                self._points.clear()
                self.calibration = Calibration(self._rotation)
            log.info("teleop page: calibration reset: the arrow is drawn at the hand")
            return
        pos = msg.get("position")
        if (
            not isinstance(pos, list)
            or len(pos) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pos)
        ):
            raise ValueError(f"calibrate: 'position' must be 3 finite numbers, got {pos!r}")
        obs = self._obs
        if obs is None:
            raise ValueError("calibrate: no robot state yet")
        with self._lock:
            self._points.append((np.array(pos, dtype=np.float64), obs.arm.tcp_pose.position.copy()))
            del self._points[:-MAX_CALIBRATION_POINTS]
            xr, robot = zip(*self._points, strict=True)
            self.calibration = self.calibration.fit(list(xr), list(robot))
        c = self.calibration
        log.info(
            "teleop page: calibrated from %d point(s), residual %.1f mm, robot base at %s in the headset frame",
            c.points,
            1e3 * c.residual,
            np.round(c.to_xr_point(np.zeros(3)), 3).tolist(),
        )

    # ------------------------------------------------------------------ the message

    def status_lines(self) -> list[tuple[str, str]]:
        """The teleop screen's lines for the page: its words for the controller's health (CONTROL,
        holds), the clutch in the controller's terms, no separators or key map."""
        from impact_hal.nodes.teleop_screen import render

        if self.tracker is None:
            return [("waiting for the teleop node", "warn")]
        status = self.tracker.snapshot()
        lines = [line for line in render(status, ()) if line[0] and not line[0].startswith("---")]
        clutch = (
            ("CLUTCH   ENGAGED: the robot follows the controller (release the grip to pause)", "ok")
            if status.engaged
            else ("CLUTCH   released: the robot holds its target (hold the grip to move it)", "warn")
        )
        return [clutch if text.startswith("CLUTCH") else (text, style) for text, style in lines]

    def message(self) -> dict[str, Any]:
        """The ``feed`` message (docs/teleop.md, "The feed")."""
        with self._lock:
            force = self._force.copy()
            obs, cal = self._obs, self.calibration
        diag = self._diag
        magnitude = float(np.linalg.norm(force))
        r = cal.rotation
        out: dict[str, Any] = {
            "type": "feed",
            "v": 1,
            "stamp": obs.stamp if obs is not None else None,
            "gauge": {
                "force": round(magnitude, 3),
                "low": self.band.low,
                "high": self.band.high,
                "state": self.band.read(magnitude),
            },
            "haptic": round(self.band.haptic(magnitude), 4),
            "force": [round(float(v), 4) for v in force],
            "force_xr": [round(float(v), 4) for v in cal.to_xr_vector(force)],
            "tcp": None if obs is None else [round(float(v), 5) for v in obs.arm.tcp_pose.position],
            "tcp_xr": None,
            "k_st": None if diag is None else round(float(diag.k_st), 2),
            "holding": bool(diag.holding) if diag is not None else None,
            "ellipsoid": None,
            "calibration": cal.as_dict(),
            "camera": {"name": self.camera, "sent": self._frames_sent},
            "status": {"lines": [list(line) for line in self.status_lines()]},
        }
        if obs is not None and cal.calibrated:
            out["tcp_xr"] = [round(float(v), 5) for v in cal.to_xr_point(obs.arm.tcp_pose.position)]
        if diag is not None:
            e = ellipsoid(np.asarray(diag.stiffness)[:3, :3])
            out["ellipsoid"] = e.as_dict() | {"axes_xr": [[round(float(x), 5) for x in r.T @ a] for a in e.axes]}
        return out

    def encode_frame(self, frame: CameraFrame) -> bytes:
        """The frame as the panel's JPEG, `PANEL_SIZE` (resized if the camera's differs)."""
        from PIL import Image

        img = Image.fromarray(np.ascontiguousarray(frame.rgb))
        h, w = PANEL_SIZE
        if img.size != (w, h):
            img = img.resize((w, h), Image.Resampling.BILINEAR)
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=self.jpeg_quality)
        return buf.getvalue()

    # ------------------------------------------------------------------ the sender thread

    def attach(self, node: Node, device: WebXRTeleop) -> None:
        """Subscribe `node` (the feed's own node object) and start sending to `device`'s pages."""
        from impact_hal.nodes.teleop_screen import StatusTracker
        from impact_hal.transport import keys
        from impact_hal.transport.messages import ControllerDiagnostics, EpisodeEvent, Health, RobotObservation
        from impact_hal.types import CameraFrame, ImpedanceTarget

        self.node, self.device = node, device
        self.tracker = StatusTracker(device)
        robot = node.robot
        node.subscribe(keys.state(robot), RobotObservation, self.on_state)
        node.subscribe(keys.diagnostics(robot), ControllerDiagnostics, self.on_diagnostics)
        node.subscribe(keys.health(robot), Health, self.tracker.on_health)
        node.subscribe(keys.episode(robot), EpisodeEvent, self.on_episode)
        node.subscribe(keys.target(robot), ImpedanceTarget, self.on_target)
        if self.camera:
            node.subscribe(keys.camera(robot, self.camera), CameraFrame, self.on_frame)
        self._thread = threading.Thread(target=self._run, name="webxr-feed", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._frame_new.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        next_feed = self.clock()
        while not self._stop.is_set():
            self._frame_new.wait(max(0.0, next_feed - self.clock()))
            if self._stop.is_set():
                return
            try:
                now = self.clock()
                if self._frame_new.is_set():
                    self._frame_new.clear()
                    self._send_frame(now)
                if now >= next_feed:
                    next_feed = max(next_feed + 1.0 / FEED_RATE, now)
                    if self.device is not None:
                        self.device.publish(self.message())
            except Exception:  # the page is a view: a failure here must not stop the teleop node
                log.exception("teleop page feed failed")
                time.sleep(0.1)

    def _send_frame(self, now: float) -> None:
        frame = self._frame
        if frame is None or self.device is None or now < self._next_frame or not self.device.frames_wanted:
            return
        self._frame = None
        self._next_frame = now + 1.0 / self.camera_fps - 0.004  # a little slack: the camera's own rate wins
        self.device.publish_frame(self.encode_frame(frame), self._frames_sent, frame.stamp)
        self._frames_sent += 1


# ---------------------------------------------------------------------------- the command


class VRTeleop:
    """The running command: the teleop node, its device and the page feed (`build`)."""

    def __init__(self, node: TeleopNode, device: WebXRTeleop, feed: PageFeed, feed_node: Node) -> None:
        self.node = node
        self.device = device
        self.feed = feed
        self.feed_node = feed_node

    def urls(self) -> list[str]:
        """The addresses to open: loopback, or the LAN address for a host on all interfaces."""
        host = self.device.host
        if host in ("0.0.0.0", "::"):
            lan = lan_address()
            return [self.device.url(lan)] if lan else [self.device.url()]
        return [self.device.url()]

    @property
    def name(self) -> str:
        return self.node.name

    @property
    def uptime(self) -> float:
        return self.node.uptime

    def counters(self) -> dict[str, int]:
        return self.node.counters()

    def summary(self) -> dict[str, Any]:
        """The run summary's own part (`node_summary`): the page's stream and feed counters."""
        pose, feed = self.device.stats, self.device.feed_stats
        return {
            "page": {
                "pose_received": pose.received,
                "pose_accepted": pose.accepted,
                "pose_dropped": pose.dropped,
                "feed_texts": feed.texts,
                "feed_frames": feed.frames,
                "controls": feed.controls,
                "controls_dropped": feed.controls_dropped,
                "handshakes_refused": feed.rejected,
                "calibration": self.feed.calibration.as_dict(),
            },
            "operator": {"steps": self.node.steps, "targets": self.node.targets, "episode": self.node.episode},
        }

    def run(self) -> int:
        """Print the `banner`, run the teleop node until it stops, then stop the feed."""
        for line in banner(self):
            print(line, flush=True)
        try:
            return self.node.run()
        finally:
            self.feed.close()
            self.feed_node.close()

    def close(self) -> None:
        """Stop everything without running (tests, a failed start)."""
        self.feed.close()
        self.feed_node.close()
        self.node.close()
        self.node.operator.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``impact teleop vr`` (the teleop node's, and the page's)."""
    from impact_hal.nodes.common import add_band_argument, add_common_arguments
    from impact_hal.nodes.teleop import add_episode_arguments

    add_common_arguments(p, name="teleop", config_required=False)
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default loopback; 0.0.0.0: the LAN)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"HTTPS port of the page (default {DEFAULT_PORT})")
    p.add_argument("--token", default=None, help="the page's access token (default: a new random one per run)")
    p.add_argument("--cert-dir", type=Path, default=None, help="certificate folder (~/.config/impact_hal/webxr)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE, help="device / target rate, Hz (default 72)")
    p.add_argument(
        "--max-age",
        type=float,
        default=0.25,
        help="s without a pose message after which the clutch reads released (default 0.25)",
    )
    p.add_argument("--camera", default="wrist", help="camera shown in the panel (default wrist; '' for none)")
    p.add_argument("--camera-fps", type=float, default=30.0, help="most panel frames per second (default 30)")
    p.add_argument("--jpeg-quality", type=int, default=75, help="JPEG quality of the panel frames (default 75)")
    add_band_argument(p, "force gauge band on |F_ext|, N (default: the task operator's gauge band, 12 36)")
    add_episode_arguments(p)
    p.add_argument(
        "--screen", choices=("auto", "off"), default="auto", help="the teleop screen in this terminal (default auto)"
    )


def add_teleop_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """``impact teleop vr [OPTIONS]`` (cli.py): the options are parsed by `main`, as a node's."""
    p = sub.add_parser(
        "teleop",
        help="teleoperate from a device this command serves (vr: the WebXR headset page)",
        description="Serve a teleop device and run a teleop node over it; see impact teleop vr --help.",
    )
    p.add_argument("device", choices=("vr",), help="vr: the WebXR page for a headset, over HTTPS")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the device's options (impact teleop vr --help)")
    p.set_defaults(func=lambda args: main(args.rest))


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``impact teleop vr``."""
    p = argparse.ArgumentParser(prog="impact teleop vr", description=(__doc__ or "").split("\n\n")[0])
    add_arguments(p)
    return p


def _band(args: argparse.Namespace) -> ForceBand:
    if args.band is None:
        from impact_hal.tasks import GaugeBand

        g = GaugeBand()
        return ForceBand(g.low, g.high)
    try:
        return ForceBand(*args.band)
    except ValueError as exc:
        raise ConfigError(f"--band: {exc}") from None


def _check(args: argparse.Namespace) -> None:
    from impact_hal.transport.keys import validate_name

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be in [0, 65535], got {args.port}")
    if not 0.0 < args.camera_fps <= 60.0:
        raise ConfigError(f"--camera-fps must be in (0, 60], got {args.camera_fps}")
    if not (math.isfinite(args.max_age) and args.max_age > 0.0):
        raise ConfigError(f"--max-age must be > 0 s, got {args.max_age}")
    if not 1 <= args.jpeg_quality <= 95:
        raise ConfigError(f"--jpeg-quality must be in [1, 95], got {args.jpeg_quality}")
    if args.camera:
        validate_name(args.camera, "--camera")
    if args.token == "" and not _is_loopback(args.host):
        raise ConfigError("--token '' (no token) is allowed only on a loopback --host: anyone on the LAN could drive")


def build(args: argparse.Namespace, config: ImpactConfig, certificate: Certificate | None = None) -> VRTeleop:
    """The device, the teleop node over it and the page feed, from the command's options."""
    from impact_hal.nodes.common import node_transport
    from impact_hal.nodes.operators import ClutchOperator
    from impact_hal.nodes.teleop import TeleopNode, first_episode
    from impact_hal.teleop.clutch import ClutchMapper
    from impact_hal.transport.node import Node

    _check(args)
    band = _band(args)
    episode = first_episode(args)
    hosts = [args.host]
    if args.host in ("0.0.0.0", "::"):
        hosts.append(lan_address() or "")
    cert = certificate if certificate is not None else ensure_certificate(args.cert_dir, hosts)
    token = args.token if args.token is not None else secrets.token_urlsafe(12)
    clutch = ClutchConfig(device_to_robot=OPENXR_TO_ROBOT)
    feed = PageFeed(band, Calibration(clutch.device_to_robot), args.camera, args.camera_fps, args.jpeg_quality)
    device = WebXRTeleop(cert, args.host, args.port, token=token, max_age=args.max_age, on_control=feed.on_control)
    operator = ClutchOperator(device, ClutchMapper(clutch), TASK, episodes=0)  # connects: the page is served
    try:
        node = TeleopNode(
            operator,
            config.robot,
            name=args.name,
            rate=args.rate,
            pace="wall",
            episode=episode,
            transport=node_transport(config, args),
            handle_signals=True,
            screen=args.screen != "off",
        )
    except BaseException:
        operator.close()
        raise
    try:
        feed_node = Node(f"{args.name}-page", config.robot, session=node.session, health_period=None)
        feed.attach(feed_node, device)
    except BaseException:
        node.close()
        operator.close()
        raise
    return VRTeleop(node, device, feed, feed_node)


def banner(app: VRTeleop) -> list[str]:
    """What the command prints before it runs: where to open the page, the certificate, and a
    warning when it listens beyond loopback."""
    dev = app.device
    cert = dev.certificate
    urls = app.urls()
    lines = [f"impact teleop vr: open {urls[0]} in the headset's browser (accept the self-signed certificate once)"]
    if cert is not None:
        made = "new" if cert.created else "reused"
        lines.append(f"  certificate {cert.cert} ({made}), SHA-256 {cert.fingerprint}")
    if not _is_loopback(dev.host):
        lines.append(
            f"WARNING: the teleop page listens on {dev.host}, beyond this machine: anyone on the network with the "
            f"address {urls[0]} can drive the robot. Use a trusted network and stop this command when done."
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """``impact teleop vr``: serve the page and run the teleop node until Ctrl-C (`run_node`: bad
    input is one error line and exit 2; ``--summary`` as every node)."""
    from impact_hal.nodes.common import run_node

    return run_node(build_parser(), argv, build)
