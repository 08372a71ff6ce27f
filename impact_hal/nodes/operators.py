"""Operators for the teleop node: what turns the robot's state into targets and episode events.

An `Operator` is stepped by the teleop node at the device rate with the newest
`RobotObservation` and returns an `OperatorStep`. Three kinds:

- ``demo``: `PlanOperator`, the in-process demo's scripted wipe (`impact_hal.demo.PlanFollower`),
  timed from the first state it sees; one episode, then done.
- a task name (``wipe``, ``plug``: `impact_hal.tasks.TASKS`): the task's `ScriptedOperator`, a
  virtual VR hand acting through `TeleopSample` -> `ClutchMapper`, exactly like a person. Over
  Zenoh it sees what a person at a real robot sees: the robot's state, not the simulator's
  object poses or ink (it falls back to the scene description and the F/T sensor).
- ``keyboard``, ``spacemouse``, ``vr``: a person with an `impact_hal.teleop` device, through
  `ClutchOperator`; episodes until the node is stopped (run the node with ``--pace wall``).
- ``module:factory``: any callable ``factory(config, rate, seed) -> Operator``.

`ClutchOperator` adapts any `TeleopDevice` (scripted or human) through a `ClutchMapper`.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from impact_hal.config import ImpactConfig
from impact_hal.errors import ConfigError
from impact_hal.interfaces import TeleopDevice
from impact_hal.scene import Scene, build_scene
from impact_hal.teleop.clutch import OPENXR_TO_ROBOT, ClutchConfig, ClutchMapper, EpisodeOutcome
from impact_hal.teleop.keymap import GripperContinuity
from impact_hal.transport.messages import EpisodeKind, RobotObservation
from impact_hal.types import GripperState, ImpedanceTarget

__all__ = [
    "ClutchOperator",
    "Operator",
    "OperatorFactory",
    "OperatorStep",
    "PlanOperator",
    "StateView",
    "device_operator",
    "make_operator",
    "operator_names",
]

DEMO_TAIL = 0.5  # s the demo keeps its last target after the plan ends, as the in-process demo


@dataclass(frozen=True, slots=True)
class OperatorStep:
    """One step's result: the target to send (None: nothing new), an episode event, and
    whether the operator has finished (the teleop node then exits)."""

    target: ImpedanceTarget | None
    event: EpisodeKind | None = None
    done: bool = False


class Operator(Protocol):
    """Stepped at the device rate with the newest state (backend clock in `obs.stamp`)."""

    task: str

    def step(self, obs: RobotObservation) -> OperatorStep: ...

    def close(self) -> None: ...


OperatorFactory = Callable[[ImpactConfig, float, int], Operator]


def _scene(config: ImpactConfig, seed: int) -> Scene:
    name = config.backend.options.get("scene", "empty")
    return build_scene(str(name), seed)


class PlanOperator:
    """The demo's scripted wipe: `PlanFollower` targets, timed from the first state seen."""

    def __init__(self, scene: Scene, period: float, task: str = "wipe the whiteboard (scripted demo)") -> None:
        self.scene = scene
        self.period = period
        self.task = task
        self._t0: float | None = None
        self._follower: Any = None
        self._ended = False

    def step(self, obs: RobotObservation) -> OperatorStep:
        from impact_hal.demo import PlanFollower, wipe_plan

        if self._ended:
            return OperatorStep(None, done=True)
        event = None
        if self._follower is None:
            start = obs.arm.tcp_pose.position.copy()
            self._follower = PlanFollower(wipe_plan(self.scene, start), start, self.period)
            self._t0 = obs.stamp
            event = EpisodeKind.START
        t = obs.stamp - self._t0  # type: ignore[operator]
        if t > self._follower.duration + DEMO_TAIL:
            self._ended = True
            return OperatorStep(None, EpisodeKind.RETAIN, done=True)
        target = self._follower(dataclasses.replace(obs.arm, stamp=t))
        return OperatorStep(target, event)

    def close(self) -> None:
        """Nothing to release: the plan follower holds no resources."""


class _GripperView:
    def __init__(self, view: StateView) -> None:
        self._view = view

    def read(self) -> GripperState | None:
        return self._view.obs.gripper if self._view.obs is not None else None


class _Reader:
    def __init__(self, read: Callable[[], Any]) -> None:
        self.read = read


class StateView:
    """The robot as a remote operator sees it: the newest `RobotObservation`, read-only.

    Has what `impact_hal.tasks.ScriptedOperator` reads of a robot (``arm.read()``,
    ``ft.read()``, ``gripper.read()``, ``task_state()``) and no `object_pose`, so the
    operator perceives what it would at a real robot."""

    def __init__(self, has_gripper: bool = True) -> None:
        self.obs: RobotObservation | None = None
        self.arm = _Reader(lambda: self._require().arm)
        self.ft = _Reader(lambda: self._require().wrench)
        self.gripper = _GripperView(self) if has_gripper else None
        self.scene: Scene | None = None

    def _require(self) -> RobotObservation:
        if self.obs is None:
            raise RuntimeError("no robot state received yet")
        return self.obs

    def task_state(self) -> dict[str, Any]:
        return {}


