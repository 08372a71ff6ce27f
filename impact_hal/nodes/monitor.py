"""The monitor node: a live rerun view of one robot's graph, from Zenoh only.

``python -m impact_hal.nodes.monitor [--config FILE] [--spawn] [--save out/demo.rrd] [--serve] [--band LO HI]``

It subscribes to ``state``, ``target``, ``diagnostics``, ``camera/*``, ``health``,
``episode`` and ``task``; the callbacks only keep the newest message of each. A `rate` Hz timer (30 by
default, wall clock) draws what is new through `impact_hal.monitor.recording.MonitorView`, with
the monitor's blueprint (docs/monitor.md): the robot from its URDF and the config's scene in 3D,
TCP and target poses with a trail, the stiffness ellipsoid, ``k_st`` and K_x/K_y/K_z, F_ext as an
arrow, |F| and F_z against the task's force band, gripper, camera images, and a timeline of the
controller's fault bits (every `Fault` bit by name, so new bits need no change here), holds and
every node's health changes. In simulation the controller's `TaskState` draws the task progress
(erased fraction, insertion depth) and the ink's erasure on the board, through the same
`MonitorView.log_task` as the in-process demo, and its success edges go on the timeline; without
it (a real robot) the ink is not drawn. Free bodies follow the hand while the gripper holds them (the
monitor hears the robot, not the simulator). States are drawn at most once per ``1 / rate`` s
of backend time too, so a lockstep run faster than real time does not flood the recording. It
runs in its own process: nothing here ever touches the 1 kHz loop.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from impact_hal.errors import ConfigError
from impact_hal.nodes.common import add_band_argument, node_parser, node_transport, run_node
from impact_hal.scene import Scene, build_scene
from impact_hal.transport import keys
from impact_hal.transport.messages import (
    ControllerDiagnostics,
    EpisodeEvent,
    Fault,
    Health,
    RobotObservation,
    Status,
    TaskState,
)
from impact_hal.transport.node import Node
from impact_hal.types import CameraFrame, ImpedanceTarget

if TYPE_CHECKING:
    from impact_hal.config import ImpactConfig
    from impact_hal.monitor.recording import MonitorView
    from impact_hal.transport.session import TransportConfig

__all__ = ["MonitorNode", "config_scene", "default_force_band", "fault_level", "fault_text", "main"]

log = logging.getLogger(__name__)


def fault_text(diag: ControllerDiagnostics) -> str:
    """A one-line description of the controller's fault bits (every bit of `Fault`, by name)."""
    names = [f.name for f in Fault if f and f in diag.faults]
    state = "holding at k_min" if diag.holding else "tracking"
    return f"controller {state}: {', '.join(n for n in names if n) or 'no fault'} (target age {diag.target_age:.3f} s)"


def fault_level(diag: ControllerDiagnostics) -> str:
    """ERROR while holding, WARN for a fault bit without a hold, INFO when all is clear again."""
    return "ERROR" if diag.holding else ("WARN" if diag.faults else "INFO")


def config_scene(config: ImpactConfig, seed: int | None = None) -> Scene | None:
    """The scene the config's backend builds (same name and seed), or None (a real robot)."""
    name = config.backend.options.get("scene")
    if name is None:
        return None
    return build_scene(str(name), int(config.backend.options.get("seed", 0) if seed is None else seed))


def default_force_band(scene: Scene | None) -> tuple[float, float] | None:
    """The force band of the task that runs in `scene`: its operator's AR gauge band on |F_ext|
    (`impact_hal.tasks.GaugeBand`, the same for every task today); None for a scene with no task."""
    from impact_hal.tasks import TASKS, GaugeBand

    if scene is None or not any(spec.scene == scene.name for spec in TASKS.values()):
        return None
    band = GaugeBand()
    return band.low, band.high


