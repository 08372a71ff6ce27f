"""The teleop node: an operator (a device through the clutch mapping, or a scripted one) turned
into ``impact/<robot>/target`` at the device rate, plus episode events.

``python -m impact_hal.nodes.teleop --config configs/mujoco_wipe.toml --operator demo [--rate 50]``

It subscribes to ``state`` (operators need the robot's pose and wrench) and steps the operator
(`impact_hal.nodes.operators`) at `rate` Hz (50-72), paced by

- ``state`` (default): the backend clock, i.e. the stamps of the states it receives: a step on
  the first state at or after each due time, with that state. This is what lockstep needs
  (the controller's boundary state of each period triggers exactly one target) and it works
  in realtime too;
- ``wall``: a wall-clock timer, with the newest state (a human device sampled at its own rate).

Every target is stamped with the stamp of the state it was computed from (the lockstep
matching rule, `impact_hal.nodes.clock`). A lockstep controller needs an answer to every
period, so with ``--lockstep`` a step on which the operator has no new target (a clutch not yet
engaged) re-sends its last target at rest, or before the first one the pose the robot was in
when the node started. Without it such steps send nothing, so the controller's watchdog still
sees a device that stopped producing samples. Episode events (`EpisodeEvent` START / RETAIN /
DISCARD on ``episode``) come from the operator; when it finishes, the node exits 0. Inside an
episode the clutch goes on the wire too: PAUSE when a clutch operator's clutch is released
(`ClutchMapper.recording_active` falls), RESUME when it engages again, stamped like the step's
target and sent before it, so a recorder keeps frames only while engaged, as ``impact record``
does (an operator without a clutch records the whole episode and sends neither). In simulation
the node logs the task's success edges from the controller's ``task`` (`TaskState`).

Episode numbering continues across restarts: ``--episode N`` sets the first episode's index;
without it the index is a dataset's count, ``--dataset DIR`` (``total_episodes`` in its LeRobot
v3.0 ``meta/info.json``: the index its next saved episode gets), or else a running recorder's:
before its first step the node listens up to `RECORDER_WAIT_S` on ``health`` for a recorder's
counters (``recorder.episodes``, the episodes in its dataset, resumed ones included; from a
recorder that reports only ``recorder.saved``, this run's saves, that, with a warning) and
starts at 0 when none speaks.

With a person's device (``keyboard``, ``spacemouse``) the node draws the teleop screen
(`impact_hal.teleop.tui`): the key map, clutch, gripper, episode, the controller's holds (from
``diagnostics`` and ``health``), k_st and |F|; without a TTY it logs one line per change instead
(``--screen off``: neither).

Command: the node claims command of the robot (`CommandClaim` on ``command``, with its targets'
source id) before its first target, keeps the claim alive on steps without a target, and
releases it when it stops (docs/wire.md, "One commander").

Holds: on a hold edge seen on ``diagnostics`` the node logs one line with the reason and the
resume rule, and re-anchors a clutch operator's mapping on the current TCP (`ClutchMapper.reset`:
the next engaged sample anchors on the measured TCP), so its next target is within the jump
limit of the held pose and the controller resumes; a re-anchor repeats every `REANCHOR_S` while
the hold lasts. The standing target of ``--lockstep`` becomes the TCP too.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from impact_hal.errors import ConfigError
from impact_hal.nodes.common import HoldWatch, describe_hold, node_parser, node_transport, run_node
from impact_hal.nodes.operators import ClutchOperator, Operator, OperatorStep, make_operator, operator_names
from impact_hal.nodes.teleop_screen import ScreenDevice, StatusTracker, TeleopTUI, keys_help
from impact_hal.transport import keys
from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    ControllerDiagnostics,
    EpisodeEvent,
    EpisodeKind,
    Health,
    RobotObservation,
    Status,
    TaskState,
)
from impact_hal.transport.node import Node
from impact_hal.types import ImpedanceTarget, Pose, Twist

if TYPE_CHECKING:
    from impact_hal.config import ImpactConfig
    from impact_hal.transport.session import TransportConfig

__all__ = ["PACES", "TeleopNode", "dataset_episodes", "main"]

log = logging.getLogger(__name__)

PACES = ("state", "wall")
MIN_RATE, MAX_RATE = 1.0, 1000.0
FLUSH_S = 0.3  # s to let the last episode event leave before closing the session
REANCHOR_S = 0.5  # s of backend time between two re-anchors while the controller keeps holding
RECORDER_WAIT_S = 1.5  # wall s to listen for a recorder's count before the first step (3 health periods)
RECORDER_EPISODES = "recorder.episodes"  # its dataset's episodes (resumed ones included)
RECORDER_SAVED = "recorder.saved"  # the episodes it saved this run


def dataset_episodes(root: str | Path) -> int:
    """``total_episodes`` of the LeRobot v3.0 dataset at `root` (``meta/info.json``): the index
    of the next episode it saves. ConfigError when there is no such dataset."""
    path = Path(root) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--dataset {root}: no LeRobot dataset there ({path} does not exist)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"--dataset {root}: cannot read {path}: {exc}") from None
    n = info.get("total_episodes") if isinstance(info, dict) else None
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ConfigError(f"--dataset {root}: {path} has no total_episodes count (got {n!r})")
    return n


class TeleopNode(Node):
    """Steps an `Operator` and publishes its targets and episode events (module docstring)."""

    def __init__(
        self,
        operator: Operator,
        robot: str = "panda",
        *,
        name: str = "teleop",
        rate: float = 50.0,
        pace: str = "state",
        every_step: bool = False,
        max_seconds: float = 0.0,
        episode: int | None = 0,
        recorder_wait: float = RECORDER_WAIT_S,
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
        screen: bool = True,
    ) -> None:
        if pace not in PACES:
            raise ConfigError(f"pace must be one of {list(PACES)}, got {pace!r}")
        if not MIN_RATE <= rate <= MAX_RATE:
            raise ConfigError(f"rate must be in [{MIN_RATE}, {MAX_RATE}] Hz, got {rate}")
        super().__init__(name, robot, transport=transport, handle_signals=handle_signals)
        self.operator = operator
        self.step_period = 1.0 / rate
        self.pace = pace
        self.every_step = every_step
        self.max_seconds = float(max_seconds)
        # None: continue from a running recorder's count, learnt before the first step (module docstring)
        self.episode = 0 if episode is None else int(episode)
        self._episode_pending = episode is None
        self.recorder_wait = float(recorder_wait)
        self._recorder_count: tuple[str, int] | None = None  # (counter, value) of the highest report
        self._recorder_heard = threading.Event()
        self.steps = 0
        self.targets = 0
        self.finished = False
        self._obs: RobotObservation | None = None
        self._obs_event = threading.Event()
        self._next_due = -float("inf")
        self._t_first: float | None = None
        self._hold_pose: Pose | None = None  # the TCP when the node started (every_step, before a target)
        self._last_target: ImpedanceTarget | None = None
        self._open = False
        self._recording = False  # the clutch as last announced inside the open episode
        self.pauses = 0
        self.task_success: bool | None = None  # the task's success check, from the controller's TaskState
        self.holds = HoldWatch()
        self.reanchors = 0
        self._reanchor_at = float("inf")  # backend time of the next re-anchor while still holding
        self._claimed = False
        # the teleop screen, for a person's device only (a scripted operator has nobody to show it to)
        device = getattr(operator, "device", None)
        self._tracker: StatusTracker | None = None
        self._tui: TeleopTUI | None = None
        if screen and isinstance(device, ScreenDevice):
            self._tracker = StatusTracker(device)
            self._tracker.start_episode_at(self.episode)
            self._tui = TeleopTUI(device.bindings())
        self.subscribe(keys.state(robot), RobotObservation, self._on_state)
        self.subscribe(keys.diagnostics(robot), ControllerDiagnostics, self._on_diagnostics)
        self.subscribe(keys.task(robot), TaskState, self._on_task)
        if self._tracker is not None or self._episode_pending:
            self.subscribe(keys.health(robot), Health, self._on_health)
        self._target_pub = self.publisher(keys.target(robot), ImpedanceTarget)
        self._command_pub = self.publisher(keys.command(robot), CommandClaim, source=self._target_pub.source)
        self._episode_pub = self.publisher(keys.episode(robot), EpisodeEvent)

    def _on_state(self, obs: RobotObservation) -> None:
        self._obs = obs
        self._obs_event.set()

    def _on_health(self, health: Health) -> None:
        if self._tracker is not None:
            self._tracker.on_health(health)
        if not self._episode_pending:
            return
        counters = health.as_dict()
        name = next((n for n in (RECORDER_EPISODES, RECORDER_SAVED) if n in counters), None)
        if name is None:
            return
        seen = self._recorder_count
        if seen is None or (name == RECORDER_EPISODES, counters[name]) > (seen[0] == RECORDER_EPISODES, seen[1]):
            self._recorder_count = (name, counters[name])  # the dataset's count over this run's, then the highest
        self._recorder_heard.set()

    def _first_episode(self) -> None:
        """Set the first episode's index from the recorder's count heard so far (or 0)."""
        self._episode_pending = False
        seen = self._recorder_count
        if seen is None:
            log.info("%s: no recorder reported its count: the first episode is %d", self.name, self.episode)
            return
        name, count = seen
        self.episode = count
        if self._tracker is not None:
            self._tracker.start_episode_at(count)
        if name == RECORDER_SAVED:
            log.warning(
                "%s: episode numbering continues from %d, the episodes the recorder saved this run (it reports no "
                "%s: a resumed dataset may hold more; pass --dataset or --episode)",
                self.name,
                count,
                RECORDER_EPISODES,
            )
        else:
            log.info("%s: episode numbering continues from the recorder's count: %d", self.name, count)

    def _on_task(self, task: TaskState) -> None:
        """Log the task's success edges (simulation: the controller's task state), for the operator."""
        if task.success == self.task_success or (self.task_success is None and not task.success):
            self.task_success = task.success
            return
        self.task_success = task.success
        progress = "" if task.erased_fraction is None else f", {100.0 * task.erased_fraction:.0f}% of the ink erased"
        progress += "" if task.insertion_depth is None else f", plug {1e3 * task.insertion_depth:.1f} mm deep"
        verdict = "success" if task.success else "no longer a success"
        log.info("%s: task %s: %s at t=%.3f s%s", self.name, task.task, verdict, task.stamp, progress)

    def _on_diagnostics(self, diag: ControllerDiagnostics) -> None:
        self.holds.on_diagnostics(diag)
        if self._tracker is not None:
            self._tracker.on_diagnostics(diag)

    # ------------------------------------------------------------------ loop

    def spin(self) -> None:
        if self._tui is not None:
            self._tui.start()
        if self._episode_pending:
            deadline = time.monotonic() + self.recorder_wait
            while not self._recorder_heard.is_set() and not self.stopping and time.monotonic() < deadline:
                self._recorder_heard.wait(0.05)
            self._first_episode()
        if self.pace == "state":
            self._spin_state()
        else:
            self._spin_wall()
        if self.finished:
            time.sleep(FLUSH_S)

    def _spin_state(self) -> None:
        last: RobotObservation | None = None
        while not self.stopping and not self.finished:
            self._obs_event.clear()
            obs = self._obs
            if obs is None or obs is last:
                self._obs_event.wait(0.1)
                continue
            last = obs
            if obs.stamp + 1e-9 >= self._next_due:
                self._next_due = obs.stamp + self.step_period
                self._step(obs)

    def _spin_wall(self) -> None:
        deadline = time.monotonic()
        while not self.stopping and not self.finished:
            obs = self._obs
            if obs is not None:
                self._step(obs)
            deadline += self.step_period
            delay = deadline - time.monotonic()
            if delay > 0.0:
                self.wait(delay)
            else:
                deadline = time.monotonic()

    def _step(self, obs: RobotObservation) -> None:
        if self._episode_pending:  # stepped without `spin` (tests): what was heard so far
            self._first_episode()
        if self._t_first is None:
            self._t_first = obs.stamp
            self._hold_pose = obs.arm.tcp_pose
        if not self._claimed:
            self._claim(CommandKind.CLAIM, obs.stamp)
        self._on_hold(obs)
        out = self.operator.step(obs)
        self.steps += 1
        if self._open and out.event is None:
            self._announce_clutch(obs.stamp)
        if self._tracker is not None:
            self._tracker.on_observation(obs)
            self._tracker.on_target(out.target)
        if self.max_seconds and obs.stamp - self._t_first >= self.max_seconds and not out.done:
            out = OperatorStep(out.target, EpisodeKind.RETAIN if self._open else None, done=True)
        target = out.target if out.target is not None or not self.every_step else self._standing_target()
        if target is not None:
            if target.stamp != obs.stamp:  # the matching rule: stamped with the state it answers
                target = dataclasses.replace(target, stamp=obs.stamp)
            self._target_pub.put(target)
            if out.target is not None:
                self._last_target = target
            self.targets += 1
        else:
            self._claim(CommandKind.CLAIM, obs.stamp)  # nothing to send: keep command
        if out.event is not None:
            self._publish_event(out.event, obs.stamp)
        if out.done:
            if self._open:  # finished without saying how the episode ended: keep it
                self._publish_event(EpisodeKind.RETAIN, obs.stamp)
            self.finished = True
            log.info("%s: operator finished after %d steps (t=%.3f s)", self.name, self.steps, obs.stamp)
        if self._tui is not None and self._tracker is not None:
            self._tui.show(self._tracker.snapshot())  # a reference swap: the screen never delays a step

    def _claim(self, kind: CommandKind, stamp: float) -> None:
        self._command_pub.put(CommandClaim(kind, stamp, self.name))
        self._claimed = kind == CommandKind.CLAIM

    def _on_hold(self, obs: RobotObservation) -> None:
        """React to the controller's hold (module docstring): log an edge, re-anchor."""
        edge = self.holds.take()
        if edge is not None:
            self._reanchor_at = -float("inf")
        if not self.holds.holding:
            self._reanchor_at = float("inf")
            return
        if obs.stamp < self._reanchor_at:
            return
        self._reanchor_at = obs.stamp + REANCHOR_S
        done = self.reanchor(obs.arm.tcp_pose)
        if edge is not None:
            what = (
                "re-anchored the clutch on the TCP: carry on"
                if done
                else "this operator has no clutch to re-anchor: its targets must come back within the jump limit"
            )
            log.warning("%s: %s. %s", self.name, describe_hold(edge), what)

    def reanchor(self, tcp: Pose) -> bool:
        """Re-anchor a clutch operator on `tcp` (`ClutchMapper.reanchor`): its next engaged sample
        anchors on the measured TCP. The standing target (``--lockstep``)
        becomes `tcp` at rest. False when the operator has no clutch."""
        last = self._last_target
        self._last_target = (
            ImpedanceTarget(tcp, 0.0) if last is None else dataclasses.replace(last, pose=tcp, twist=Twist())
        )
        if not isinstance(self.operator, ClutchOperator):
            return False
        self.operator.mapper.reanchor(tcp)
        self.reanchors += 1
        return True

    def _standing_target(self) -> ImpedanceTarget:
        """What `every_step` sends when the operator has nothing new: its last target at rest (zero
        twist), or before its first one the pose the robot was in when this node started."""
        last = self._last_target
        if last is not None:
            return dataclasses.replace(last, twist=Twist())
        assert self._hold_pose is not None
        return ImpedanceTarget(self._hold_pose, 0.0)

    def _announce_clutch(self, stamp: float) -> None:
        """PAUSE / RESUME on a clutch edge inside the open episode (module docstring)."""
        operator = self.operator
        if not isinstance(operator, ClutchOperator):
            return
        engaged = operator.mapper.recording_active
        if engaged == self._recording:
            return
        self._recording = engaged
        kind = EpisodeKind.RESUME if engaged else EpisodeKind.PAUSE
        self.pauses += 0 if engaged else 1
        self._episode_pub.put(EpisodeEvent(kind, self.episode, stamp, operator.task))
        state = "engaged" if engaged else "released"
        log.info("%s: episode %d %s (clutch %s) at t=%.3f s", self.name, self.episode, kind.name, state, stamp)

    def _publish_event(self, kind: EpisodeKind, stamp: float) -> None:
        if kind == EpisodeKind.START and self._open:
            return
        self._episode_pub.put(EpisodeEvent(kind, self.episode, stamp, self.operator.task))
        log.info("%s: episode %d %s at t=%.3f s", self.name, self.episode, kind.name, stamp)
        if self._tracker is not None:
            self._tracker.on_episode(kind, self.episode, stamp)
        if kind == EpisodeKind.START:
            self._open = self._recording = True  # an episode starts as the clutch engages
        else:
            self._open = False
            self.episode += 1

    # ------------------------------------------------------------------ health

    def health_status(self) -> tuple[Status, str]:
        status, detail = super().health_status()
        if self._obs is None and status == Status.OK:
            return status, "waiting for robot state"
        if self.finished and status == Status.OK:
            return status, "operator finished"
        return status, detail

    def counters(self) -> dict[str, int]:
        out = super().counters()
        out |= {"operator.steps": self.steps, "operator.targets": self.targets, "episode.index": self.episode}
        out |= {"controller.holds": self.holds.holds, "operator.reanchors": self.reanchors}
        out |= {"episode.pauses": self.pauses}
        return {k: v for k, v in out.items() if v}

    def on_stop(self) -> None:
        if self._tui is not None:
            self._tui.close()
        if self._claimed:
            self._claim(CommandKind.RELEASE, 0.0)
        self.operator.close()


