"""Recording demonstrations as LeRobot datasets, in lockstep simulation (no Zenoh).

`EpisodeRecorder` turns one policy tick (50 Hz) into one LeRobot frame: the 18-D state from the
arm, gripper and F_ext of that control tick, the latest ``wrist`` / ``back`` camera images, and
the 11-D action (the target's equilibrium pose, gripper command and the ``k_st`` the controller
applied in that same tick). Frames are only kept while the clutch says ``recording_active``;
a pause is cut out of the time line, so an episode's timestamps stay ``frame_index / fps``
apart (LeRobot's contract) while following the backend clock within each engaged stretch.

`record()` runs `tasks.run_episode` per seed and keeps the episodes the operator retains and
the task check passes; ``impact record`` is its command line. It refuses an output folder it
would mix with or lose something in (`check_out`) before anything is written, appends to an
existing dataset only with ``resume=True``, and on Ctrl-C keeps the committed episodes and
raises `RecordInterruptedError`, which names them.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from impact_hal.backends.render import frame_source
from impact_hal.config import ImpactConfig, create_robot
from impact_hal.dataset import LeRobotDatasetReader, LeRobotWriter, imp_act_features
from impact_hal.dataset.features import ACTION, STATE, action_vector, camera_key, state_vector
from impact_hal.dataset.layout import INFO_PATH
from impact_hal.errors import ConfigError, ImpactError
from impact_hal.types import ArmState, CameraFrame, GripperState, ImpedanceTarget, Wrench

__all__ = ["CONTROLLER_LAWS", "EpisodeRecorder", "RecordInterruptedError", "RecordSummary", "check_out", "record"]

CONTROLLER_LAWS: tuple[str, ...] = ("low", "high", "adaptive")
DEFAULT_FPS = 50
PROGRESS_EVERY_S = 0.5  # wall s between two updates of the in-episode progress (sim s, frames)


class RecordInterruptedError(ImpactError):
    """Ctrl-C during `record()`: the episode in progress was dropped, the committed ones stay."""

    def __init__(self, out: Path, committed: list[int], total: int, problem: str = "") -> None:
        self.out, self.committed, self.total = out, list(committed), total
        if committed:
            which = f"episode {committed[0]}" if len(committed) == 1 else f"episodes {committed[0]}-{committed[-1]}"
            done = f"{len(committed)} episode(s) committed this run ({which})"
        else:
            done = "no episode committed this run"
        state = f"but does not load: {problem}" if problem else "and loads as a dataset"
        super().__init__(f"interrupted: {done}; {out} holds {total} episode(s) {state}")


def check_out(out: str | Path, resume: bool = False) -> None:
    """Refuse a dataset folder `out` that recording would mix with or lose something in, before
    anything is written: a file, a non-empty folder that is not a LeRobot dataset, an existing
    dataset unless `resume` (append to it), or a place this process cannot write to."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {path}: is a file, not a folder; pick a new folder for the dataset")
    if path.is_dir() and any(path.iterdir()):
        info = path / INFO_PATH
        if not info.is_file():
            raise ConfigError(
                f"--out {path}: the folder exists and is not a LeRobot dataset (no {INFO_PATH}); "
                "pick a new or empty folder"
            )
        if not resume:
            try:
                n = int(json.loads(info.read_text())["total_episodes"])
            except (OSError, ValueError, KeyError, TypeError):
                n = -1
            held = f"a dataset of {n} episode(s)" if n >= 0 else "a dataset"
            raise ConfigError(
                f"--out {path}: already holds {held}; pass --resume to append to it, or pick a new folder"
            )
    parent = path
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"--out {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {path}: {parent} is not writable by this user; pick another folder")


