"""The main demo: a scripted wipe in simulation under the configured impedance controller.

The Panda grasps the eraser, presses it onto the whiteboard, sweeps over every mark, puts the
eraser back and returns home. Targets arrive at 50 Hz, as from a teleoperator; the 1 kHz loop
runs the configured stiffness law (adaptive by default), and everything is logged to a rerun
recording through the monitor's `MonitorView` and blueprint (docs/monitor.md): the robot, the
scene and the ink's erasure in 3D, trail, stiffness ellipsoid, k_st and K, force, gripper, both
cameras, task progress and holds; the file is compacted when the run ends. Runs on any
simulated backend named in the config; it finishes by itself.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from impact_hal.backends.render import frame_source
from impact_hal.config import create_robot, load_config
from impact_hal.control import ControlLoop, build_controller
from impact_hal.errors import ConfigError
from impact_hal.interfaces import Robot
from impact_hal.scene import TOP_DOWN, Scene
from impact_hal.types import ArmState, GripperCommand, ImpedanceTarget, Pose, Twist

__all__ = ["Segment", "main", "wipe_plan"]

TARGET_RATE_HZ = 50.0
# m of equilibrium below the board: ~14 N at k_min. With the task physics of docs/tasks.md (felt
# on whiteboard, mu_k 0.2) a 4.5 cm press no longer drags the tool past X_err_th = 5 cm and the
# adaptive law stayed at k_min; 7 cm does (k_st peaks 657 / 691 / 883 N/m on seeds 0 / 1 / 2, the
# board clean or 94 % clean as before). Chosen for the demo to show the law at work; it is not a
# comparison (that is `impact eval`, with the calibrated operator). At 9 cm seed 0 erased nothing
# (not investigated).
PRESS_DEPTH = 0.07
SWEEP_SPEED = 0.05  # m/s
CAMERA_PERIOD = 0.1  # s of sim time between logged camera frames
LOG_PERIOD = 1.0 / 30.0


@dataclass(frozen=True)
class Segment:
    """Move the equilibrium to `position` (top-down) over `duration` s, min-jerk, then hold the gripper command."""

    position: np.ndarray
    duration: float
    gripper: GripperCommand


def _min_jerk(s: float) -> tuple[float, float]:
    """Blend and its derivative (per unit s) of the minimum-jerk profile."""
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def wipe_plan(scene: Scene, home: np.ndarray) -> list[Segment]:
    """Waypoints for grasp, wipe every mark, return the eraser, go home."""
    if scene.wipe is None:
        raise ConfigError(f"the demo wipes a board: use scene 'wipe', not {scene.name!r}")
    eraser = scene.body(scene.wipe.eraser)
    if eraser.grasp is None:
        raise ConfigError("the eraser has no grasp pose")
    grasp = eraser.pose.compose(eraser.grasp).position
    lift = np.array([0.0, 0.0, 0.12])
    open_, close = GripperCommand(0.08, 0.1, 20.0), GripperCommand(0.0, 0.1, 40.0)
    # TCP height when the felt touches the board: board top + eraser bottom-to-grasp offset
    contact_z = scene.wipe.board_top_z + (grasp[2] - (eraser.pose.position[2] - scene.wipe.eraser_half_extents[2]))
    press_z = contact_z - PRESS_DEPTH
    # Unhurried, like an operator: fast moves at k_min lag beyond X_err_th, k_st rises, and the
    # paper's D = 2 zeta sqrt(K) (unit-mass damping) lets the stiffened arm overshoot.
    plan = [
        Segment(grasp + lift, 4.0, open_),
        Segment(grasp + np.array([0.0, 0.0, 0.03]), 2.0, open_),
        Segment(grasp, 1.5, open_),
        Segment(grasp, 0.8, close),
        Segment(grasp + lift, 2.0, close),
    ]
    hx = scene.wipe.eraser_half_extents[0]
    for mark in scene.wipe.marks:
        lo, hi = mark.cells.min(axis=0) - 0.01, mark.cells.max(axis=0) + 0.01
        xs = (
            np.arange(lo[0] + 0.6 * hx, hi[0] - 0.6 * hx + 1e-9, 1.4 * hx)
            if hi[0] - lo[0] > 1.2 * hx
            else [0.5 * (lo[0] + hi[0])]
        )
        y0, y1 = lo[1] - 0.02, hi[1] + 0.02
        start = np.array([xs[0], y0, contact_z + 0.03])
        plan.append(Segment(start, 3.0, close))
        plan.append(Segment(np.array([xs[0], y0, press_z]), 1.5, close))
        for i, x in enumerate(list(xs) * 2):
            ya, yb = (y0, y1) if i % 2 == 0 else (y1, y0)
            plan.append(Segment(np.array([x, ya, press_z]), 0.6, close))
            plan.append(Segment(np.array([x, yb, press_z]), abs(yb - ya) / SWEEP_SPEED, close))
        plan.append(Segment(plan[-1].position + np.array([0.0, 0.0, 0.03 + PRESS_DEPTH + 0.05]), 1.5, close))
    plan += [
        Segment(grasp + lift, 3.0, close),
        Segment(grasp + np.array([0.0, 0.0, 0.03]), 2.0, close),
        Segment(grasp + np.array([0.0, 0.0, 0.003]), 1.5, close),
        Segment(grasp + np.array([0.0, 0.0, 0.003]), 0.6, open_),
        Segment(grasp + lift, 1.5, open_),
        Segment(home, 3.0, open_),
    ]
    return plan


class PlanFollower:
    """Turns a segment list into 50 Hz `ImpedanceTarget`s from the backend clock."""

    def __init__(self, plan: list[Segment], start: np.ndarray, period: float) -> None:
        self.plan = plan
        self.start = start
        self.period = period
        self.ends = np.cumsum([s.duration for s in plan])
        self._next = 0.0
        self.current: ImpedanceTarget | None = None

    @property
    def duration(self) -> float:
        return float(self.ends[-1])

    def __call__(self, state: ArmState) -> ImpedanceTarget | None:
        t = state.stamp
        if t + 1e-9 < self._next:
            return None
        self._next = t + self.period
        i = int(np.searchsorted(self.ends, t, side="right"))
        if i >= len(self.plan):
            seg, frm, s0 = self.plan[-1], self.plan[-1].position, self.ends[-1] - self.plan[-1].duration
        else:
            seg, s0 = self.plan[i], self.ends[i] - self.plan[i].duration
            frm = self.start if i == 0 else self.plan[i - 1].position
        blend, rate = _min_jerk((t - s0) / seg.duration)
        pos = frm + blend * (seg.position - frm)
        vel = (rate / seg.duration) * (seg.position - frm) if i < len(self.plan) else np.zeros(3)
        self.current = ImpedanceTarget(Pose(pos, TOP_DOWN), t, Twist(vel), seg.gripper)
        return self.current


def run_demo(
    robot: Robot, config_path: Path, seconds: float | None, out: Path, render_workers: int = 2
) -> dict[str, float | str]:
    """Run the scripted wipe on a connected robot and log it to `out`; returns a summary. The
    cameras are drawn in `render_workers` processes where the backend allows (0: here)."""
    from impact_hal.monitor.blueprint import Layout, stiffness_range_for
    from impact_hal.monitor.recording import MonitorView

    cfg = load_config(config_path)
    scene = robot.scene
    if scene is None:
        raise ConfigError("the demo needs a simulated backend with a scene (mujoco, pybullet)")
    robot.reset(int(cfg.backend.options.get("seed", 0)))
    controller = build_controller(robot.spec, cfg.controller, cfg.safety)
    start = robot.arm.read().tcp_pose.position.copy()
    follower = PlanFollower(wipe_plan(scene, start), start, 1.0 / TARGET_RATE_HZ)
    # The demo presses to a planned depth (PRESS_DEPTH), not into a force band: no band drawn.
    layout = Layout(tuple(robot.cameras), stiffness_range_for(cfg.controller.k_max))
    view = MonitorView("impact_hal_demo", save=out, layout=layout, scene=scene)
    free = [b.name for b in scene.bodies if not b.fixed]
    log_every = max(1, round(LOG_PERIOD / robot.control_period))
    cam_every = max(1, round(CAMERA_PERIOD / robot.control_period))
    was_holding = [False]
    stats = {"k_st_min": math.inf, "k_st_max": 0.0, "peak_force": 0.0, "erased": 0.0}

    def publish(state: ArmState, wrench: object, diag: object) -> None:
        view.set_time(state.stamp)
        if robot.gripper is not None:
            view.log_gripper(robot.gripper.read())
        view.log_arm(state)
        if follower.current is not None:
            view.log_target(follower.current.pose)
        view.log_stiffness(diag.stiffness, diag.k_st, state.tcp_pose.position)  # type: ignore[attr-defined]
        view.log_wrench(wrench, state.tcp_pose.position)  # type: ignore[arg-type]
        task = robot.task_state()
        view.log_task(task)
        view.log_bodies({name: robot.object_pose(name) for name in free})
        erased = float(task.get("erased_fraction", 0.0))
        holding = bool(diag.holding)  # type: ignore[attr-defined]
        if holding != was_holding[0]:
            text = f"holding at k_min: target rejected ({diag.rejection})" if holding else "tracking again"  # type: ignore[attr-defined]
            view.log_fault(text, level="WARN" if holding else "INFO")
            was_holding[0] = holding
        stats["erased"] = erased
        stats["k_st_min"] = min(stats["k_st_min"], diag.k_st)  # type: ignore[attr-defined]
        stats["k_st_max"] = max(stats["k_st_max"], diag.k_st)  # type: ignore[attr-defined]
        stats["peak_force"] = max(stats["peak_force"], float(np.linalg.norm(wrench.force)))  # type: ignore[attr-defined]

    source = frame_source(robot, cfg, tuple(robot.cameras), render_workers)
    drawing: list[int] = []  # the frame set still being drawn while the physics steps on

    def show_drawn() -> None:
        for ticket in drawing:
            for frame in source.collect(ticket).values():
                view.set_time(frame.stamp)
                view.log_camera(frame)
        drawing.clear()

    def cameras(tick: int, state: ArmState, applied: np.ndarray) -> None:
        if tick % cam_every == 0:
            show_drawn()
            drawing.append(source.submit(robot))

    loop = ControlLoop(
        robot, controller, target_provider=follower, publish=publish, publish_every=log_every, on_tick=[cameras]
    )
    duration = follower.duration + 0.5 if seconds is None else seconds
    wall = time.perf_counter()
    try:
        ticks = loop.run(duration=duration)
        show_drawn()
    finally:
        source.close()
    wall = time.perf_counter() - wall
    view.close()
    size_before, size_after = view.compaction or (0, 0)
    final = robot.task_state()
    return {
        "backend": getattr(robot, "backend", "?"),
        "stiffness": cfg.controller.stiffness,
        "sim_s": round(ticks * robot.control_period, 3),
        "wall_s": round(wall, 2),
        "erased_fraction": round(float(final.get("erased_fraction", stats["erased"])), 3),
        "k_st_min": round(stats["k_st_min"], 1),
        "k_st_max": round(stats["k_st_max"], 1),
        "peak_force_n": round(stats["peak_force"], 2),
        "tick_p99_us": round(loop.timer.p99_us, 1),
        "torque_saturations": int(controller.counters.torque_saturated),
        "recording": str(out),
        "recording_bytes": size_after,
        "recording_bytes_uncompacted": size_before,
    }


def main(args: argparse.Namespace) -> int:
    """`impact demo`: run the scripted wipe and print a JSON summary."""
    config_path = Path(args.config)
    robot = create_robot(config_path)
    seconds = None if args.seconds is None or args.seconds <= 0 else float(args.seconds)
    with robot:
        summary = run_demo(robot, config_path, seconds, Path(args.out))
    print(json.dumps(summary, indent=2))
    print(f"open the recording with: impact view {args.out}   (or: impact view {args.out} --web)")
    return 0
