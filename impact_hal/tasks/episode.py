"""`run_episode`: one scripted teleoperated demonstration in lockstep simulation.

The control loop runs at the backend's period (1 kHz); every ``1 / rate`` seconds of sim time
the operator is polled for a `TeleopSample`, which the `ClutchMapper` turns into the next
target, exactly the path a human's samples take. The episode ends when the operator presses
retain or discard, or after `max_seconds` of sim time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control import CartesianImpedanceController, ControlLoop, build_controller
from impact_hal.interfaces import Robot, TeleopDevice
from impact_hal.tasks.operator import ScriptedOperator, TaskSpec
from impact_hal.tasks.registry import TASKS, get_task
from impact_hal.teleop.clutch import OPENXR_TO_ROBOT, ClutchConfig, ClutchMapper, ClutchOutput
from impact_hal.types import ArmState, ImpedanceTarget, TeleopSample, Wrench

__all__ = ["CONTACT_FORCE", "DEFAULT_RATE_HZ", "EpisodeResult", "EpisodeStats", "PollRecord", "run_episode"]

DEFAULT_RATE_HZ = 50.0
# after each control tick: (controller, the state it computed on, the F_ext it saw)
TickObserver = Callable[[CartesianImpedanceController, ArmState, Wrench | None], None]
MIN_RATE_HZ, MAX_RATE_HZ = 50.0, 72.0
CONTACT_FORCE = 1.0  # N: |F_ext| above this counts as contact for the mean force


@dataclass(frozen=True)
class PollRecord:
    """One teleop poll: the arm state, the operator's sample and what the mapper made of it."""

    state: ArmState
    sample: TeleopSample
    output: ClutchOutput


