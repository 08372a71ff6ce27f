"""The camera node: a robot's cameras in their own process, drawn from the scene snapshots the
controller publishes (simulation) or read from the devices (real hardware), published as frames.

``python -m impact_hal.nodes.camera --config FILE [--cameras wrist back] [--queue N] [--state-timeout S]``

Which one is decided by what the configured backend can do: a backend that poses a scene from a
snapshot (`impact_hal.backends.render.renders_snapshots`) is rendered (`CameraNode`); one that
cannot and whose ``[backend]`` has ``camera_devices`` (the real rig) has its devices opened here
(`DeviceCameraNode`, below), with the controller run as ``--cameras node`` so that it holds none.

The controller, run with ``--cameras snapshot``, publishes a `SceneSnapshot` on ``snapshot`` at
each camera instant (``--camera-fps``) instead of rendering; this node keeps its own copy of the
scene, built from the same config and scene description (`impact_hal.backends.render.SceneRenderer`),
poses it as each snapshot says, renders the cameras it serves and publishes each `CameraFrame`
on ``camera/<name>``, stamped with the snapshot's backend time. So the 1 kHz loop never waits
for a render, and physics and rendering run on different cores. Several nodes can split the
cameras between them (``--cameras``), one process each.

Snapshots are rendered in arrival order. When rendering falls behind (more than ``--queue``
waiting), the oldest are dropped and counted (``camera.snapshots_dropped``): in realtime a late
frame is worth less than a current one. In lockstep the controller waits for the policy, which
waits for the frames of its state (``--frame-wait``), so the queue never grows and no snapshot
is dropped: the same seed gives the same frames.

Real cameras (`DeviceCameraNode`): the node opens the cameras it serves with the same
`make_camera` / `CameraDeviceConfig` the FCI robot uses (`FrankaRobot.cameras_without_arm`), each
read by its reader thread, and publishes every new frame once, as it comes, on ``camera/<name>``
(a frame still waiting when the next one of its camera comes is replaced and counted,
``camera.frames_dropped``). A frame carries the robot-clock time of its capture: the node follows
the controller's ``state`` stream and maps its local ``time.monotonic`` to robot time with the
maximum of ``stamp - arrival`` over a 2 s window (`impact_hal.nodes.robot_clock.RobotClock`, its
error bound in docs/real_robot.md). The reader thread stamps the capture with the local clock
(the `StreamingCamera` clock hook is ``time.monotonic``) and the node maps it to robot time when
it publishes, with the offset known then. Before the first state, no frame is published: there
is no robot time to stamp it with, nor a pose for a flange camera. Frames captured before the
first state arrived are dropped and counted (``camera.frames_before_state``), the wait is logged
once, and after ``--state-timeout`` s (30; 0 waits forever) without any state the node exits 1.
A flange-mounted camera's extrinsics come from the TCP pose of the state nearest its capture
(`StateHistory`; flange = TCP * (F_T_EE * ee_to_tcp)^-1 from the config). A camera that stops
(``stale_after``) or whose reader fails is counted (``camera.stale``, ``camera.errors``) and shown
in health. A camera's stamps only increase: when the offset estimate falls between two captures
by more than their spacing (its best sample left the window), the later frame is stamped 1 us
after the earlier one (counted, ``camera.stamps_held``).

Frames of 230 kB (240x320 RGB) go through Zenoh's shared memory between processes of one host
(its transport optimisation moves every payload above 3 kB into a shared pool; on by default
in our sessions, docs/wire.md) and over the network otherwise, with no setting to change.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from impact_hal.config import load_backend
from impact_hal.errors import ConfigError, DeviceError, ImpactError
from impact_hal.nodes.common import node_parser, node_transport, run_node, set_priority
from impact_hal.nodes.robot_clock import DEFAULT_WINDOW, RobotClock, StateHistory
from impact_hal.transport import keys
from impact_hal.transport.messages import RobotObservation, Status
from impact_hal.transport.node import Node
from impact_hal.types import CameraFrame, SceneSnapshot

if TYPE_CHECKING:
    from impact_hal.backends.render import SceneRenderer
    from impact_hal.config import ImpactConfig
    from impact_hal.interfaces import Camera
    from impact_hal.transport.session import TransportConfig

__all__ = ["CameraNode", "DeviceCameraNode", "build_parser", "main"]

log = logging.getLogger(__name__)

RENDER_SAMPLES = 4096  # render times kept for the summary's percentiles


def _percentiles_ms(samples: deque[float]) -> dict[str, float | int] | None:
    """p50 / p99 (ms) and the count of durations in seconds; None without any."""
    times = np.array(samples) * 1e3
    if not times.size:
        return None
    return {
        "p50_ms": round(float(np.percentile(times, 50)), 3),
        "p99_ms": round(float(np.percentile(times, 99)), 3),
        "n": int(times.size),
    }


class CameraNode(Node):
    """Renders `renderer`'s cameras for every snapshot of `robot` and publishes the frames."""

    def __init__(
        self,
        renderer: SceneRenderer,
        robot: str,
        *,
        name: str = "camera",
        queue: int = 2,
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
        **kwargs: Any,
    ) -> None:
        if isinstance(queue, bool) or not isinstance(queue, int) or queue < 1:
            raise ConfigError(f"--queue: at least 1 snapshot, got {queue!r}")
        super().__init__(name, robot, transport=transport, handle_signals=handle_signals, **kwargs)
        self.renderer = renderer
        self.queue = queue
        self._pending: deque[SceneSnapshot] = deque()
        self._cv = threading.Condition()
        self.snapshots = 0  # received
        self.snapshots_dropped = 0  # dropped because rendering fell behind
        self.frames_sent = 0
        self.render_errors = 0
        self._render_s: deque[float] = deque(maxlen=RENDER_SAMPLES)
        self._pubs = {c: self.publisher(keys.camera(robot, c), CameraFrame) for c in renderer.cameras}
        self.subscribe(keys.snapshot(robot), SceneSnapshot, self._on_snapshot)

    def _on_snapshot(self, snap: SceneSnapshot) -> None:
        with self._cv:
            self.snapshots += 1
            self._pending.append(snap)
            while len(self._pending) > self.queue:
                self._pending.popleft()
                self.snapshots_dropped += 1
            self._cv.notify()

    def spin(self) -> None:
        """Render each snapshot as it comes, until stopped."""
        while not self.stopping:
            with self._cv:
                if not self._pending:
                    self._cv.wait(0.1)
                    continue
                snap = self._pending.popleft()
            self.render(snap)

    def render(self, snap: SceneSnapshot) -> None:
        """Draw and publish the frames of one snapshot; a failed render is counted, not fatal."""
        t0 = time.perf_counter()
        try:
            frames = self.renderer.render(snap)
        except ImpactError as exc:
            self.render_errors += 1
            if self.render_errors in (1, 10, 100) or self.render_errors % 1000 == 0:
                n = self.render_errors
                log.warning("%s: render of t=%.6f s failed: %s (%d errors)", self.name, snap.stamp, exc, n)
            return
        self._render_s.append(time.perf_counter() - t0)
        for name, frame in frames.items():
            self._pubs[name].put(frame)
            self.frames_sent += 1

    def counters(self) -> dict[str, int]:
        return super().counters() | {
            "camera.snapshots": self.snapshots,
            "camera.snapshots_dropped": self.snapshots_dropped,
            "camera.frames_sent": self.frames_sent,
            "camera.render_errors": self.render_errors,
        }

    def summary(self) -> dict[str, Any]:
        """The camera part of the run summary (docs/processes.md, "Run summaries")."""
        render = _percentiles_ms(self._render_s)
        return {
            "camera": {
                "cameras": list(self.renderer.cameras),
                "snapshots": self.snapshots,
                "snapshots_dropped": self.snapshots_dropped,
                "frames_dropped": self.snapshots_dropped * len(self.renderer.cameras),
                "render_errors": self.render_errors,
                "render": render,
            }
        }

    def on_stop(self) -> None:
        self.renderer.close()