class EpisodeRecorder:
    """Builds frames and feeds them to a `LeRobotWriter`, one episode at a time.

    Call `add()` once per policy tick with that tick's state and the applied `k_st`;
    `active=False` (clutch released) skips the tick and cuts the gap out of the time line.
    `save()` / `discard()` end the episode.
    """

    def __init__(self, writer: LeRobotWriter, task: str, cameras: tuple[str, ...] = ("wrist", "back")) -> None:
        self.writer = writer
        self.task = task
        self.cameras = cameras
        self.fps = writer.fps
        self.frames = 0  # frames added to the current episode
        self.skipped = 0  # inactive ticks of the current episode
        self._offset = 0.0  # s of backend time cut out (clutch pauses)
        self._last_ts: float | None = None
        self._paused = False
        self._gripper_cmd: float | None = None

    def add(
        self,
        arm: ArmState,
        gripper: GripperState,
        wrench: Wrench,
        images: Mapping[str, np.ndarray | CameraFrame],
        target: ImpedanceTarget | None,
        k_st: float,
        *,
        active: bool = True,
    ) -> bool:
        """Add one frame at ``arm.stamp``; False when skipped (inactive, or no target yet)."""
        if target is not None and target.gripper is not None:
            self._gripper_cmd = float(target.gripper.width)
        if not active or target is None:
            self.skipped += 1
            self._paused = self._last_ts is not None
            return False
        stamp = float(arm.stamp)
        if self._paused and self._last_ts is not None:  # resume right after the last kept frame
            self._offset = stamp - (self._last_ts + 1.0 / self.fps)
            self._paused = False
        ts = stamp - self._offset
        grip = self._gripper_cmd if self._gripper_cmd is not None else float(gripper.width)
        frame: dict[str, Any] = {
            STATE: state_vector(arm, gripper, wrench),
            ACTION: action_vector(target, k_st, grip),
            "timestamp": ts,
        }
        for cam in self.cameras:
            img = images[cam]
            frame[camera_key(cam)] = img.rgb if isinstance(img, CameraFrame) else img
        self.writer.add_frame(frame, task=self.task)
        self._last_ts = ts
        self.frames += 1
        return True

    def save(self) -> int | None:
        """Commit the episode; its index, or None when it has no frames."""
        index = self.writer.save_episode() if self.writer.episode_frames else None
        self._reset()
        return index

    def discard(self) -> None:
        """Drop the episode: nothing of it stays in the dataset."""
        self.writer.discard_episode()
        self._reset()

    def _reset(self) -> None:
        self.frames = self.skipped = 0
        self._offset = 0.0
        self._last_ts = None
        self._paused = False
        self._gripper_cmd = None


@dataclass(frozen=True)
class _Frame:
    """One dataset frame whose camera images are asked for (`ticket`) but not yet taken."""

    arm: ArmState
    gripper: GripperState
    wrench: Wrench
    target: ImpedanceTarget | None
    k_st: float
    active: bool
    ticket: int | None


@dataclass
class _Pending:
    """A poll whose frame is completed once the controller ran in that tick."""

    active: bool
    target: ImpedanceTarget | None


@dataclass
class RecordSummary:
    """What `record()` did."""

    out: str
    task: str
    controller: str
    episodes: int
    kept: int
    discarded: int
    frames: int
    success_rate: float
    sim_seconds: float
    wall_seconds: float
    real_time_factor: float
    dropped_frames: int
    results: list[dict[str, Any]]

    def to_json(self, *, with_results: bool = False) -> str:
        d = dict(self.__dict__)
        if not with_results:
            d.pop("results")
        return json.dumps(d, indent=2, default=str)