# ---------------------------------------------------------------------------- command line


def add_episode_arguments(p: argparse.ArgumentParser) -> None:
    """``--episode N`` | ``--dataset DIR``: where an operator node's episode numbering starts."""
    first = p.add_mutually_exclusive_group()
    first.add_argument(
        "--episode", type=int, default=None, help="index of the first episode (default: a recorder's count, or 0)"
    )
    first.add_argument(
        "--dataset", default=None, help="continue the episode numbering of this LeRobot dataset (its total_episodes)"
    )


def first_episode(args: argparse.Namespace) -> int | None:
    """The first episode's index from `add_episode_arguments`' options (None: ask the recorder)."""
    if args.episode is not None and args.episode < 0:
        raise ConfigError(f"--episode must be >= 0, got {args.episode}")
    return dataset_episodes(args.dataset) if args.dataset is not None else args.episode


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("teleop", __doc__)
    p.epilog = "keys of the person's devices:\n\n" + keys_help()
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument(
        "--operator", default="demo", help=f"operator: {', '.join(operator_names())}, or module:factory (default demo)"
    )
    p.add_argument("--rate", type=float, default=50.0, help="device / target rate, Hz (50-72 for teleop)")
    p.add_argument("--pace", choices=PACES, default="state", help="step on state stamps (lockstep) or a wall timer")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the controller runs lockstep: answer every step (the last target again while the operator has none)",
    )
    p.add_argument("--seed", type=int, default=None, help="scene and operator seed (default: the config's)")
    p.add_argument("--max-seconds", type=float, default=0.0, help="end the episode after this backend time (0: never)")
    add_episode_arguments(p)
    p.add_argument(
        "--screen",
        choices=("auto", "off"),
        default="auto",
        help="the teleop screen for keyboard / spacemouse: a panel on a TTY, change lines otherwise (default auto)",
    )
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> TeleopNode:
    seed = args.seed if args.seed is not None else int(config.backend.options.get("seed", 0))
    episode = first_episode(args)
    operator = make_operator(args.operator, config, args.rate, seed)
    return TeleopNode(
        operator,
        config.robot,
        name=args.name,
        rate=args.rate,
        pace=args.pace,
        every_step=args.lockstep,
        max_seconds=args.max_seconds,
        episode=episode,
        transport=node_transport(config, args),
        handle_signals=True,
        screen=args.screen != "off",
    )


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