@dataclass(frozen=True)
class EpisodeResult:
    """What happened in one episode."""

    task: str
    law: str
    seed: int
    success: bool
    outcome: str  # "retain", "discard", "timeout" (max_seconds) or "stopped" (stop_when)
    duration: float  # s of sim time
    wall_time: float  # s
    erased_fraction: float | None
    inserted: bool | None
    insertion_depth: float | None
    peak_force: float  # N, max |F_ext| over the episode
    mean_contact_force: float  # N, mean |F_ext| while above CONTACT_FORCE
    k_st_max: float
    polls: int
    recorded_polls: int  # polls with the clutch engaged (what the recorder keeps)
    engagements: int
    reclutches: int
    safety_rejections: int
    task_state: Mapping[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The scalar fields, for tables and JSON."""
        return {k: v for k, v in self.__dict__.items() if k != "task_state"}

    @classmethod
    def of(
        cls,
        robot: Robot,
        task: str,
        law: str,
        seed: int,
        *,
        success: bool,
        outcome: str,
        ticks: int,
        wall_time: float,
        stats: EpisodeStats,
        polls: int,
        safety_rejections: int,
        recorded_polls: int = 0,
        engagements: int = 0,
        reclutches: int = 0,
    ) -> EpisodeResult:
        """The result of an episode that just ended on `robot` (its task state read now): the one
        constructor of scripted (`run_episode`) and policy rollouts (`impact_hal.eval`)."""
        final = dict(robot.task_state())
        erased, inserted, depth = (final.get(k) for k in ("erased_fraction", "plug_inserted", "insertion_depth"))
        return cls(
            task=task,
            law=law,
            seed=int(seed),
            success=bool(success),
            outcome=outcome,
            duration=ticks * robot.control_period,
            wall_time=wall_time,
            erased_fraction=None if erased is None else float(erased),
            inserted=None if inserted is None else bool(inserted),
            insertion_depth=None if depth is None else float(depth),
            peak_force=stats.peak,
            mean_contact_force=stats.force_sum / stats.contact_ticks if stats.contact_ticks else 0.0,
            k_st_max=stats.k_max,
            polls=int(polls),
            recorded_polls=int(recorded_polls),
            engagements=int(engagements),
            reclutches=int(reclutches),
            safety_rejections=int(safety_rejections),
            task_state=final,
        )


class EpisodeStats:
    """Running statistics of an episode, one `tick` per control tick: peak |F_ext|, the mean
    |F_ext| over contact ticks (above `CONTACT_FORCE`) and the highest k_st applied."""

    def __init__(self) -> None:
        self.peak = self.force_sum = self.k_max = 0.0
        self.contact_ticks = 0

    def tick(self, controller: CartesianImpedanceController, wrench: Wrench | None) -> None:
        if wrench is not None:
            f = wrench.force
            mag = math.sqrt(float(f @ f))
            if mag > self.peak:
                self.peak = mag
            if mag > CONTACT_FORCE:
                self.force_sum += mag
                self.contact_ticks += 1
        k = controller.k_st
        if k > self.k_max:
            self.k_max = k


class _Episode:
    """The loop's target provider and tick hook for one episode: polls the operator every
    `period` of sim time, maps its samples, and keeps the statistics."""

    def __init__(
        self,
        operator: TeleopDevice,
        mapper: ClutchMapper,
        controller: CartesianImpedanceController,
        start: float,
        period: float,
        on_poll: Callable[[PollRecord], None] | None,
        stop_when: Callable[[PollRecord], bool] | None,
        on_tick: TickObserver | None = None,
    ) -> None:
        self.operator, self.mapper, self.controller = operator, mapper, controller
        self.period, self.on_poll, self.stop_when = period, on_poll, stop_when
        self.on_tick = on_tick
        self.next_poll = start
        self.loop: ControlLoop | None = None
        self.outcome = "timeout"
        self.polls = self.recorded = 0
        self.stats = EpisodeStats()

    def provide(self, state: ArmState) -> ImpedanceTarget | None:
        if state.stamp + 1e-9 < self.next_poll:
            return None
        self.next_poll += self.period
        sample = self.operator.read()
        if sample is None:
            return None
        out = self.mapper.update(sample, state.tcp_pose, state.stamp)
        self.polls += 1
        self.recorded += int(out.recording_active)
        record = PollRecord(state, sample, out)
        if self.on_poll is not None:
            self.on_poll(record)
        if out.event is not None and self.loop is not None:
            self.outcome = out.event.outcome.value
            self.loop.stop()
        elif self.stop_when is not None and self.loop is not None and self.stop_when(record):
            self.outcome = "stopped"
            self.loop.stop()
        return out.target

    def tick(self, n: int, state: ArmState, tau: np.ndarray) -> None:
        wrench = self.loop.last_wrench if self.loop is not None else None
        self.stats.tick(self.controller, wrench)
        if self.on_tick is not None:
            self.on_tick(self.controller, state, wrench)


def run_episode(
    robot: Robot,
    controller_law_name: str,
    task: str,
    seed: int,
    max_seconds: float | None = None,
    *,
    rate: float = DEFAULT_RATE_HZ,
    clutch: ClutchConfig | None = None,
    safety: SafetyConfig | None = None,
    on_poll: Callable[[PollRecord], None] | None = None,
    stop_when: Callable[[PollRecord], bool] | None = None,
    registry: Mapping[str, TaskSpec] = TASKS,
    controller_config: ControllerConfig | None = None,
    on_tick: TickObserver | None = None,
) -> EpisodeResult:
    """Reset `robot` (connected, simulated, built for the task's scene) to `seed` and run the
    task's scripted operator under the `controller_law_name` stiffness law.

    `on_poll` sees every teleop poll (a recorder keeps those with `output.recording_active`);
    `on_tick(controller, state, f_ext)` runs after every control tick, when the controller's
    `k_st` is the one it applied to `state`; `stop_when(poll)` returning True ends the episode
    early (outcome "stopped"). `controller_config` (default: the paper's values) sets the gains
    and thresholds; its stiffness law is replaced by `controller_law_name`. Operator-level
    variation (speeds, tremor, press force) is drawn from the seed too.
    """
    spec = get_task(task, registry)
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise ValueError(f"teleop rate must be in [{MIN_RATE_HZ}, {MAX_RATE_HZ}] Hz, got {rate}")
    if robot.scene is None or robot.scene.name != spec.scene:
        have = None if robot.scene is None else robot.scene.name
        raise ValueError(f"task {task!r} needs a simulated robot in scene {spec.scene!r}, got scene {have!r}")
    robot.reset(seed)
    scene = robot.scene
    max_width = robot.gripper.spec.max_width if robot.gripper is not None else 0.08
    clutch = clutch or ClutchConfig(device_to_robot=OPENXR_TO_ROBOT, max_width=max_width)
    rng = np.random.default_rng([int(seed), 0x0E7A])  # operator variation, independent of the scene's
    operator = spec.operator(robot, scene, rng, clutch)
    if safety is not None and isinstance(operator, ScriptedOperator):
        operator.keep_within(safety)  # it keeps its equilibrium inside the box the controller enforces
    mapper = ClutchMapper(clutch)
    gains = dataclasses.replace(controller_config or ControllerConfig(), stiffness=controller_law_name)
    controller = build_controller(robot.spec, gains, safety)
    run = _Episode(operator, mapper, controller, robot.now(), 1.0 / rate, on_poll, stop_when, on_tick)
    operator.connect()
    try:
        run.loop = ControlLoop(robot, controller, target_provider=run.provide, on_tick=[run.tick])
        wall = time.perf_counter()
        ticks = run.loop.run(duration=spec.max_seconds if max_seconds is None else max_seconds)
        wall = time.perf_counter() - wall
    finally:
        operator.disconnect()
    return EpisodeResult.of(
        robot,
        task,
        controller_law_name,
        seed,
        success=run.outcome in ("retain", "discard") and bool(spec.success(robot, scene)),
        outcome=run.outcome,
        ticks=ticks,
        wall_time=wall,
        stats=run.stats,
        polls=run.polls,
        safety_rejections=controller.counters.targets_rejected,
        recorded_polls=run.recorded,
        engagements=mapper.engagements,
        reclutches=int(getattr(operator, "reclutches", 0)),
    )