def record(
    config: ImpactConfig,
    task: str,
    controller_law: str,
    episodes: int,
    operator: str = "scripted",
    out: str | Path = "out/dataset",
    seed0: int = 0,
    *,
    max_seconds: float | None = None,
    fps: int = DEFAULT_FPS,
    progress: bool = True,
    resume: bool = False,
    writer_options: Mapping[str, Any] | None = None,
    registry: Mapping[str, Any] | None = None,
    telemetry: bool = True,
    render_workers: int = 2,
) -> RecordSummary:
    """Record `episodes` scripted demonstrations of `task` (seeds ``seed0, seed0 + 1, ...``) to a
    LeRobot dataset at `out`; an episode is kept when the operator retains it and it succeeded.

    With `telemetry`, every kept episode also gets its 1 kHz telemetry (docs/telemetry.md) at
    ``out/telemetry/episode_<index>.parquet``, beside the 50 Hz dataset, which stays unchanged.

    `config.controller` (its stiffness set to `controller_law`) is what the episodes run under;
    `resume` appends to an existing dataset at `out` (else one there is refused, `check_out`);
    `registry` replaces the task registry (tests). Bad arguments raise `ConfigError` before
    anything is written; Ctrl-C raises `RecordInterruptedError` once the committed episodes are safe.

    `render_workers` > 0 draws the cameras in that many worker processes from snapshots of the
    simulation (`impact_hal.backends.render`), one frame in flight while the physics steps on;
    the frames are the same pixels as drawn in-process. 0, or a backend without snapshots,
    reads the cameras in this process.
    """
    from impact_hal.eval.telemetry import TelemetryRecorder, scene_metadata, telemetry_path
    from impact_hal.tasks import TASKS, get_task, run_episode

    tasks = TASKS if registry is None else registry

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"--episodes: record at least 1 episode, got {episodes!r}")
    if max_seconds is not None and not max_seconds > 0.0:
        raise ConfigError(f"--max-seconds: sim seconds per episode must be > 0, got {max_seconds!r}")
    if isinstance(render_workers, bool) or not isinstance(render_workers, int) or render_workers < 0:
        raise ConfigError(f"--render-workers: 0 (render in this process) or more, got {render_workers!r}")
    if operator != "scripted":
        raise ConfigError(f"operator: only 'scripted' records in-process, got {operator!r}")
    if controller_law not in CONTROLLER_LAWS:
        raise ConfigError(f"controller: one of {CONTROLLER_LAWS}, got {controller_law!r}")
    spec = get_task(task, tasks)
    config = replace(config, controller=replace(config.controller, stiffness=controller_law))
    if config.backend.options.get("scene") != spec.scene:
        config = config.with_backend(config.backend.name, scene=spec.scene)
    cams = tuple(c.name for c in config.cameras)
    if not cams:
        raise ConfigError("config has no cameras; the Imp-ACT dataset needs wrist and back images")
    h, w = config.cameras[0].height, config.cameras[0].width
    if any((c.height, c.width) != (h, w) for c in config.cameras):
        raise ConfigError("all cameras must have the same image size")
    out = Path(out)
    check_out(out, resume)
    episode_s = spec.max_seconds if max_seconds is None else float(max_seconds)
    robot = create_robot(config)
    robot.connect()
    try:
        writer = _open_writer(out, fps, imp_act_features(h, w, cams), config.robot, resume, writer_options)
    except BaseException:
        robot.disconnect()
        raise
    try:
        source = frame_source(robot, config, cams, render_workers)
    except BaseException:
        robot.disconnect()
        raise
    rec = EpisodeRecorder(writer, task, cams)
    tel = TelemetryRecorder(robot.task_state) if telemetry else None
    pending: list[_Pending] = []
    drawing: list[_Frame] = []  # the frame whose images are still being drawn (at most one)

    def flush() -> None:
        """Complete the frames in flight with their images, in order."""
        for f in drawing:
            images = source.collect(f.ticket) if f.ticket is not None else {}
            rec.add(f.arm, f.gripper, f.wrench, images, f.target, f.k_st, active=f.active)
        drawing.clear()

    bar = _progress(episodes, f"record {task}/{controller_law}", progress)
    shown = _EpisodeProgress(bar, episode_s)

    def on_poll(poll: Any) -> None:
        pending.append(_Pending(bool(poll.output.recording_active), poll.output.target))

    def on_tick(ctrl: Any, state: ArmState, f_ext: Wrench | None) -> None:
        if tel is not None:
            tel.on_tick(ctrl, state, f_ext)
        stop.check()
        if not pending:
            return
        p = pending.pop()
        pending.clear()
        gripper = robot.gripper.read() if robot.gripper is not None else GripperState(0.0, 0.0, 0.0, False, state.stamp)
        flush()  # the previous frame's images were drawn while the physics ran to this one
        ticket = source.submit(robot) if p.active and p.target is not None else None
        wrench = f_ext or Wrench(stamp=state.stamp)
        drawing.append(_Frame(state, gripper, wrench, p.target, float(ctrl.k_st), p.active, ticket))
        shown.tick(state.stamp, rec.frames + len(drawing))

    results: list[dict[str, Any]] = []
    committed: list[int] = []
    kept = discarded = successes = 0
    sim = 0.0
    wall0 = time.perf_counter()
    try:
        with _CtrlC() as stop:
            for i in range(episodes):
                seed = seed0 + i
                shown.start(i, seed, f"kept {kept}, discarded {discarded}")
                if tel is not None:
                    tel.start(task=task, controller=controller_law, seed=seed)
                res = run_episode(
                    robot,
                    controller_law,
                    task,
                    seed,
                    max_seconds,
                    rate=float(fps),
                    safety=config.safety,
                    on_poll=on_poll,
                    registry=tasks,
                    controller_config=config.controller,
                    on_tick=on_tick,
                )
                pending.clear()
                flush()
                sim += res.duration
                successes += int(res.success)
                keep = res.outcome == "retain" and res.success and rec.frames > 0
                frames = rec.frames
                if keep:
                    index = rec.save()
                    if index is not None:
                        committed.append(index)
                        if tel is not None:
                            tel.meta["scene"] = scene_metadata(robot.scene)  # after the reset: this seed's scene
                            tel.write(
                                telemetry_path(out, index),
                                success=res.success,
                                outcome=res.outcome,
                                dt=robot.control_period,
                                episode_index=index,
                            )
                    kept += 1
                else:
                    rec.discard()
                    if tel is not None:
                        tel.discard()
                    discarded += 1
                results.append({**res.summary(), "kept": keep, "frames": frames if keep else 0})
                bar.set_postfix_str(f"kept {kept}, discarded {discarded}", refresh=False)
                bar.update(1)
                stop.check()
        writer.finalize()
    except KeyboardInterrupt:
        writer.finalize(discard_pending=True)
        raise RecordInterruptedError(out, committed, writer.num_episodes, _load_problem(out)) from None
    except BaseException:
        writer.finalize(discard_pending=True)
        raise
    finally:
        bar.close()
        source.close()
        robot.disconnect()
    wall = time.perf_counter() - wall0
    return RecordSummary(
        out=str(out),
        task=task,
        controller=controller_law,
        episodes=episodes,
        kept=kept,
        discarded=discarded,
        frames=writer.num_frames,
        success_rate=successes / episodes if episodes else 0.0,
        sim_seconds=round(sim, 3),
        wall_seconds=round(wall, 3),
        real_time_factor=round(sim / wall, 3) if wall > 0 else 0.0,
        dropped_frames=writer.counters.dropped_frames,
        results=results,
    )


