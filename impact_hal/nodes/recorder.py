"""The recorder node: a LeRobot v3.0 dataset of one robot's graph, from Zenoh only.

``python -m impact_hal.nodes.recorder --config FILE --out DIR [--task wipe] [--fps 50]``

It subscribes to ``state``, ``camera/*``, ``diagnostics`` (the applied ``k_st``), ``target``
and ``episode``. An ``EpisodeEvent`` START opens an episode; from its first state on, one frame
is written at every ``1 / fps`` boundary of the state stamps (backend time), sample-and-hold of
the newest message of each stream at that boundary: the state at (or just before) it, the last
frame of each camera, the last diagnostics and target. RETAIN saves the episode, DISCARD drops
it.

Clutch pauses are cut as ``impact record`` cuts them (`impact_hal.recording.EpisodeRecorder`):
PAUSE / RESUME events inside the episode (the teleop node's clutch, docs/wire.md) say when the
clutch was released and engaged, in backend time. A frame is kept only if the clutch was engaged
at the stamp of the target it holds (the step that produced its action: ``impact record`` pairs
each frame's target and ``recording_active`` from one poll the same way); a pause is cut out of
the time line, so the first frame after it comes ``1 / fps`` after the last one before it, and
timestamps stay ``frame_index / fps`` apart. An episode starts engaged; without PAUSE events
(a policy, a scripted operator without a clutch) every frame is kept.

Every writer call runs on one worker thread (add_frame may wait for the video encoders);
SIGINT / SIGTERM finalize the dataset, dropping only the unfinished episode (committed ones
always load: the writer is crash-safe).
"""

from __future__ import annotations

import argparse
import bisect
import logging
import queue
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from impact_hal.dataset import LeRobotWriter, imp_act_features
from impact_hal.dataset.features import ACTION, STATE, action_vector, camera_key, state_vector
from impact_hal.errors import ImpactError
from impact_hal.nodes.common import node_parser, node_transport, run_node
from impact_hal.transport import keys
from impact_hal.transport.messages import ControllerDiagnostics, EpisodeEvent, EpisodeKind, RobotObservation
from impact_hal.transport.node import Node
from impact_hal.types import CameraFrame, GripperState, ImpedanceTarget

if TYPE_CHECKING:
    from impact_hal.config import ImpactConfig
    from impact_hal.transport.session import TransportConfig

__all__ = ["RecorderNode", "main"]

log = logging.getLogger(__name__)

EPS = 1e-6  # s: a state this close to a boundary is at it


