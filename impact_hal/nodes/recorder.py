"""The recorder node: a LeRobot v3.0 dataset of one robot's graph, from Zenoh only.

``python -m impact_hal.nodes.recorder --config FILE --out DIR [--task wipe] [--fps 50]``

It subscribes to ``state``, ``camera/*``, ``diagnostics`` (the applied ``k_st``), ``target``
and ``episode``. An ``EpisodeEvent`` START opens an episode; from its first state on, one frame
is written at every ``1 / fps`` boundary of the state stamps (backend time), sample-and-hold by
stamp: the state at (or just before) the boundary, and of each camera, the diagnostics and the
targets the newest message stamped at or before it. A boundary is written once every stream is
known there (a message stamped at or after it has arrived: each stream arrives in stamp order),
so the pairing does not depend on which key's messages Zenoh delivered first, and a lockstep run
records the same dataset every time (tested); a stream silent for `JOIN_TIMEOUT` wall seconds
does not stall it (``late``). RETAIN saves the episode, DISCARD drops it.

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
import time
from collections import deque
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


HISTORY = 256  # recent messages kept per stream (5 s of 50 Hz diagnostics, 1 s of 250 Hz states)
FRAME_HISTORY = 64  # frames kept per camera: 2 s at 30 fps covers the join's wait (15 MB at 240x320)
JOIN_TIMEOUT = 2.0  # wall s a boundary waits for a stream before it takes what has come


def _append(history: deque[Any], msg: Any) -> None:
    """Add `msg` to a stream's history; a stamp going back (a restarted clock: a new episode)
    starts the history again, so a frame is never paired with a previous run's messages."""
    if history and msg.stamp < history[-1].stamp - EPS:
        history.clear()
    history.append(msg)


