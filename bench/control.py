"""Benchmark: controller tick time and the wipe scene's real-time factor under the adaptive law.

`impact bench control --json` imports this file and calls `add_arguments` and `run`.

- tick_p50_us / tick_p99_us: one full controller tick (impedance + stiffness law + safety), as
  timed by ControlLoop on every tick of the wipe run below (realistic states, 50 Hz targets).
  tick_replay_*: the same controller on 3000 recorded ticks of that run, replayed back to back
  without the simulator in between (warm caches: closer to a hardware loop, where no physics
  engine shares the core).
- pin_all_terms_us: Pinocchio computeAllTerms for the Panda on this machine, median over
  varying states, in the same run (the reference the tick is compared with; ratio = p99 / it).
- The timed run starts after `gc.collect(); gc.freeze()`, as the controller node's `LoopTuning`
  does: setup objects are never traversed again by the collector during the loop.
- rtf_wipe: simulated seconds per wall second of the backend's wipe scene at 1 kHz through
  ControlLoop (no rendering): move above the whiteboard, press the closed fingers 1 cm into it
  and wipe back and forth at up to 0.13 m/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import inspect
import math
import platform
import time
from typing import Any

import numpy as np

TARGET_PERIOD = 0.02  # s: targets at 50 Hz, as the policy sends them
REPLAY_TICKS = 3000
WARMUP_TICKS = 50


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", default="mujoco", help="backend to run the wipe scene on (default: mujoco)")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of the wipe run (default: 10)")
    parser.add_argument("--stiffness", default="adaptive", help="stiffness law: adaptive, low, high, learned")
    parser.add_argument("--scene", default="wipe", help="scene (default: wipe)")


def pin_all_terms_us(n: int = 20000) -> dict[str, float]:
    """computeAllTerms for the Panda: median and p99 in microseconds, over varying states."""
    import pinocchio as pin

    from impact_hal.model import PANDA_HOME, default_model

    model = default_model().model
    data = model.createData()
    rng = np.random.default_rng(0)
    qs = [PANDA_HOME + rng.normal(0.0, 0.2, 7) for _ in range(64)]
    dqs = [rng.normal(0.0, 0.5, 7) for _ in range(64)]
    ts = np.empty(n, dtype=np.int64)
    pc = time.perf_counter_ns
    cat = pin.computeAllTerms
    for i in range(n):
        q, dq = qs[i & 63], dqs[i & 63]
        t0 = pc()
        cat(model, data, q, dq)
        ts[i] = pc() - t0
    return {"p50": float(np.percentile(ts, 50)) / 1e3, "p99": float(np.percentile(ts, 99)) / 1e3}


def replay_ticks(
    spec: Any, stiffness: str, recorded: list[tuple[Any, Any, Any]], dt: float, passes: int = 5
) -> dict[str, float]:
    """The same ticks again, back to back without the simulator in between (warm caches, as on
    hardware where no physics engine shares the core): a fresh controller per pass; the best
    pass's percentiles (best-of-N, so other processes on a shared machine count less)."""
    from impact_hal.config import ControllerConfig
    from impact_hal.control import build_controller

    ctl = build_controller(spec, ControllerConfig(stiffness=stiffness))
    if not recorded:
        return {"p50": float("nan"), "p99": float("nan")}
    ts = np.empty(len(recorded), dtype=np.int64)
    pc = time.perf_counter_ns
    compute = ctl.compute
    best = {"p50": math.inf, "p99": math.inf}
    for _ in range(passes + 1):  # the first pass warms up
        ctl.reset()
        for i, (state, target, wrench) in enumerate(recorded):
            t0 = pc()
            compute(state, target, wrench, dt)
            ts[i] = pc() - t0
        p50, p99 = np.percentile(ts, [50, 99]) / 1e3
        if p99 < best["p99"]:
            best = {"p50": float(p50), "p99": float(p99)}
    return best


def _make_robot(backend: str, scene: str) -> Any:
    from impact_hal.config import load_backend

    cls = load_backend(backend)
    params = inspect.signature(cls.__init__).parameters
    kwargs: dict[str, Any] = {"cameras": ()}
    if "scene" in params:
        kwargs["scene"] = scene
    if "render" in params:
        kwargs["render"] = False
    return cls(**kwargs)