class MonitorNode(Node):
    """Keeps the newest message per channel (Zenoh threads), draws at `rate` Hz (its own thread)."""

    def __init__(
        self,
        view: MonitorView,
        robot: str = "panda",
        *,
        scene: Scene | None = None,
        name: str = "monitor",
        rate: float = 30.0,
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
    ) -> None:
        super().__init__(name, robot, transport=transport, handle_signals=handle_signals)
        from impact_hal.monitor.scene3d import GraspFollower

        self.view = view
        self.period = 1.0 / rate
        self._bodies = GraspFollower(scene) if scene is not None else None
        self._latest_lock = threading.Lock()  # the latest inputs (not Node._lock, which guards the key counters)
        self._state: RobotObservation | None = None
        self._target: ImpedanceTarget | None = None
        self._diag: ControllerDiagnostics | None = None
        self._frames: dict[str, CameraFrame] = {}
        self._health: list[Health] = []
        self._events: list[EpisodeEvent] = []
        self._task: TaskState | None = None
        self._drawn_task: TaskState | None = None
        self._drawn_stamp = -float("inf")
        self._last_faults: tuple[int, bool] | None = None
        self._node_status: dict[str, tuple[Status, str]] = {}
        self.drawn = {"state": 0, "camera": 0, "diagnostics": 0, "task": 0}
        self.subscribe(keys.state(robot), RobotObservation, self._keep("_state"))
        self.subscribe(keys.target(robot), ImpedanceTarget, self._keep("_target"))
        self.subscribe(keys.diagnostics(robot), ControllerDiagnostics, self._keep("_diag"))
        self.subscribe(keys.cameras_all(robot), CameraFrame, self._on_frame)
        self.subscribe(keys.health(robot), Health, self._on_health)
        self.subscribe(keys.episode(robot), EpisodeEvent, self._on_event)
        self.subscribe(keys.task(robot), TaskState, self._keep("_task"))

    def _keep(self, attr: str) -> Any:
        def store(msg: object) -> None:
            setattr(self, attr, msg)

        return store

    def _on_frame(self, frame: CameraFrame) -> None:
        self._frames[frame.name] = frame

    def _on_health(self, h: Health) -> None:
        with self._latest_lock:
            self._health.append(h)
            del self._health[:-256]

    def _on_event(self, e: EpisodeEvent) -> None:
        with self._latest_lock:
            self._events.append(e)

    # ------------------------------------------------------------------ drawing

    def tick(self) -> None:
        view = self.view
        frames, self._frames = self._frames, {}
        for frame in frames.values():
            view.set_time(frame.stamp)
            view.log_camera(frame)
            self.drawn["camera"] += 1
        obs = self._state
        if obs is not None and obs.stamp >= self._drawn_stamp + self.period:
            self._drawn_stamp = obs.stamp
            self._draw_state(obs)
        with self._latest_lock:
            health, self._health = self._health, []
            events, self._events = self._events, []
        task = self._task
        if task is not None and task is not self._drawn_task:
            self._draw_task(task)
        for h in health:
            self._draw_health(h)
        for e in events:
            view.log_text("episode", f"episode {e.episode} {e.kind.name}: {e.task}", level="INFO")

    def _draw_state(self, obs: RobotObservation) -> None:
        view = self.view
        view.set_time(obs.stamp)
        if obs.gripper is not None:
            view.log_gripper(obs.gripper)  # before the arm: the fingers are drawn at this width
        view.log_arm(obs.arm)
        at = obs.arm.tcp_pose.position
        view.log_wrench(obs.wrench, at)
        if self._bodies is not None:
            holding = obs.gripper is not None and obs.gripper.object_detected
            view.log_bodies(self._bodies.update(obs.arm.tcp_pose, holding))
        target = self._target
        if target is not None:
            view.log_target(target.pose)
        diag = self._diag
        if diag is not None:
            view.log_stiffness(diag.stiffness, diag.k_st, at)
            view.log_scalar("controller/target_age", min(diag.target_age, 10.0))
            view.log_scalar("controller/holding", float(diag.holding))
            for axis, value in zip(("fx", "fy", "fz", "tx", "ty", "tz"), diag.force, strict=True):
                view.log_scalar(f"controller/F_c/{axis}", float(value))
            key = (int(diag.faults), diag.holding)
            if key != self._last_faults:
                if self._last_faults is not None or diag.faults or diag.holding:
                    view.log_text("events/faults", fault_text(diag), level=fault_level(diag))
                self._last_faults = key
            self.drawn["diagnostics"] += 1
        self.drawn["state"] += 1

    def _draw_task(self, task: TaskState) -> None:
        """Progress and ink (the demo's `log_task`), and the success check's edges on the timeline."""
        view, last = self.view, self._drawn_task
        self._drawn_task = task
        view.set_time(task.stamp)
        view.log_task(task.as_task_state())
        if (last is None and task.success) or (last is not None and task.success != last.success):
            text = f"task {task.task}: " + ("success" if task.success else "no longer a success")
            view.log_text("task", text, level="INFO" if task.success else "WARN")
        self.drawn["task"] += 1

    def _draw_health(self, h: Health) -> None:
        now = (h.status, h.detail)
        if self._node_status.get(h.node) == now:
            return
        self._node_status[h.node] = now
        level = {Status.OK: "INFO", Status.DEGRADED: "WARN", Status.FAULT: "ERROR"}[h.status]
        self.view.log_text("health", f"{h.node}: {h.status.name} {h.detail}".rstrip(), level=level)

    def summary(self) -> dict[str, Any]:
        """The monitor's part of its run summary (`nodes.common.node_summary`): what it drew."""
        return {"drawn": dict(self.drawn)}

    def on_stop(self) -> None:
        try:
            self.tick()  # what arrived since the last draw
        finally:
            self.view.close()
        log.info("%s: drew %s", self.name, self.drawn)


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("monitor", __doc__)
    p.add_argument("--robot", default=None, help="robot name (default: the config's, else panda)")
    p.add_argument("--spawn", action="store_true", help="open a rerun viewer")
    p.add_argument("--save", default=None, help="write the recording to this .rrd file")
    p.add_argument("--serve", action="store_true", help="serve the web viewer")
    p.add_argument("--rate", type=float, default=30.0, help="drawing rate, Hz")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: the config's, as the controller)")
    add_band_argument(p, "force band (N) drawn on the force panel (default: the scene's task's gauge band, if any)")
    p.add_argument("--no-band", action="store_true", help="draw no force band")
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> MonitorNode:
    from impact_hal.monitor.blueprint import Layout, stiffness_range_for
    from impact_hal.monitor.recording import MonitorView

    if not (args.spawn or args.save or args.serve):
        args.spawn = True  # no output named: open a viewer
    scene = config_scene(config, args.seed)
    band = None if args.no_band else (tuple(args.band) if args.band else default_force_band(scene))
    try:
        layout = Layout(
            tuple(c.name for c in config.cameras),
            stiffness_range_for(config.controller.k_max),
            band,  # type: ignore[arg-type]
        )
    except ValueError as exc:
        raise ConfigError(f"--band: {exc}") from None
    # the ink is drawn only once the controller's task state says which is gone (simulation)
    view = MonitorView(
        "impact_hal_monitor", save=args.save, spawn=args.spawn, serve=args.serve, layout=layout, scene=scene, ink=False
    )
    return MonitorNode(
        view,
        args.robot or config.robot,
        scene=scene,
        name=args.name,
        rate=args.rate,
        transport=node_transport(config, args),
        handle_signals=True,
    )


def _saved_note(args: argparse.Namespace, code: int) -> None:
    """Where the recording went, once the node has stopped."""
    if args.save and Path(args.save).is_file():
        log.info("%s: recording saved to %s (open it with: impact view %s)", args.name, args.save, args.save)


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build, after=_saved_note)


if __name__ == "__main__":
    sys.exit(main())
