"""`impact eval --policy CKPT --graph`: the policy as the policy node, over Zenoh, in its own process.

The in-process rollout (`impact_hal.eval.rollout.run_policy_episode`) calls the policy from the
control loop; here each episode runs the deployed graph instead, on a private loopback port:

- this (the eval worker's) process is the **controller node** (`ControllerNode`, lockstep clock,
  one period per policy step), on the worker's simulator, reset to the episode's seed;
- ``python -m impact_hal.nodes.policy`` is the **policy node**, the deployed one, a fresh
  process per episode (a clean start; the node would also reset on a restarted clock),
  lockstep, on the CPU with one thread, like the in-process policy.

The lockstep clock makes the episode deterministic and not paced by the wall clock: the
simulation waits for each period's target. The two paths see the same inputs, so they give the
same result (`tests/test_eval_graph.py` checks it bit for bit): the wire carries float64 and raw
rgb8 (docs/wire.md), and at each period boundary, after the first tick's read and before its
compute (where the in-process rollout asks its policy), the controller renders the cameras the
policy reads and sends the frames with the boundary state (the node's own camera schedule
renders between ticks, staggered over the frame period, and nothing before the first tick).
Zenoh hands the frames and the state to the policy node's subscribers in either order
(measured: 4-6 of 35 steps answered with the previous period's frames, the first with none,
whatever the publishers' QoS); the policy node, in lockstep, answers a state only with frames
rendered from it (`PolicyNode`, "Frames in lockstep"); here its bounded wait for them is
longer than the controller's timeouts, so a frame that never comes ends the episode as an
error (the lockstep timeout) before the node could step on a stale one. The task's success
poll runs at the boundary too, and a success ends the episode after that tick, as in-process.
The telemetry and the episode statistics are tick hooks on the node's control loop, as
in-process.

What differs: the policy node always sends its ``k_st`` (a fixed law ignores it; in-process
drops it), and a non-finite prediction is a missed lockstep period (the node sends nothing):
the episode is then an error, not a result, because a lockstep timeout makes it depend on the
wall clock. Startup costs a Python process with torch per episode (seconds); docs/eval.md has
the timings.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from impact_hal.eval.rollout import POLICY_RATE_HZ, SuccessPoll, policy_gains, policy_result, policy_task
from impact_hal.nodes.controller import ControllerNode, ControllerOptions
from impact_hal.tasks.episode import EpisodeStats
from impact_hal.transport import keys
from impact_hal.transport.keys import QoS
from impact_hal.transport.session import ENV_CONNECT, ENV_LISTEN, ENV_MODE, ENV_PORT, TransportConfig, free_port
from impact_hal.types import CameraFrame

if TYPE_CHECKING:
    from impact_hal.config import ControllerConfig, ImpactConfig, SafetyConfig
    from impact_hal.interfaces import Robot
    from impact_hal.tasks.episode import EpisodeResult, TickObserver
    from impact_hal.types import ArmState

__all__ = ["GraphTimeouts", "policy_node_argv", "run_graph_episode"]

POLICY_MODULE = "impact_hal.nodes.policy"  # the deployed policy node
# the frames and the state block rather than drop: in lockstep the controller waits anyway, and a
# lost frame would stall the policy node's step until the state is re-sent
EVAL_QOS = QoS("block", keys.CHANNELS["state"].qos.priority)
MATCH_POLL_S = 0.01
WATCH_POLL_S = 0.05
LOG_TAIL_CHARS = 2000


@dataclasses.dataclass(frozen=True)
class GraphTimeouts:
    """Wall-clock limits of a graph episode, in s. `start`: for the policy node to come up
    (Python, torch, the checkpoint) and answer the first state; `period`: for each later
    answer (a paper-size model on a loaded CPU takes a good part of a second); `stop`: for
    the policy process to exit after SIGINT before it is killed."""

    start: float = 300.0
    period: float = 120.0
    stop: float = 10.0


class _EvalControllerNode(ControllerNode):
    """The controller node with the eval's work at each period boundary (module docstring): the
    policy's camera frames, rendered there and sent before the boundary state, and a hook
    (`on_boundary`, the success poll) at the same point of the tick as in-process."""

    def __init__(
        self,
        config: ImpactConfig,
        options: ControllerOptions,
        *,
        robot: Robot,
        transport: TransportConfig,
        cameras: tuple[str, ...],
        on_boundary: Callable[[ArmState], None],
        match_timeout: float,
    ) -> None:
        super().__init__(config, options, name="controller", transport=transport, robot=robot, qos={"state": EVAL_QOS})
        robot_name = config.robot
        self._frame_pubs = {c: self.publisher(keys.camera(robot_name, c), CameraFrame, qos=EVAL_QOS) for c in cameras}
        self._on_boundary = on_boundary
        self._match_timeout = match_timeout
        self._boundary_stamp: float | None = None
        self._frames: list[tuple[Any, CameraFrame]] = []
        self.boundaries = 0

    def publish_boundary(self, state: ArmState) -> None:
        if self._boundary_stamp is None:
            self._await_policy()
        if state.stamp != self._boundary_stamp:  # a new period (else a re-send while waiting)
            self._boundary_stamp = state.stamp
            self.boundaries += 1
            cams = self.robot.cameras  # type: ignore[union-attr]
            self._frames = [(pub, cams[name].read()) for name, pub in self._frame_pubs.items()]
            self._on_boundary(state)
        for pub, frame in self._frames:  # re-sent with a re-sent state
            pub.put(frame)
        super().publish_boundary(state)

    def _await_policy(self) -> None:
        """Until the policy node subscribes to the state and every camera (or the node stops, or
        `match_timeout`): a frame put before its subscriber exists is lost, and the policy node
        would wait for the next re-send of the state (50 ms) to get it."""
        deadline = time.monotonic() + self._match_timeout
        pubs = list(self._frame_pubs.values())
        while not self.stopping and time.monotonic() < deadline:
            if self.state_matched() and all(p.matched() for p in pubs):
                return
            time.sleep(MATCH_POLL_S)


def policy_node_argv(
    checkpoint: str | Path,
    config_path: str | Path,
    port: int,
    *,
    rate: float = POLICY_RATE_HZ,
    frame_wait: float = GraphTimeouts.start + GraphTimeouts.period,
) -> list[str]:
    """The policy node's command line: lockstep at `rate`, waiting up to `frame_wait` s for each
    state's frames, CPU, one thread, on `port`."""
    return [
        sys.executable,
        "-m",
        POLICY_MODULE,
        "--checkpoint",
        str(checkpoint),
        "--config",
        str(config_path),
        "--rate",
        repr(float(rate)),
        "--lockstep",
        "--frame-wait",
        repr(float(frame_wait)),
        "--device",
        "cpu",
        "--threads",
        "1",
        "--zenoh-mode",
        "peer",
        "--zenoh-port",
        str(port),
        "--log-level",
        "WARNING",
    ]