class WipeScript:
    """Scripted targets at 50 Hz: go above the board, press 1 cm into it, wipe along y."""

    def __init__(self, start: Any, board: tuple[float, float, float]) -> None:
        from impact_hal.types import ImpedanceTarget, Pose

        self._target, self._pose = ImpedanceTarget, Pose
        self.p0 = np.array(start.position)
        self.quat = np.array(start.quaternion)
        self.above = np.array([board[0], board[1], board[2] + 0.05])
        self.board = board
        self._next = 0.0

    def position(self, t: float) -> np.ndarray:
        if t < 2.0:  # approach
            s = 0.5 - 0.5 * math.cos(math.pi * t / 2.0)
            return self.p0 + s * (self.above - self.p0)
        press_z = self.board[2] - 0.01
        if t < 3.0:  # descend onto the board
            return np.array([self.above[0], self.above[1], self.above[2] + (t - 2.0) * (press_z - self.above[2])])
        y = self.board[1] + 0.08 * math.sin(2.0 * math.pi * 0.25 * (t - 3.0))
        return np.array([self.above[0], y, press_z])

    def __call__(self, state: Any) -> Any:
        t = state.stamp
        if t + 1e-9 < self._next:
            return None
        self._next = t + TARGET_PERIOD
        return self._target(self._pose(self.position(t), self.quat), t)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from impact_hal.config import ControllerConfig
    from impact_hal.control import ControlLoop, build_controller

    pin_stats = pin_all_terms_us()
    robot = _make_robot(args.backend, args.scene)
    with robot:
        robot.reset(0)
        ctl = build_controller(robot.spec, ControllerConfig(stiffness=args.stiffness))
        start = robot.arm.read().tcp_pose
        scene = robot.scene
        wipe = getattr(scene, "wipe", None) if scene is not None else None
        bx, by = (0.5, 0.05)
        for body in getattr(scene, "bodies", ()):
            if body.name == "whiteboard":
                bx, by = float(body.pose.position[0]), float(body.pose.position[1])
        board_z = wipe.board_top_z if wipe is not None else 0.0
        loop = ControlLoop(robot, ctl, target_provider=WipeScript(start, (bx, by, board_z)))
        n_ticks = round(args.seconds / robot.control_period)
        loop.run(n_ticks=WARMUP_TICKS)  # warm-up (also the first target), not timed
        loop.timer.reset()
        gc.collect()
        gc.freeze()
        t_sim0 = robot.now()
        t0 = time.perf_counter()
        ticks = loop.run(n_ticks=n_ticks)
        wall = time.perf_counter() - t0
        sim = robot.now() - t_sim0
        p50, p99, p_max = loop.timer.p50_us, loop.timer.p99_us, loop.timer.max_us
        # then record a stretch of ticks (untimed) to replay them without the simulator in between
        recorded: list[tuple[Any, Any, Any]] = []
        loop.on_tick.append(lambda n, s, tau: recorded.append((s, loop.target, loop.last_wrench)))
        loop.run(n_ticks=REPLAY_TICKS)
        counters = ctl.counters
        task = robot.task_state()
        k_st_final = ctl.k_st
    replay = replay_ticks(robot.spec, args.stiffness, recorded, robot.control_period)
    return {
        "backend": args.backend,
        "scene": args.scene,
        "stiffness": args.stiffness,
        "sim_seconds": round(sim, 6),
        "timed_ticks": ticks,
        "tick_p50_us": round(p50, 2),
        "tick_p99_us": round(p99, 2),
        "tick_max_us": round(p_max, 2),
        "tick_replay_p50_us": round(replay["p50"], 2),
        "tick_replay_p99_us": round(replay["p99"], 2),
        "pin_all_terms_us": round(pin_stats["p50"], 2),
        "pin_all_terms_p99_us": round(pin_stats["p99"], 2),
        "ratio": round(p99 / pin_stats["p50"], 2),
        "rtf_wipe": round(sim / wall, 3),
        "loop_tick_us": round(wall / max(ticks, 1) * 1e6, 2),
        "targets": {"tick_p99_us": 25.0, "ratio": 10.0, "rtf_wipe": 20.0},
        "k_st_final": round(k_st_final, 2),
        "safety": {k: v for k, v in dataclasses.asdict(counters).items() if v},
        "task_state": {k: v for k, v in task.items() if isinstance(v, (int, float, bool, str))},
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def main() -> None:
    import json

    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    print(json.dumps(run(parser.parse_args())))


if __name__ == "__main__":
    main()
