"""Policy rollouts for `impact eval --policy`: a trained Imp-ACT drives the controller, no operator.

The paper (Sec. V) evaluates each policy on the controller it was trained with: the adaptive
policy's predicted k_st drives the `learned` stiffness law, the low and high policies run on
their fixed K (their k_st output is dropped, so the fixed law sees no field it ignores). At the
policy rate (50 Hz, paper III-D) the rollout reads the arm, the gripper, the F/T sensor and the
cameras, asks the policy for the next target and hands it to the 1 kHz loop, exactly as the
policy node does over Zenoh, but in one process so that it runs in lockstep at simulation speed.
`impact_hal.eval.graph` runs the same episode with the policy node in its own process over
Zenoh (``impact eval --graph``); the pieces both share live here (`policy_gains`,
`SuccessPoll`, `policy_result`; the statistics are the tasks' `EpisodeStats`, the result
`EpisodeResult.of`, as for a scripted episode), so that the two give the same result.

An episode ends when the task's success check holds (polled at 10 Hz of sim time, on a policy
step, after the step's read and before its compute: the board is clean and the eraser back,
the plug seated) or after the task's time budget; a policy presses no retain / discard button,
so the outcome is "success" or "timeout".
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Any

from impact_hal.errors import ConfigError

if TYPE_CHECKING:
    from impact_hal.config import ControllerConfig, SafetyConfig
    from impact_hal.interfaces import Robot
    from impact_hal.learning.policy import ImpACTPolicy
    from impact_hal.tasks.episode import EpisodeResult, EpisodeStats, TickObserver
    from impact_hal.tasks.registry import TaskSpec

__all__ = [
    "POLICY_LAWS",
    "POLICY_RATE_HZ",
    "SuccessPoll",
    "policy_gains",
    "policy_result",
    "policy_task",
    "run_policy_episode",
]

POLICY_RATE_HZ = 50.0  # the paper's policy rate
SUCCESS_POLL_S = 0.1  # s of sim time between success checks
# the controller law a policy trained under each condition runs on (paper Sec. IV-V)
POLICY_LAWS = {"low": "low", "high": "high", "adaptive": "learned"}


def policy_gains(condition_law: str, controller_config: ControllerConfig | None) -> ControllerConfig:
    """`controller_config` (default: the paper's) on the law a policy of `condition_law` runs on."""
    from impact_hal.config import ControllerConfig

    try:
        law = POLICY_LAWS[condition_law]
    except KeyError:
        raise ConfigError(f"a policy runs under {sorted(POLICY_LAWS)}, got {condition_law!r}") from None
    return dataclasses.replace(controller_config or ControllerConfig(), stiffness=law)


def policy_task(robot: Robot, task: str, cameras: tuple[str, ...]) -> TaskSpec:
    """The task's spec, after checking that `robot` stands in its scene with `cameras`."""
    from impact_hal.tasks.registry import get_task

    spec = get_task(task)
    if robot.scene is None or robot.scene.name != spec.scene:
        raise ConfigError(f"task {task!r} needs a simulated robot in scene {spec.scene!r}")
    missing = [c for c in cameras if c not in robot.cameras]
    if missing:
        raise ConfigError(f"the policy needs cameras {list(cameras)}; the robot has no {missing}")
    return spec


class SuccessPoll:
    """When an episode checks the task's success: on the first policy step at or after each
    `every` s of sim time from `start` (a check costs a scene query, not worth every step)."""

    def __init__(self, start: float, every: float = SUCCESS_POLL_S) -> None:
        self.next = start
        self.every = every

    def due(self, stamp: float) -> bool:
        if stamp < self.next:
            return False
        self.next = stamp + self.every
        return True


def policy_result(
    robot: Robot,
    task: str,
    law: str,
    seed: int,
    *,
    success: bool,
    ticks: int,
    wall_time: float,
    stats: EpisodeStats,
    polls: int,
    safety_rejections: int,
) -> EpisodeResult:
    """The `EpisodeResult` of a policy rollout: a policy presses no button, so its outcome is
    "success" or "timeout", nothing is recorded and there is no clutch."""
    from impact_hal.tasks.episode import EpisodeResult

    return EpisodeResult.of(
        robot,
        task,
        law,
        seed,
        success=success,
        outcome="success" if success else "timeout",
        ticks=ticks,
        wall_time=wall_time,
        stats=stats,
        polls=polls,
        safety_rejections=safety_rejections,
    )


def run_policy_episode(
    robot: Robot,
    condition_law: str,
    task: str,
    seed: int,
    max_seconds: float | None = None,
    *,
    policy: ImpACTPolicy,
    safety: SafetyConfig | None = None,
    controller_config: ControllerConfig | None = None,
    on_tick: TickObserver | None = None,
    rate: float = POLICY_RATE_HZ,
) -> EpisodeResult:
    """Reset `robot` to `seed` and roll `policy` out on `task` under the law of `condition_law`
    (low, high or adaptive, see `POLICY_LAWS`); the same arguments and `EpisodeResult` as a
    scripted episode (`tasks.run_episode`), with outcome "success" or "timeout"."""
    from impact_hal.control import ControlLoop, build_controller
    from impact_hal.dataset.features import state_vector
    from impact_hal.types import GripperState, Wrench

    gains = policy_gains(condition_law, controller_config)
    spec = policy_task(robot, task, tuple(policy.config.camera_names))
    robot.reset(seed)
    scene = robot.scene
    controller = build_controller(robot.spec, gains, safety)
    policy.reset()
    keep_k_st = gains.stiffness == "learned"
    period = 1.0 / rate
    stats = {"next": robot.now(), "polls": 0, "errors": 0}
    poll = SuccessPoll(robot.now())
    from impact_hal.tasks.episode import EpisodeStats

    acc = EpisodeStats()
    done = {"success": False}
    loop: ControlLoop | None = None

    def provide(state: Any) -> Any:
        if state.stamp + 1e-9 < stats["next"]:
            return None
        stats["next"] += period
        stats["polls"] += 1
        gripper = robot.gripper.read() if robot.gripper is not None else GripperState(0.0, 0.0, 0.0, False, state.stamp)
        wrench = robot.ft.read() if robot.ft is not None else Wrench(stamp=state.stamp)
        images = {c: robot.cameras[c].read().rgb.copy() for c in policy.config.camera_names}
        try:
            target = policy.select_target(images, state_vector(state, gripper, wrench), state.stamp)
        except ValueError:  # a non-finite prediction: send nothing, the controller keeps the last target
            stats["errors"] += 1
            return None
        if not keep_k_st:
            target = dataclasses.replace(target, k_st=None)
        if poll.due(state.stamp) and spec.success(robot, scene) and loop is not None:  # type: ignore[arg-type]
            done["success"] = True
            loop.stop()  # after this tick, as the graph's controller does
        return target

    def tick(n: int, state: Any, tau: Any) -> None:
        wrench = loop.last_wrench if loop is not None else None
        acc.tick(controller, wrench)
        if on_tick is not None:
            on_tick(controller, state, wrench)

    loop = ControlLoop(robot, controller, target_provider=provide, on_tick=[tick])
    wall = time.perf_counter()
    ticks = loop.run(duration=spec.max_seconds if max_seconds is None else max_seconds)
    wall = time.perf_counter() - wall
    return policy_result(
        robot,
        task,
        gains.stiffness,
        seed,
        success=done["success"],
        ticks=ticks,
        wall_time=wall,
        stats=acc,
        polls=int(stats["polls"]),
        safety_rejections=int(controller.counters.targets_rejected),
    )