class RecorderNode(Node):
    """Keeps the newest message per stream (Zenoh threads) and writes frames on a worker thread."""

    def __init__(
        self,
        out: str | Path,
        robot: str = "panda",
        *,
        cameras: tuple[tuple[str, int, int], ...] = (("wrist", 240, 320), ("back", 240, 320)),
        fps: int = 50,
        task: str = "task",
        name: str = "recorder",
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
        queue_size: int = 1024,
        writer_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(name, robot, transport=transport, handle_signals=handle_signals)
        self.cams = tuple(c for c, _, _ in cameras)
        sizes = {(h, w) for _, h, w in cameras}
        if len(sizes) != 1:
            raise ImpactError(f"recorder: all cameras need one image size, got {sorted(sizes)}")
        ((h, w),) = sizes
        self.shape = (h, w, 3)
        self.fps = int(fps)
        self.period = None  # no tick: the state callback drives the frames
        self.default_task = task
        try:
            self.writer = LeRobotWriter(
                out, self.fps, imp_act_features(h, w, self.cams), robot, **(writer_options or {})
            )
        except Exception:
            self.close()
            raise
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue(queue_size)
        self._latest_lock = threading.Lock()  # the latest inputs (not Node._lock, which guards the key counters)
        self._frames: dict[str, CameraFrame] = {}
        self._diag: ControllerDiagnostics | None = None
        self._target: ImpedanceTarget | None = None
        self._grip: float | None = None
        self._prev: RobotObservation | None = None
        self._recording = False
        self._task = task
        self._t0: float | None = None
        self._k = 0  # next boundary: t0 + k / fps
        self._clutch: list[tuple[float, bool]] = []  # (stamp, engaged) edges of the open episode
        self._offset = 0.0  # s of backend time cut out of the episode (clutch pauses)
        self._last_ts: float | None = None  # timestamp of the episode's last kept frame
        self._paused = False
        self.counts = {"frames": 0, "saved": 0, "discarded": 0, "dropped": 0, "skipped": 0, "failed": 0, "cut": 0}
        self._worker = threading.Thread(target=self._work, name=f"{name}-writer", daemon=True)
        self._worker.start()
        self.subscribe(keys.state(robot), RobotObservation, self._on_state)
        self.subscribe(keys.cameras_all(robot), CameraFrame, self._on_frame)
        self.subscribe(keys.diagnostics(robot), ControllerDiagnostics, self._on_diag)
        self.subscribe(keys.target(robot), ImpedanceTarget, self._on_target)
        self.subscribe(keys.episode(robot), EpisodeEvent, self._on_event)

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_frame(self, frame: CameraFrame) -> None:
        if frame.name in self.cams and frame.rgb.shape == self.shape:
            self._frames[frame.name] = frame

    def _on_diag(self, diag: ControllerDiagnostics) -> None:
        self._diag = diag

    def _on_target(self, target: ImpedanceTarget) -> None:
        if target.gripper is not None:
            self._grip = float(target.gripper.width)
        self._target = target

    def _on_event(self, event: EpisodeEvent) -> None:
        with self._latest_lock:
            if event.kind == EpisodeKind.START:
                if self._recording:
                    self._post(self._discard)
                self._recording, self._t0, self._k = True, None, 0
                self._clutch, self._offset, self._last_ts, self._paused = [], 0.0, None, False
                self._task = event.task or self.default_task
            elif event.kind in (EpisodeKind.PAUSE, EpisodeKind.RESUME):
                if self._recording:
                    bisect.insort(self._clutch, (event.stamp, event.kind == EpisodeKind.RESUME))
            elif self._recording:
                self._recording = False
                self._post(self._save if event.kind == EpisodeKind.RETAIN else self._discard)

    def _on_state(self, obs: RobotObservation) -> None:
        with self._latest_lock:
            prev, self._prev = self._prev, obs
            if not self._recording:
                return
            if self._t0 is None:
                if self._diag is None or self._target is None or any(c not in self._frames for c in self.cams):
                    return  # wait until every stream has spoken
                self._t0 = obs.stamp
            while True:
                b = self._t0 + self._k / self.fps
                if obs.stamp < b - EPS:
                    return
                held = obs if obs.stamp <= b + EPS or prev is None else prev
                self._emit(held, b)
                self._k += 1

    def _engaged_at(self, stamp: float) -> bool:
        """The clutch at backend time `stamp`: the last edge at or before it (engaged before any)."""
        engaged = True
        for t, e in self._clutch:
            if t > stamp + EPS:
                break
            engaged = e
        return engaged

    def _emit(self, obs: RobotObservation, stamp: float) -> None:
        """Snapshot the held messages at boundary `stamp` and queue the frame, unless the clutch
        was released when its target was made (lock held)."""
        target, diag = self._target, self._diag
        if target is None or diag is None:  # _on_state waits for both before the first frame
            return
        if not self._engaged_at(target.stamp):
            self.counts["cut"] += 1
            self._paused = self._last_ts is not None
            return
        if self._paused and self._last_ts is not None:  # resume right after the last kept frame
            self._offset = stamp - (self._last_ts + 1.0 / self.fps)
            self._paused = False
        stamp -= self._offset
        gripper = obs.gripper or GripperState(0.0, 0.0, 0.0, False, obs.stamp)
        grip = self._grip if self._grip is not None else gripper.width
        try:
            frame: dict[str, Any] = {
                STATE: state_vector(obs.arm, gripper, obs.wrench),
                ACTION: action_vector(target, diag.k_st, grip),
                "timestamp": stamp,
            }
        except ValueError:
            self.counts["skipped"] += 1
            return
        for cam in self.cams:
            frame[camera_key(cam)] = np.asarray(self._frames[cam].rgb)
        self._last_ts = stamp
        task = self._task
        self._post(lambda: self._add(frame, task))

    # ------------------------------------------------------------------ writer thread

    def _post(self, job: Callable[[], None]) -> None:
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            self.counts["dropped"] += 1

    def _add(self, frame: dict[str, Any], task: str) -> None:
        self.writer.add_frame(frame, task=task)
        self.counts["frames"] += 1

    def _save(self) -> None:
        if self.writer.episode_frames:
            index = self.writer.save_episode()
            self.counts["saved"] += 1
            log.info("%s: saved episode %d (%d frames in the dataset)", self.name, index, self.writer.num_frames)
        else:
            self.writer.discard_episode()

    def _discard(self) -> None:
        self.writer.discard_episode()
        self.counts["discarded"] += 1

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception:
                self.counts["failed"] += 1
                log.exception("%s: writer job failed; dropping the episode", self.name)
                try:
                    self.writer.discard_episode()
                except Exception:
                    log.exception("%s: discard failed", self.name)
                with self._latest_lock:
                    self._recording = False

    def flush(self, timeout: float = 30.0) -> None:
        """Wait until every queued job ran (tests)."""
        done = threading.Event()
        self._jobs.put(done.set, timeout=timeout)
        done.wait(timeout)

    def counters(self) -> dict[str, int]:
        """Health counters: this run's counts, and `recorder.episodes`, the dataset's total
        (resumed episodes included): where a restarted teleop node continues its numbering."""
        own = {f"recorder.{k}": v for k, v in self.counts.items()}
        return {**super().counters(), **own, "recorder.episodes": self.writer.num_episodes}

    def summary(self) -> dict[str, Any]:
        """The recorder's part of its run summary (`nodes.common.node_summary`): the dataset, its
        episodes in total, and this run's counts (frames, saved, discarded, dropped, ...)."""
        return {
            "dataset": str(self.writer.root),
            "episodes_total": self.writer.num_episodes,
            "recorded": dict(self.counts),
        }

    def on_stop(self) -> None:
        """Finish the queue, drop an unfinished episode, finalize the dataset."""
        with self._latest_lock:
            self._recording = False
        self._jobs.put(None)
        self._worker.join(60.0)
        self.writer.finalize(discard_pending=True)
        log.info("%s: %s -> %s", self.name, self.counts, self.writer.root)


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("recorder", __doc__)
    p.add_argument("--out", required=True, help="dataset folder (new or empty, or an existing one with --resume)")
    p.add_argument("--fps", type=int, default=50, help="frames per second of backend time (default 50)")
    p.add_argument("--task", default=None, help="task string when the episode event has none (default: the scene)")
    p.add_argument("--resume", action="store_true", help="append to an existing dataset")
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> RecorderNode:
    cams = tuple((c.name, c.height, c.width) for c in config.cameras)
    return RecorderNode(
        args.out,
        config.robot,
        cameras=cams,
        fps=args.fps,
        task=args.task or str(config.backend.options.get("scene") or "task"),
        name=args.name,
        transport=node_transport(config, args),
        handle_signals=True,
        writer_options={"resume": args.resume},
    )


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build, bad_input=(ImpactError, FileExistsError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