def _at(history: deque[Any], stamp: float, *, strict: bool = False) -> Any:
    """The newest message at or before `stamp`; if every one is later (a stream that started
    after the state), the oldest kept, or None when `strict`; None if there is none."""
    for msg in reversed(history):
        if msg.stamp <= stamp + EPS:
            return msg
    return None if strict or not history else history[0]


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
        self.period = 0.1  # the callbacks drive the frames; the tick only ends waits nothing else ends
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
        # recent messages of each stream, in arrival order (each stream arrives in stamp order)
        self._frames: dict[str, deque[CameraFrame]] = {c: deque(maxlen=FRAME_HISTORY) for c in self.cams}
        self._diags: deque[ControllerDiagnostics] = deque(maxlen=HISTORY)
        self._targets: deque[ImpedanceTarget] = deque(maxlen=HISTORY)
        self._grips: deque[ImpedanceTarget] = deque(maxlen=HISTORY)  # the targets that command the gripper
        self._states: deque[RobotObservation] = deque(maxlen=HISTORY)
        self._due: deque[tuple[float, float]] = deque()  # (boundary, wall s queued), oldest first
        self._end: tuple[EpisodeKind, float, float] | None = None  # the ending episode: (event, stamp, wall s)
        self._recording = False
        self._task = task
        self._t0: float | None = None
        self._k = 0  # next boundary: t0 + k / fps
        self._clutch: list[tuple[float, bool]] = []  # (stamp, engaged) edges of the open episode
        self._offset = 0.0  # s of backend time cut out of the episode (clutch pauses)
        self._last_ts: float | None = None  # timestamp of the episode's last kept frame
        self._paused = False
        self.counts = {
            "frames": 0,
            "saved": 0,
            "discarded": 0,
            "dropped": 0,
            "skipped": 0,
            "failed": 0,
            "cut": 0,
            "late": 0,
        }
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
            with self._latest_lock:
                _append(self._frames[frame.name], frame)
                self._drain()

    def _on_diag(self, diag: ControllerDiagnostics) -> None:
        with self._latest_lock:
            _append(self._diags, diag)
            self._drain()

    def _on_target(self, target: ImpedanceTarget) -> None:
        with self._latest_lock:
            _append(self._targets, target)
            if target.gripper is not None:
                _append(self._grips, target)
            self._drain()

    def _on_event(self, event: EpisodeEvent) -> None:
        with self._latest_lock:
            if event.kind == EpisodeKind.START:
                if self._end is not None:  # the previous episode's end is still settling: close it now
                    self._finish(force=True)
                if self._recording:
                    self._post(self._discard)
                # the frames are on the boundaries of the event's stamp (the state the operator
                # started at), whichever state arrived first
                self._recording, self._t0, self._k = True, float(event.stamp), 0
                self._due.clear()
                self._clutch, self._offset, self._last_ts, self._paused = [], 0.0, None, False
                self._task = event.task or self.default_task
            elif event.kind in (EpisodeKind.PAUSE, EpisodeKind.RESUME):
                if self._recording:
                    bisect.insort(self._clutch, (event.stamp, event.kind == EpisodeKind.RESUME))
            elif self._recording and self._end is None:
                # the episode ends at the event's stamp: its boundaries up to there are written once
                # they are known (the state, frames and target of that step may arrive after the event)
                self._end = (event.kind, float(event.stamp), time.monotonic())
                if event.kind == EpisodeKind.RETAIN:
                    self._drain()
                else:  # a discarded episode has nothing left to write
                    self._finish(force=True)

    def _on_state(self, obs: RobotObservation) -> None:
        with self._latest_lock:
            _append(self._states, obs)
            if not self._recording or self._t0 is None:
                return
            while True:  # every boundary up to this state is due
                b = self._t0 + self._k / self.fps
                if obs.stamp < b - EPS:
                    break
                self._due.append((b, time.monotonic()))
                self._k += 1
            self._drain()

    def _drain(self, force: bool = False) -> None:
        """Write the due boundaries, oldest first, once each stream is known at the boundary: a
        message stamped at or after it has arrived, so the newest one at or before it is final
        (every stream arrives in stamp order). Then the frame pairs messages by stamp, not by
        arrival, and a lockstep run records the same dataset every time. A boundary waits at
        most `JOIN_TIMEOUT` wall s for a stream (a camera node that died), then takes what has
        come (counted as ``late``); `force` (the episode's end) takes what has come at once
        (lock held)."""
        end = self._end
        while self._due and self._recording:
            b, queued = self._due[0]
            if end is not None and b > end[1] + EPS:  # after the episode's end: not part of it
                self._due.clear()
                break
            streams = [self._diags, self._targets, *(self._frames[c] for c in self.cams)]
            known = all(q and q[-1].stamp >= b - EPS for q in streams)
            if not known and not force:
                if time.monotonic() - queued < JOIN_TIMEOUT:
                    return
                self.counts["late"] += 1
            self._due.popleft()
            self._emit(b)
        if end is not None:
            self._finish(force)

    def _finish(self, force: bool) -> None:
        """Close the ending episode once every boundary up to its end is written: a state at or
        after the end has arrived (so none is still to come) and none is due; or at once when
        `force`, or after `JOIN_TIMEOUT` (lock held)."""
        assert self._end is not None
        kind, stamp, since = self._end
        seen = bool(self._states) and self._states[-1].stamp >= stamp - EPS
        if not force and not (seen and not self._due) and time.monotonic() - since < JOIN_TIMEOUT:
            return
        if self._due and self._recording:  # forced or timed out: what is due, with what has come
            while self._due and self._due[0][0] <= stamp + EPS:
                b, _ = self._due.popleft()
                self._emit(b)
        self._end = None
        self._due.clear()
        self._recording = False
        self._post(self._save if kind == EpisodeKind.RETAIN else self._discard)

    def _engaged_at(self, stamp: float) -> bool:
        """The clutch at backend time `stamp`: the last edge at or before it (engaged before any)."""
        engaged = True
        for t, e in self._clutch:
            if t > stamp + EPS:
                break
            engaged = e
        return engaged

    def _emit(self, stamp: float) -> None:
        """The messages of each stream at boundary `stamp` (the newest at or before it) make the
        frame, queued unless the clutch was released when its target was made (lock held)."""
        obs, target, diag = _at(self._states, stamp), _at(self._targets, stamp), _at(self._diags, stamp)
        if obs is None or target is None or diag is None or not all(self._frames[c] for c in self.cams):
            self.counts["skipped"] += 1  # a stream that never spoke in this episode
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
        commanded = _at(self._grips, stamp, strict=True)  # the last gripper command by then
        grip = float(commanded.gripper.width) if commanded is not None else gripper.width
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
            frame[camera_key(cam)] = np.asarray(_at(self._frames[cam], stamp).rgb)  # type: ignore[union-attr]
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

    def tick(self) -> None:
        """A boundary or an episode end waiting on a stream that has gone quiet (a controller
        waiting for its next target) still ends after `JOIN_TIMEOUT`."""
        with self._latest_lock:
            if self._due or self._end is not None:
                self._drain()

    def on_stop(self) -> None:
        """Finish the queue (an ending episode is closed with what has come), drop an unfinished
        episode, finalize the dataset."""
        with self._latest_lock:
            if self._end is not None:
                self._finish(force=True)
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