def _private_env(environ: Mapping[str, str]) -> dict[str, str]:
    """The environment without ``IMPACT_ZENOH_*`` (the port comes from the command line, and a
    user's connect / listen endpoints must not let an eval graph meet a live one)."""
    drop = {ENV_MODE, ENV_PORT, ENV_CONNECT, ENV_LISTEN}
    return {**{k: v for k, v in environ.items() if k not in drop}, "PYTHONUNBUFFERED": "1"}


def _tail(log: IO[bytes]) -> str:
    log.flush()
    log.seek(0, os.SEEK_END)
    size = log.tell()
    log.seek(max(0, size - LOG_TAIL_CHARS))
    return log.read().decode("utf-8", errors="replace").strip()


def _watch(proc: subprocess.Popen[bytes], node: ControllerNode, failure: list[str]) -> None:
    """Stop `node` when the policy process exits or a lockstep period times out."""
    while not node.stopping:
        if proc.poll() is not None:
            failure.append(f"the policy node exited with status {proc.returncode}")
            node.stop()
            return
        if node.lockstep_timeouts:
            failure.append("the policy node did not answer a lockstep period in time (the result would be wall-paced)")
            node.stop()
            return
        time.sleep(WATCH_POLL_S)


def _stop_process(proc: subprocess.Popen[bytes], grace: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_graph_episode(
    robot: Robot,
    condition_law: str,
    task: str,
    seed: int,
    max_seconds: float | None = None,
    *,
    checkpoint: str | Path,
    config: ImpactConfig,
    config_path: str | Path,
    cameras: tuple[str, ...],
    safety: SafetyConfig | None = None,
    controller_config: ControllerConfig | None = None,
    on_tick: TickObserver | None = None,
    rate: float = POLICY_RATE_HZ,
    timeouts: GraphTimeouts = GraphTimeouts(),
    log_path: str | Path | None = None,
) -> EpisodeResult:
    """`rollout.run_policy_episode`, with the policy node of `checkpoint` in its own process over
    Zenoh (module docstring). `config` is the worker's (its robot name, backend seed and
    limits), `config_path` its file (the policy node reads k_min / k_max there); `cameras` are
    the ones the checkpoint reads. The policy node's output goes to `log_path` (default: a
    temporary file, quoted in the error when the episode fails)."""
    gains = policy_gains(condition_law, controller_config)
    spec = policy_task(robot, task, cameras)
    robot.connect()  # a previous graph episode's node disconnected it when it stopped
    robot.reset(seed)  # the node resets again (same seed, same state): here for the start time
    dt = robot.control_period
    n_ticks = round((spec.max_seconds if max_seconds is None else max_seconds) / dt)
    node_cfg = dataclasses.replace(config, controller=gains, safety=safety or config.safety)
    options = ControllerOptions(
        clock="lockstep",
        period=1.0 / rate,
        state_rate=rate,  # the boundary states only
        diagnostics_rate=1.0,
        camera_fps=0.0,  # the frames go out at the boundaries (_EvalControllerNode)
        lockstep_timeout=timeouts.period,
        start_timeout=timeouts.start,
        sim_seconds=robot.now() + n_ticks * dt,
        seed=seed,
        tuning=False,
        progress=0.0,
    )
    port = free_port()
    poll = SuccessPoll(robot.now())
    stats = EpisodeStats()
    done = {"success": False}
    scene = robot.scene

    def on_boundary(state: ArmState) -> None:
        if poll.due(state.stamp) and spec.success(robot, scene):  # type: ignore[arg-type]
            done["success"] = True  # the node stops after this tick (`hook`), as the in-process loop does

    log_cm: Any = open(log_path, "w+b") if log_path is not None else tempfile.TemporaryFile()  # noqa: SIM115
    with log_cm as log:
        proc = subprocess.Popen(
            policy_node_argv(checkpoint, config_path, port, rate=rate, frame_wait=timeouts.start + timeouts.period),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=_private_env(os.environ),
        )
        failure: list[str] = []
        try:
            node = _EvalControllerNode(
                node_cfg,
                options,
                robot=robot,
                transport=TransportConfig(mode="peer", port=port),
                cameras=cameras,
                on_boundary=on_boundary,
                match_timeout=timeouts.start,
            )

            def hook(n: int, state: ArmState, applied: Any) -> None:
                wrench = node.loop.last_wrench
                stats.tick(node.controller, wrench)
                if on_tick is not None:
                    on_tick(node.controller, state, wrench)
                if done["success"]:
                    node.stop()

            node.loop.on_tick.append(hook)
            watcher = threading.Thread(target=_watch, args=(proc, node, failure), name="eval-graph-watch", daemon=True)
            watcher.start()
            wall = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):  # the node prints its run summary at exit
                code = node.run()
            wall = time.perf_counter() - wall
            watcher.join(timeout=1.0)
        finally:
            _stop_process(proc, timeouts.stop)
        if failure or code != 0:
            why = failure[0] if failure else f"the controller node failed (exit {code})"
            tail = _tail(log)
            last = tail.splitlines()[-1] if tail else "(no output)"
            where = f" (its output: {log_path})" if log_path is not None else f"; its output: {tail}"
            raise RuntimeError(f"{why}: {last}{where}")
    robot.connect()
    return policy_result(
        robot,
        task,
        gains.stiffness,
        seed,
        success=done["success"],
        ticks=node.loop.ticks,
        wall_time=wall,
        stats=stats,
        polls=node.boundaries,
        safety_rejections=int(node.controller.counters.targets_rejected),
    )