_OUTCOME_KIND = {EpisodeOutcome.RETAIN: EpisodeKind.RETAIN, EpisodeOutcome.DISCARD: EpisodeKind.DISCARD}


class ClutchOperator:
    """A `TeleopDevice` through a `ClutchMapper`: START when the clutch first engages in an
    episode, RETAIN / DISCARD on the device's buttons; done after `episodes` episodes (0: never).
    A device with `GripperContinuity` starts its gripper command from the first state's measured
    width, so a restarted node never opens a held gripper."""

    def __init__(
        self,
        device: TeleopDevice,
        mapper: ClutchMapper,
        task: str = "",
        episodes: int = 1,
        view: StateView | None = None,
    ) -> None:
        self.device = device
        self.mapper = mapper
        self.task = task
        self.episodes = episodes
        self.view = view
        self._open = False
        self._ended = 0
        self._seeded = False
        device.connect()

    def step(self, obs: RobotObservation) -> OperatorStep:
        if self.view is not None:
            self.view.obs = obs
        if not self._seeded:
            self._seeded = True
            if isinstance(self.device, GripperContinuity) and obs.gripper is not None:
                self.device.start_gripper_at(obs.gripper.width, self.mapper.config.max_width)
        sample = self.device.read()
        if sample is None:
            return OperatorStep(None)
        out = self.mapper.update(sample, obs.arm.tcp_pose, stamp=obs.stamp)
        event = None
        if out.recording_active and not self._open:
            self._open, event = True, EpisodeKind.START
        done = False
        if out.event is not None:
            event = _OUTCOME_KIND[out.event.outcome]
            self._open = False
            self._ended += 1
            done = self.episodes > 0 and self._ended >= self.episodes
        return OperatorStep(out.target, event, done)

    def close(self) -> None:
        self.device.disconnect()


def plan_operator(config: ImpactConfig, rate: float, seed: int) -> Operator:
    """``demo``: the in-process demo's wipe plan."""
    scene = _scene(config, seed)
    if scene.wipe is None:
        raise ConfigError(f"--operator demo wipes a board: the config's scene is {scene.name!r}, use 'wipe'")
    return PlanOperator(scene, 1.0 / rate)


def task_operator(task: str, config: ImpactConfig, rate: float, seed: int) -> Operator:
    """A task's scripted operator (`impact_hal.tasks`), remote: it sees the state stream only."""
    from impact_hal.tasks import get_task

    spec = get_task(task)
    scene = _scene(config, seed)
    if scene.name != spec.scene:
        raise ConfigError(f"task {task!r} runs in scene {spec.scene!r}; the config's scene is {scene.name!r}")
    clutch = ClutchConfig(device_to_robot=OPENXR_TO_ROBOT)
    view = StateView()
    view.scene = scene
    rng = np.random.default_rng([int(seed), 0x0E7A])  # as tasks.run_episode: operator variation from the seed
    device = spec.operator(view, scene, rng, clutch)  # type: ignore[arg-type]
    return ClutchOperator(device, ClutchMapper(clutch), spec.description or task, episodes=1, view=view)


# Human input devices (impact_hal.teleop): class, and the device->robot rotation of its frame.
DEVICES: dict[str, tuple[str, np.ndarray | None]] = {
    "keyboard": ("impact_hal.teleop.keyboard:KeyboardTeleop", None),
    "spacemouse": ("impact_hal.teleop.spacemouse:SpaceMouseTeleop", None),
    "vr": ("impact_hal.teleop.vr_stream:VRStreamTeleop", OPENXR_TO_ROBOT),
}


def device_operator(name: str, config: ImpactConfig, rate: float, seed: int) -> Operator:
    """A human device (`DEVICES`) through the clutch mapping, episode after episode until stopped."""
    target, rotation = DEVICES[name]
    module, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    clutch = ClutchConfig() if rotation is None else ClutchConfig(device_to_robot=rotation)
    return ClutchOperator(cls(), ClutchMapper(clutch), f"teleoperation ({name})", episodes=0)


def _builtin() -> dict[str, OperatorFactory]:
    out: dict[str, OperatorFactory] = {"demo": plan_operator}
    for name in DEVICES:
        out[name] = lambda c, r, s, d=name: device_operator(d, c, r, s)
    try:
        from impact_hal.tasks import TASKS
    except ImportError:  # pragma: no cover - tasks are part of the package
        return out
    for name in TASKS:
        out[name] = lambda c, r, s, t=name: task_operator(t, c, r, s)
    return out


def operator_names() -> list[str]:
    """The built-in operator names (plus any ``module:factory``)."""
    return sorted(_builtin())


def make_operator(
    name: str, config: ImpactConfig, rate: float, seed: int, registry: Mapping[str, OperatorFactory] | None = None
) -> Operator:
    """Build the operator called `name` (a built-in name or ``module:factory``)."""
    table = dict(registry) if registry is not None else _builtin()
    factory = table.get(name)
    if factory is None and ":" in name:
        module, _, attr = name.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"operator {name!r}: cannot import {module}:{attr}: {exc}") from None
    if factory is None:
        raise ConfigError(f"unknown operator {name!r}; choose one of {sorted(table)} or give module:factory")
    return factory(config, rate, seed)