def _load_problem(root: Path) -> str:
    """Why the dataset at `root` does not open, or "" when it does (what Ctrl-C reports)."""
    try:
        LeRobotDatasetReader(root).close()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return ""


class _CtrlC:
    """Ctrl-C during the episodes, acted on at a safe point: the handler only notes it and
    `check()` (every control tick, and after each episode) raises `KeyboardInterrupt`, so it
    never lands inside an episode's commit, where the writer's files and its memory of them
    could part. A second Ctrl-C raises at once. Only the main thread can install the handler;
    elsewhere `check()` never fires and Ctrl-C behaves as usual."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        self._installed = False

    def __enter__(self) -> _CtrlC:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            self._installed = False
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)

    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt


def _open_writer(
    out: Path,
    fps: int,
    features: Mapping[str, Any],
    robot_type: str,
    resume: bool,
    options: Mapping[str, Any] | None,
) -> LeRobotWriter:
    """The dataset writer at `out`; what the file system or an existing dataset refuses is a
    `ConfigError` (one line), not a traceback."""
    try:
        return LeRobotWriter(out, fps, features, robot_type=robot_type, resume=resume, **dict(options or {}))
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write the dataset there: {exc.strerror or exc}") from None
    except (ValueError, RuntimeError) as exc:  # resume: another fps / features; another writer holds it
        if isinstance(exc, ImpactError):
            raise
        raise ConfigError(f"--out {out}: {exc}") from None


class _EpisodeProgress:
    """The episode in progress on the bar: sim seconds of the episode's budget and frames kept,
    refreshed at most every `PROGRESS_EVERY_S` wall seconds."""

    def __init__(self, bar: Any, episode_s: float) -> None:
        self.bar = bar
        self.episode_s = episode_s
        self._label = self._totals = ""
        self._t0: float | None = None
        self._next = 0.0

    def start(self, index: int, seed: int, totals: str) -> None:
        self._label = f"episode {index + 1} (seed {seed})"
        self._totals = totals
        self._t0 = None
        self._next = 0.0

    def tick(self, stamp: float, frames: int) -> None:
        if self._t0 is None:
            self._t0 = stamp
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + PROGRESS_EVERY_S
        t = stamp - self._t0
        self.bar.set_postfix_str(f"{self._label}: {t:.1f}/{self.episode_s:.0f} s sim, {frames} frames; {self._totals}")


class _NoBar:
    def update(self, n: int = 1) -> None: ...
    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None: ...
    def close(self) -> None: ...


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit="ep")