class DeviceCameraNode(Node):
    """Reads a real robot's cameras and publishes each frame, stamped in robot time (module
    docstring). The cameras are built by the backend class's ``cameras_without_arm`` from
    `config` and connected here (each waits for its first frame); `close` disconnects them."""

    CHECK_PERIOD = 0.2  # s between two checks of the cameras' health and of the state's arrival

    def __init__(
        self,
        config: ImpactConfig,
        cameras: Sequence[str] | None = None,
        *,
        name: str = "camera",
        robot: str | None = None,
        state_timeout: float = 30.0,
        window: float = DEFAULT_WINDOW,
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
        **kwargs: Any,
    ) -> None:
        if not state_timeout >= 0.0:
            raise ConfigError(f"--state-timeout: >= 0 s (0: wait forever), got {state_timeout}")
        build = getattr(load_backend(config.backend.name), "cameras_without_arm", None)
        if build is None or not config.backend.options.get("camera_devices"):
            raise ConfigError(
                f"backend {config.backend.name!r} neither renders scene snapshots nor has [backend] "
                "camera_devices: this config has no camera a camera node can draw or read"
            )
        robot_name = robot or config.robot
        super().__init__(name, robot_name, transport=transport, handle_signals=handle_signals, **kwargs)
        self.state_timeout = float(state_timeout)
        self.clock = RobotClock(window)
        self.history = StateHistory()
        self._cv = threading.Condition()
        self._pending: dict[str, CameraFrame] = {}
        self.frames_sent: dict[str, int] = {}
        self.frames_dropped = 0  # replaced before they were published (the publisher fell behind)
        self.frames_before_state = 0  # captured before the first state: no robot time to stamp them with
        self.stale = 0  # times a camera went quiet for longer than its stale_after
        self.errors = 0  # reader failures and failed publications
        self.stamps_held = 0  # stamps moved up to keep a camera's stamps increasing (_publish)
        self._last_stamp: dict[str, float] = {}  # per camera, the last stamp published
        self._epoch = 0  # the clock's resets when _last_stamp was filled
        self.failure = ""
        self._latency: deque[float] = deque(maxlen=RENDER_SAMPLES)  # capture -> put, local s
        self._bad: dict[str, str] = {}  # camera -> what is wrong with it now
        self.cams: dict[str, Camera] = {}
        try:
            self.cams = dict(
                build(
                    config.backend.options,
                    config.cameras,
                    names=None if cameras is None else list(cameras),
                    tcp=self._tcp_at_capture,
                    clock=time.monotonic,
                    on_frame=self._on_frame,
                )
            )
            self.frames_sent = dict.fromkeys(self.cams, 0)
            self._pubs = {c: self.publisher(keys.camera(robot_name, c), CameraFrame) for c in self.cams}
            self.subscribe(keys.state(robot_name), RobotObservation, self._on_state)
            for cam in self.cams.values():
                cam.connect()
        except BaseException:
            self._disconnect()
            self.close()
            raise

    # -- threads: Zenoh (state), the cameras' readers (frames) ---------------------------------

    def _on_state(self, obs: RobotObservation) -> None:
        arrival = time.monotonic()
        self.history.add(obs)  # before the clock: a capture after `synced_at` finds a pose
        self.clock.observe(obs.stamp, arrival)

    def _tcp_at_capture(self) -> tuple[np.ndarray, float] | None:
        return self.history.nearest(self.clock.now())

    def _on_frame(self, frame: CameraFrame) -> None:
        synced_at = self.clock.synced_at
        if synced_at is None or frame.stamp < synced_at:
            with self._cv:
                self.frames_before_state += 1
            return
        with self._cv:
            if frame.name in self._pending:
                self.frames_dropped += 1
            self._pending[frame.name] = frame
            self._cv.notify()

    # -- the node's thread ----------------------------------------------------------------------

    def spin(self) -> None:
        """Publish each frame as it comes; check the cameras and the state stream between."""
        start = time.monotonic()
        next_check = start
        waiting_logged = False
        while not self.stopping:
            with self._cv:
                if not self._pending:
                    self._cv.wait(self.CHECK_PERIOD / 2)
                frames, self._pending = list(self._pending.values()), {}
            for frame in frames:
                self._publish(frame)
            now = time.monotonic()
            if now < next_check:
                continue
            next_check = now + self.CHECK_PERIOD
            self._check_cameras()
            if not self.clock.synced:
                if not waiting_logged:
                    waiting_logged = True
                    log.info(
                        "%s: waiting for the controller's state on %s: no frame is published before it "
                        "(its robot time stamps them)",
                        self.name,
                        keys.state(self.robot),
                    )
                if self.state_timeout > 0.0 and now - start > self.state_timeout:
                    self.failure = (
                        f"no state on {keys.state(self.robot)} within {self.state_timeout:.0f} s "
                        "(is the controller running, as --cameras node?)"
                    )
                    log.error("%s: %s", self.name, self.failure)
                    return
            elif waiting_logged:
                waiting_logged = False
                log.info("%s: robot clock offset %.6f s; publishing frames", self.name, self.clock.offset() or 0.0)

    def _publish(self, frame: CameraFrame) -> None:
        synced_at = self.clock.synced_at
        stamp = self.clock.to_robot(frame.stamp)
        if stamp is None or synced_at is None or frame.stamp < synced_at:  # a new clock epoch since the capture
            with self._cv:
                self.frames_before_state += 1
            return
        if self.clock.resets != self._epoch:  # a restarted controller: stamps start again
            self._epoch = self.clock.resets
            self._last_stamp.clear()
        last = self._last_stamp.get(frame.name)
        if last is not None and stamp <= last:
            # The offset estimate fell (its best sample left the window) by more than the time
            # between two captures: keep the capture order, a camera's stamps only increase.
            stamp = last + 1e-6
            self.stamps_held += 1
        self._last_stamp[frame.name] = stamp
        try:
            self._pubs[frame.name].put(dataclasses.replace(frame, stamp=stamp))
        except ImpactError as exc:
            self.errors += 1
            if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                log.warning("%s: publishing %s failed: %s (%d errors)", self.name, frame.name, exc, self.errors)
            return
        self.frames_sent[frame.name] += 1
        self._latency.append(time.monotonic() - frame.stamp)

    def _check_cameras(self) -> None:
        """Read each camera once: a stale one or a failed reader is counted on the change and
        shown in health until it recovers."""
        from impact_hal.backends.fci.errors import StaleFrameError  # the devices' own error

        for name, cam in self.cams.items():
            was = self._bad.get(name)
            try:
                cam.read()
            except DeviceError as exc:
                what = "stale" if isinstance(exc, StaleFrameError) else "failed"
                if was is None or not was.startswith(what):
                    if what == "stale":
                        self.stale += 1
                    else:
                        self.errors += 1
                    log.warning("%s: camera %s: %s", self.name, name, exc)
                self._bad[name] = f"{what}: {exc}"
                continue
            if was is not None:
                log.info("%s: camera %s streams again", self.name, name)
                del self._bad[name]

    # -- reporting ------------------------------------------------------------------------------

    def health_status(self) -> tuple[Status, str]:
        status, detail = super().health_status()
        if self.failure:
            return Status.FAULT, self.failure
        if self._bad:
            worst = Status.FAULT if any(v.startswith("failed") for v in self._bad.values()) else Status.DEGRADED
            return max(status, worst), "; ".join(f"{k} {v}" for k, v in sorted(self._bad.items()))
        if not self.clock.synced:
            return max(status, Status.DEGRADED), f"waiting for the state on {keys.state(self.robot)}"
        age = self.clock.age()
        if age > 1.0:
            return max(status, Status.DEGRADED), f"no state for {age:.1f} s: frames keep the last clock offset"
        return status, detail

    def counters(self) -> dict[str, int]:
        with self._cv:
            dropped, before = self.frames_dropped, self.frames_before_state
        return super().counters() | {
            "camera.frames_sent": sum(self.frames_sent.values()),
            "camera.frames_dropped": dropped,
            "camera.frames_before_state": before,
            "camera.stale": self.stale,
            "camera.errors": self.errors,
            "camera.stamps_held": self.stamps_held,
            "clock.states": self.clock.samples,
            "clock.resets": self.clock.resets,
        }

    def summary(self) -> dict[str, Any]:
        """The camera part of the run summary (docs/processes.md, "Run summaries")."""
        offset = self.clock.offset()
        return {
            "camera": {
                "cameras": list(self.cams),
                "source": "devices",
                "frames_sent": dict(self.frames_sent),
                "frames_dropped": self.frames_dropped,
                "frames_before_state": self.frames_before_state,
                "stale": self.stale,
                "errors": self.errors,
                "stamps_held": self.stamps_held,
                "latency": _percentiles_ms(self._latency),  # capture to put, on this host's clock
                "clock": {
                    "offset_s": None if offset is None else round(offset, 6),
                    "window_s": self.clock.window,
                    "states": self.clock.samples,
                    "resets": self.clock.resets,
                },
            }
        }

    def run(self) -> int:
        code = super().run()
        return code or (1 if self.failure else 0)

    def on_stop(self) -> None:
        self._disconnect()

    def _disconnect(self) -> None:
        for name, cam in self.cams.items():
            if cam.is_connected:
                try:
                    cam.disconnect()
                except Exception as exc:
                    log.warning("%s: closing camera %s: %s", self.name, name, exc)


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("camera", __doc__, priority=None)
    p.add_argument("--robot", default=None, help="robot name (default: the config's)")
    p.add_argument("--cameras", nargs="+", default=None, help="cameras to draw (default: all of the config's)")
    p.add_argument("--queue", type=int, default=2, help="snapshots waiting at most; older ones are dropped")
    p.add_argument(
        "--state-timeout",
        type=float,
        default=30.0,
        help="real cameras: s to wait for the controller's first state before exiting 1 (0: forever)",
    )
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> CameraNode | DeviceCameraNode:
    from impact_hal.backends.render import SceneRenderer, renders_snapshots

    known = [c.name for c in config.cameras]
    if args.cameras is not None:
        unknown = [c for c in args.cameras if c not in known]
        if unknown:
            raise ConfigError(f"--cameras: {unknown} not in the config; its cameras: {known}")
        if len(set(args.cameras)) != len(args.cameras):
            raise ConfigError(f"--cameras: each camera once, got {args.cameras}")
    if not known:
        raise ConfigError(f"{args.config}: the config has no cameras to draw")
    renders = renders_snapshots(config)
    # Rendering must never delay the control loop: by default it only gets the CPU time the
    # other nodes leave. Real cameras stamp frames as they come, so their readers keep normal time.
    if args.priority is None:  # not given: run_node left it to this node
        set_priority("background" if renders else "normal", args.name)
    if not renders:  # the real rig: read the devices here
        return DeviceCameraNode(
            config,
            args.cameras,
            name=args.name,
            robot=args.robot,
            state_timeout=args.state_timeout,
            transport=node_transport(config, args),
            handle_signals=True,
        )
    renderer = SceneRenderer(config, args.cameras)
    try:
        return CameraNode(
            renderer,
            args.robot or config.robot,
            name=args.name,
            queue=args.queue,
            transport=node_transport(config, args),
            handle_signals=True,
        )
    except BaseException:
        renderer.close()
        raise


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
