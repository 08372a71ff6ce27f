"""The camera node: draws a simulated robot's cameras in its own process, from the scene
snapshots the controller publishes, and publishes the frames.

``python -m impact_hal.nodes.camera --config FILE [--cameras wrist back] [--queue N]``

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

Frames of 230 kB (240x320 RGB) go through Zenoh's shared memory between processes of one host
(its transport optimisation moves every payload above 3 kB into a shared pool; on by default
in our sessions, docs/wire.md) and over the network otherwise, with no setting to change.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from impact_hal.errors import ConfigError, ImpactError
from impact_hal.nodes.common import node_parser, node_transport, run_node
from impact_hal.transport import keys
from impact_hal.transport.node import Node
from impact_hal.types import CameraFrame, SceneSnapshot

if TYPE_CHECKING:
    from impact_hal.backends.render import SceneRenderer
    from impact_hal.config import ImpactConfig
    from impact_hal.transport.session import TransportConfig

__all__ = ["CameraNode", "build_parser", "main"]

log = logging.getLogger(__name__)

RENDER_SAMPLES = 4096  # render times kept for the summary's percentiles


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
        times = np.array(self._render_s) * 1e3
        render = (
            {
                "p50_ms": round(float(np.percentile(times, 50)), 2),
                "p99_ms": round(float(np.percentile(times, 99)), 2),
                "n": int(times.size),
            }
            if times.size
            else None
        )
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


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("camera", __doc__)
    p.add_argument("--robot", default=None, help="robot name (default: the config's)")
    p.add_argument("--cameras", nargs="+", default=None, help="cameras to draw (default: all of the config's)")
    p.add_argument("--queue", type=int, default=2, help="snapshots waiting at most; older ones are dropped")
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> CameraNode:
    from impact_hal.backends.render import SceneRenderer

    known = [c.name for c in config.cameras]
    if args.cameras is not None:
        unknown = [c for c in args.cameras if c not in known]
        if unknown:
            raise ConfigError(f"--cameras: {unknown} not in the config; its cameras: {known}")
    if not known:
        raise ConfigError(f"{args.config}: the config has no cameras to draw")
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
