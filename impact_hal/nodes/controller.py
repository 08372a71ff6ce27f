"""The controller node: owns the backend and the 1 kHz `ControlLoop`; everything slower is Zenoh.

``python -m impact_hal.nodes.controller --config configs/mujoco_wipe.toml [--clock realtime|lockstep]``

- subscribes to ``impact/<robot>/target`` (`ImpedanceTarget`, latest wins) and ``command``
  (`CommandClaim`): targets are accepted from one commander at a time (`TargetInbox`; the
  first source after idle, or one that claims while none is active; it lapses after
  `target_timeout` of silence or on its release); another source's are rejected, counted
  (``command.foreign_targets``) and raise MULTIPLE_SOURCES;
- publishes ``state`` (`RobotObservation`, every `state_rate` Hz of the backend clock, 250 by
  default, up to every tick), ``diagnostics`` (`ControllerDiagnostics`: K_c, k_st, F_c, pose
  error, target age, fault bits; `diagnostics_rate` Hz and at once whenever holding starts or
  ends), the cameras (``--cameras inline``: ``camera/<name>``, `CameraFrame`, `camera_fps`,
  cameras staggered; ``--cameras snapshot``, simulation only: ``snapshot``, a `SceneSnapshot`
  per camera instant, which camera nodes render; ``--cameras node``: camera nodes own the
  cameras, so in simulation as ``snapshot``, and on hardware (a backend without snapshots) the
  robot is built with no camera, no device is opened here and no frame is sent), ``health`` and,
  in simulation where a task runs in the scene, ``task`` (`TaskState`: erased fraction and ink,
  plug insertion, the task's success check; `task_rate` Hz of backend time, 10 by
  default, and once more at stop; a real robot publishes none).

The loop never waits on Zenoh. A tick is ``read -> newest target -> compute -> write`` (in
realtime the target is taken after the read, so one that arrives while the loop sleeps or
`read` blocks is in the next torque); then, off that critical section, the tick's state and
diagnostics are encoded and put with congestion DROP from the loop thread (tens of
microseconds), and any due garbage collection runs (`LoopTuning`). With ``--cameras inline``
camera frames are rendered between ticks (a simulator can only render its own state, on its
thread) and handed to a worker thread that encodes and sends them; with ``--cameras snapshot``
the loop thread only takes the scene snapshot (20-40 us) and the camera node renders it in its
own process (docs/processes.md, "camera"; in lockstep a boundary waits for the frames of the
earlier snapshots). The subscriber only decodes and stores the newest target (`TargetInbox`:
one reference swap).

Watchdog: a target is restamped with its arrival time in the backend clock (realtime: now
minus the time it waited; lockstep: the period's start), and the controller's own
``target_timeout`` check (`SafetyConfig.target_timeout`, 0.1 s unless configured) holds the last
safe pose at ``k_min`` once the newest target is older than that; any hold (stale, rejected
target, speed reflex) ends on the next target within the jump limits of the held pose.
Holding is published at once (diagnostics ``holding`` + fault bits, health DEGRADED with the
reason and what ends the hold). The clocks are `impact_hal.nodes.clock`'s pacers.

Progress: every `progress` s of backend time (5 by default, ``--progress 0``: never) one log
line with the sim time, the real-time factor, the task's progress where the scene has one
(erased fraction of the ink, plug insertion) and the k_st applied, so a run under ``impact up``
shows where it is.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from impact_hal.config import ImpactConfig, create_robot
from impact_hal.control import ControlDiagnostics, ControlLoop, build_controller
from impact_hal.errors import ConfigError, ImpactError, UnsupportedOperationError
from impact_hal.nodes.clock import SPIN, Boundary, make_pacer
from impact_hal.nodes.common import (
    LOOP_SWITCH_INTERVAL,
    Arrival,
    LoopTuning,
    TargetInbox,
    TargetLatency,
    Worker,
    node_parser,
    node_transport,
    run_node,
)
from impact_hal.transport import keys
from impact_hal.transport.codec import Header
from impact_hal.transport.keys import QoS
from impact_hal.transport.messages import (
    CommandClaim,
    ControllerDiagnostics,
    Fault,
    Health,
    RobotObservation,
    Status,
    TaskState,
)
from impact_hal.transport.node import Node
from impact_hal.transport.watchdog import DEFAULT_TIMEOUT
from impact_hal.types import ArmState, CameraFrame, ImpedanceTarget, SceneSnapshot, Wrench

if TYPE_CHECKING:
    import zenoh

    from impact_hal.interfaces import Robot
    from impact_hal.transport.session import TransportConfig

__all__ = ["ControllerNode", "ControllerOptions", "faults_of", "hold_detail", "main", "to_wire"]

log = logging.getLogger(__name__)

# Why the controller holds -> the fault bit it reports (Rejection names, control/safety.py).
REJECTION_FAULTS: dict[str, Fault] = {
    "STALE": Fault.TARGET_STALE,
    "NONFINITE": Fault.TARGET_INVALID,
    "INVALID": Fault.TARGET_INVALID,
    "JUMP": Fault.TARGET_JUMP,
    "WORKSPACE": Fault.WORKSPACE,
    "NONFINITE_TORQUE": Fault.TORQUE_LIMIT,
    "TWIST": Fault.TARGET_LIMIT,
    "STIFFNESS": Fault.TARGET_LIMIT,
    "SPEED": Fault.SPEED_REFLEX,
    "JOINT_SPEED": Fault.SPEED_REFLEX,
}


CAMERA_MODES = ("inline", "snapshot", "node")


@dataclass(frozen=True)
class ControllerOptions:
    """Rates, clock and watchdog of the controller node (the command-line flags)."""

    clock: str = "realtime"
    state_rate: float = 250.0  # Hz of backend time; at most the control rate
    diagnostics_rate: float = 50.0  # Hz
    camera_fps: float = 30.0  # per camera; 0 = no frames
    cameras: str = "inline"  # inline: read / render the cameras here; snapshot: scene snapshots for camera nodes;
    # node: camera nodes own the cameras (snapshot in simulation; on hardware no camera in this process)
    camera_wait: float = 30.0  # lockstep + snapshot: wall s to wait for a camera node before the first tick
    target_timeout: float | None = None  # s of the clock in use; None: the config's, else 0.1
    period: float = 0.02  # s, lockstep policy period
    lockstep_timeout: float = 2.0  # wall s to wait for a period's target (0 = forever)
    start_timeout: float = 0.0  # wall s to wait for the first target in lockstep (0 = forever)
    sim_seconds: float = 0.0  # stop after this much backend time from the start (0 = until signalled)
    seed: int | None = None  # scene seed for the reset (default: the config's)
    summary: Path | None = None  # write the run summary (JSON) here at exit
    tuning: bool = True  # LoopTuning on the loop thread: timer slack, GIL switch interval, quiet GC
    rt_priority: int = 0  # SCHED_FIFO priority of the loop thread (0: normal scheduling)
    spin: float = SPIN  # s before each realtime deadline spent yielding instead of sleeping (0: sleep)
    progress: float = 5.0  # s of backend time between two progress log lines (0 = none)
    task_rate: float = 10.0  # Hz of backend time of the task state in simulation (0 = none)

    def __post_init__(self) -> None:
        for name in ("state_rate", "diagnostics_rate"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"{name} must be > 0 Hz, got {getattr(self, name)}")
        for name in (
            "camera_fps",
            "camera_wait",
            "lockstep_timeout",
            "start_timeout",
            "sim_seconds",
            "spin",
            "progress",
            "task_rate",
        ):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.cameras not in CAMERA_MODES:
            raise ConfigError(f"cameras must be one of {list(CAMERA_MODES)}, got {self.cameras!r}")
        if self.target_timeout is not None and not self.target_timeout > 0.0:
            raise ConfigError(f"target_timeout must be > 0 s, got {self.target_timeout}")
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError(f"rt_priority must be in [0, 99] (0: normal scheduling), got {self.rt_priority}")


def faults_of(diag: ControlDiagnostics, sources: int = 1) -> Fault:
    """The fault bits of a controller snapshot: why it holds, an empty tank, fields of the last
    accepted target that the active law ignores, and (`sources` > 1) targets rejected from a
    source that is not the commander."""
    faults = REJECTION_FAULTS.get(diag.rejection, Fault.NONE) if diag.holding else Fault.NONE
    if diag.tank_energy is not None and diag.tank_energy <= 0.0:
        faults |= Fault.ENERGY_TANK
    if diag.ignored_fields:
        faults |= Fault.IGNORED_FIELDS
    if sources > 1:
        faults |= Fault.MULTIPLE_SOURCES
    return faults


def hold_detail(diag: ControlDiagnostics) -> str:
    """Health detail while holding: why, and what ends the hold (the controller's own words)."""
    reason = REJECTION_FAULTS.get(diag.rejection, Fault.NONE).name or diag.rejection or "hold"
    waiting = diag.waiting_for or "a target within the jump limits of the held pose"
    return f"holding at k_min: {reason} ({diag.rejection}); waiting for {waiting}"


def to_wire(diag: ControlDiagnostics, target_age: float, faults: Fault) -> ControllerDiagnostics:
    """The wire message of a controller snapshot."""
    return ControllerDiagnostics(
        stamp=diag.stamp,
        k_st=diag.k_st,
        stiffness=diag.stiffness,
        force=diag.wrench,
        pose_error=diag.error,
        target_age=target_age,
        faults=faults,
        holding=diag.holding,
    )


class _CameraSchedule:
    """When each camera is due, in backend time; cameras are staggered over the frame period so
    two renders never land on the same tick."""

    def __init__(self, names: list[str], fps: float, t0: float) -> None:
        self.names = names
        self.period = 1.0 / fps if fps > 0.0 else math.inf
        n = max(1, len(names))
        self._next = [t0 + i * self.period / n for i in range(len(names))] if fps > 0.0 else []
        self.next_due = min(self._next, default=math.inf)

    def due(self, now: float) -> list[str]:
        out = []
        for i, t in enumerate(self._next):
            if now + 1e-9 >= t:
                out.append(self.names[i])
                nxt = t + self.period
                self._next[i] = nxt if nxt > now else now + self.period  # skip frames rather than burst
        self.next_due = min(self._next, default=math.inf)
        return out


class ControllerNode(Node):
    """The controller process (module docstring). `spin` runs the chosen clock's pacer."""

    def __init__(
        self,
        config: ImpactConfig,
        options: ControllerOptions | None = None,
        *,
        name: str = "controller",
        transport: TransportConfig | None = None,
        session: zenoh.Session | None = None,
        handle_signals: bool = False,
        robot: Robot | None = None,
        qos: Mapping[str, QoS] | None = None,
    ) -> None:
        self._ready = False  # the health thread starts in Node.__init__, before the setup below
        super().__init__(name, config.robot, transport=transport, session=session, handle_signals=handle_signals)
        self.options = opts = options or ControllerOptions()
        self.config = config
        self.robot: Robot | None = None
        self.worker: Worker | None = None
        self._final_summary: dict[str, Any] | None = None  # frozen by on_stop, before the robot goes
        self._qos = dict(qos or {})  # channel name -> QoS, replacing keys.CHANNELS' defaults
        try:
            self._setup(config, opts, robot)
        except BaseException:
            self._shutdown_robot()
            self.close()
            raise

    # ------------------------------------------------------------------ setup

    def _setup(self, config: ImpactConfig, opts: ControllerOptions, robot: Robot | None) -> None:
        # --cameras node: a simulator is drawn from snapshots; hardware cameras belong to the camera node
        self._camera_mode = opts.cameras
        if opts.cameras == "node":
            from impact_hal.backends.render import renders_snapshots

            self._camera_mode = "snapshot" if renders_snapshots(config) else "none"
            if robot is None and self._camera_mode == "none":
                robot = create_robot(_without_cameras(config))
        self.robot = robot if robot is not None else create_robot(config)
        self.robot.connect()
        self.simulated = self.robot.scene is not None
        if self.simulated:
            seed = opts.seed if opts.seed is not None else int(config.backend.options.get("seed", 0))
            self.robot.reset(seed)
        timeout = opts.target_timeout or config.safety.target_timeout or DEFAULT_TIMEOUT
        safety = dataclasses.replace(config.safety, target_timeout=timeout)
        self.target_timeout = timeout
        self.controller = build_controller(self.robot.spec, config.controller, safety)
        self.dt = float(self.robot.control_period)
        self._state_every = max(1, round(1.0 / (opts.state_rate * self.dt)))
        self._diag_every = diag_every = max(1, round(1.0 / (opts.diagnostics_rate * self.dt)))
        # The loop asks `_provide` for a new target between its read and its compute: realtime,
        # the newest one; lockstep, on a period's first tick, the pacer's boundary (publish the
        # state just read, wait for the period's target). The tick hook only records the tick;
        # its publishing runs after the tick returns (`_after_tick`), off the critical section.
        self._realtime = opts.clock == "realtime"
        self._boundary: Boundary | None = None
        self.loop = ControlLoop(self.robot, self.controller, target_provider=self._provide, on_tick=[self._on_tick])
        self._tick_args: tuple[int, ArmState, np.ndarray] | None = None
        self._tuning: LoopTuning | None = None
        robot_name = self.robot_name = config.robot
        qos = self._qos.get
        self._state_pub = self.publisher(keys.state(robot_name), RobotObservation, qos=qos("state"))
        self._diag_pub = self.publisher(keys.diagnostics(robot_name), ControllerDiagnostics, qos=qos("diagnostics"))
        self._edge_health_pub = self.publisher(keys.health(robot_name), Health)
        self._snapshots = self._camera_mode == "snapshot" and opts.camera_fps > 0.0
        self._snap_pub = None
        self.snapshots_sent = 0
        self._expected_cams: tuple[str, ...] = ()  # lockstep: cameras whose frames a boundary waits for
        self._drawn = threading.Condition()
        self._drawn_stamp: dict[str, float] = {}  # newest frame stamp per camera (lockstep + snapshot)
        self._snap_stamps: list[float] = []  # stamps of the snapshots not yet known to be drawn
        self.frame_waits = 0  # boundaries that waited for a camera node
        self.frame_wait_timeouts = 0
        if self._snapshots:  # camera nodes render; this process only says what to draw, when
            try:
                self.robot.scene_snapshot()
            except UnsupportedOperationError as exc:
                raise ConfigError(f"--cameras snapshot: {exc}; read the cameras here with --cameras inline") from None
            self._snap_pub = self.publisher(keys.snapshot(robot_name), SceneSnapshot, qos=qos("snapshot"))
            if not self._realtime:  # lockstep waits for the frames it asked for (`_wait_for_frames`)
                self._expected_cams = tuple(c.name for c in config.cameras)
                self.subscribe_headers(keys.cameras_all(robot_name), CameraFrame, self._on_frame_header)
            cams = []
            self._cams = _CameraSchedule(["snapshot"], opts.camera_fps, self.robot.now())
        else:
            cams = list(self.robot.cameras) if opts.camera_fps > 0.0 and self._camera_mode != "none" else []
            for cam in cams:  # the first read sets up a renderer (an EGL context: 100s of ms): not in the loop
                with contextlib.suppress(ImpactError):  # a real camera may have no frame yet
                    self.robot.cameras[cam].read()
            self._cams = _CameraSchedule(cams, opts.camera_fps, self.robot.now())
        self._cam_pubs = {c: self.publisher(keys.camera(robot_name, c), CameraFrame, qos=qos("camera")) for c in cams}
        self._task = _scene_task(self.robot) if self.simulated and opts.task_rate > 0.0 else None
        self._task_pub = (
            self.publisher(keys.task(robot_name), TaskState, qos=qos("task")) if self._task is not None else None
        )
        self._task_period = 1.0 / opts.task_rate if opts.task_rate > 0.0 else math.inf
        self._next_task = self.robot.now() if self._task is not None else math.inf  # the first tick publishes
        self.task_errors = 0
        self.worker = Worker(f"{self.name}-publish")
        # one commander at a time; it lapses after the watchdog's timeout of silence (wall s)
        self.inbox = TargetInbox(timeout)
        self.subscribe(keys.target(robot_name), ImpedanceTarget, self.inbox.on_target, with_header=True)
        self.subscribe(keys.command(robot_name), CommandClaim, self.inbox.on_command, with_header=True)
        self._pacer = make_pacer(
            opts.clock, self.simulated, opts.period, opts.lockstep_timeout, opts.start_timeout, opts.spin
        )
        # run state (read by the health thread: plain ints / floats)
        self.boundary_every = 0
        self.lockstep_timeouts = 0
        self.hold_events = 0
        self.camera_errors = 0
        self._applied = 0  # Arrival.n of the target in use
        self._arrival_stamp: float | None = None  # its arrival in backend time
        self._new_arrival: Arrival | None = None  # applied, not yet ticked (for target_hooks)
        self._holding = False
        self._hold_reason = Fault.NONE
        self._hold_detail = ""
        self._hold_key = ("", "")
        self._tau_prev = [0.0] * self.robot.spec.dof
        self.tau_max_abs = 0.0
        self.tau_max_step = 0.0
        self._k_st = [math.inf, 0.0]
        self._k_st_window = 0.0  # the highest k_st since the last progress line
        self._peak_force = 0.0
        self._failure = ""
        self._wall0 = time.monotonic()
        self._sim0 = self.robot.now()  # not self._t0: that is the Node's monotonic start, its uptime
        self._next_progress = self._sim0 + opts.progress if opts.progress > 0.0 else math.inf
        # called right after the first tick using a target returns (torque written, before the
        # tick's publishing): the transport benchmark's clock
        self.target_hooks: list[Callable[[Arrival], None]] = []
        self.picked_at = 0.0  # CLOCK_MONOTONIC s when the loop took the newest target
        self.latency = TargetLatency(lambda: self.picked_at)  # the summary's transport latency split
        self.target_hooks.append(self.latency)
        self._ready = True
        log.info(
            "%s: %s backend, clock %s, state %.0f Hz, diagnostics %.0f Hz, cameras %s at %.0f fps, "
            "target timeout %.3f s",
            self.name,
            getattr(self.robot, "backend", "?"),
            opts.clock,
            1.0 / (self._state_every * self.dt),
            1.0 / (diag_every * self.dt),
            cams or "none",
            opts.camera_fps,
            timeout,
        )

    # ------------------------------------------------------------ the pacer's API

    def state_matched(self) -> bool:
        """True once a subscriber listens to the state stream."""
        return self._state_pub.matched()

    @property
    def applied(self) -> int:
        return self._applied

    def now(self) -> float:
        return self.robot.now()  # type: ignore[union-attr]

    def _adopt(self, arrival: Arrival, stamp: float) -> ImpedanceTarget:
        """`arrival`'s target, restamped `stamp` (its arrival in backend time), as the one in use."""
        target = arrival.target
        if target.stamp != stamp:
            target = dataclasses.replace(target, stamp=stamp)
        self._applied = arrival.n
        self._arrival_stamp = stamp
        self._new_arrival = arrival
        return target

    def _provide(self, state: ArmState) -> ImpedanceTarget | None:
        """The loop's target provider (after `read`, before the compute): a new target or None."""
        boundary = self._boundary
        if boundary is not None:  # lockstep, a period's first tick
            self._boundary = None
            picked = boundary(state)
            if picked is None:
                return None
            self.picked_at = time.monotonic()
            return self._adopt(*picked)
        if not self._realtime:
            return None
        a = self.inbox.latest  # realtime: the newest target if it is new, stamped with its arrival
        if a is None or a.n == self._applied:
            return None
        self.picked_at = mono = time.monotonic()
        waited = mono - a.mono  # in the inbox: its arrival is now minus that, in backend time
        return self._adopt(a, self.now() - (waited if waited > 0.0 else 0.0))

    def tick(self, boundary: Boundary | None = None) -> None:
        """One control tick (read, new target, compute, write), the target hooks, then the
        tick's publishing, the camera frames due, the sim-time limit and any due collection."""
        self._boundary = boundary
        try:
            self.loop.step()
        finally:
            self._boundary = None
        arrival = self._new_arrival
        if arrival is not None:
            self._new_arrival = None
            for hook in self.target_hooks:
                hook(arrival)
        self._after_tick()
        now = self.loop.last_state.stamp + self.dt  # type: ignore[union-attr]
        if now + 1e-9 >= self._cams.next_due:
            self._render(self._cams.due(now))
        if now + 1e-9 >= self._next_progress:
            self._next_progress += self.options.progress
            self._report_progress(now)
        if now + 1e-9 >= self._next_task:
            self._next_task = max(self._next_task + self._task_period, now)
            task = self._task_state(now)
            if task is not None and self.worker is not None:
                self.worker.post(lambda: self._task_pub.put(task()))  # type: ignore[union-attr]
        run_for = self.options.sim_seconds  # of backend time since the start: a robot's clock is not at 0 then
        if run_for and now + 1e-9 >= self._sim0 + run_for:
            self.stop()
        tuning = self._tuning
        if tuning is not None:
            if self.loop.ticks == 1:
                tuning.freeze()  # what the first tick loaded lazily
            tuning.collect()

    def publish_boundary(self, state: ArmState) -> None:
        """Lockstep: publish `state`, the one at the start of a period (what the operator answers)."""
        self._wait_for_frames(state.stamp)
        self._publish_state(state, self.robot.ft.read())  # type: ignore[union-attr]

    def _on_frame_header(self, key: str, header: Header) -> None:
        with self._drawn:
            name = key.rsplit("/", 1)[-1]
            self._drawn_stamp[name] = max(header.stamp, self._drawn_stamp.get(name, -math.inf))
            self._drawn.notify_all()

    def _wait_for_frames(self, stamp: float) -> None:
        """Lockstep with camera nodes: before the boundary state at `stamp` goes out, wait until
        every camera's frame of each snapshot taken before it has arrived, so every subscriber
        (recorder, monitor) gets every frame and a run is repeatable. The snapshot of this very
        tick is drawn during the period, in parallel with the physics (the policy node waits
        for it itself: --frame-wait). Bounded by --lockstep-timeout; a timeout is counted."""
        if not self._expected_cams:
            return
        due = [t for t in self._snap_stamps if t < stamp - 1e-9]
        if not due:
            return
        want = max(due)
        timeout = self.options.lockstep_timeout or None
        deadline = None if timeout is None else time.monotonic() + timeout

        def drawn() -> bool:
            return all(self._drawn_stamp.get(c, -math.inf) >= want - 1e-9 for c in self._expected_cams)

        with self._drawn:
            if not drawn():
                self.frame_waits += 1
            while not drawn() and not self.stopping:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0.0:
                    self.frame_wait_timeouts += 1
                    if self.frame_wait_timeouts in (1, 10, 100) or self.frame_wait_timeouts % 1000 == 0:
                        have = {c: self._drawn_stamp.get(c) for c in self._expected_cams}
                        log.warning(
                            "%s: no frames of t=%.6f s from the camera nodes within %.1f s (newest: %s; %d so far)",
                            self.name,
                            want,
                            timeout,
                            have,
                            self.frame_wait_timeouts,
                        )
                    break
                self._drawn.wait(0.05 if left is None else min(left, 0.05))
        self._snap_stamps = [t for t in self._snap_stamps if t >= stamp - 1e-9]

    # ------------------------------------------------------------ per tick

    def _on_tick(self, n: int, state: ArmState, applied: np.ndarray) -> None:
        """The loop's tick hook, right after `write`: only remember the tick."""
        self._tick_args = (n, state, applied)

    def _after_tick(self) -> None:
        """The tick's bookkeeping and publishing, after the torque is written."""
        args = self._tick_args
        if args is None:  # pragma: no cover - the loop always calls the hook
            return
        self._tick_args = None
        n, state, applied = args
        tau = applied.tolist()  # Python floats: cheaper than numpy calls on 7 elements
        d = [x - p for x, p in zip(tau, self._tau_prev, strict=True)]
        big = max(max(tau), -min(tau))
        step = max(max(d), -min(d))
        self._tau_prev = tau
        if big > self.tau_max_abs:
            self.tau_max_abs = big
        if step > self.tau_max_step:
            self.tau_max_step = step
        loop = self.loop
        if n % self._state_every == 0 and not (self.boundary_every and n % self.boundary_every == 0):
            self._publish_state(state, loop.last_wrench)  # type: ignore[arg-type]
        if n % self._diag_every == 0:
            self._on_diagnostics(state, loop.last_wrench, self.controller.diagnostics())  # type: ignore[arg-type]
        holding = self.controller.holding
        if holding != self._holding:
            self._holding = holding
            self._on_hold_edge(holding)

    def _publish_state(self, state: ArmState, wrench: Wrench) -> None:
        gripper = self.robot.gripper  # type: ignore[union-attr]
        self._state_pub.put(RobotObservation(state, wrench, None if gripper is None else gripper.read()))
        f0, f1, f2 = wrench.force.tolist()
        f = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if f > self._peak_force:
            self._peak_force = f

    def _on_diagnostics(self, state: ArmState, wrench: Wrench, diag: ControlDiagnostics) -> None:
        self._diag_pub.put(self._wire(diag, state.stamp))
        if diag.holding and self._holding and (diag.rejection, diag.waiting_for) != self._hold_key:
            self._note_hold(diag)  # still holding, for another reason (a stale target, then a jump)
        k = diag.k_st
        if k > self._k_st_window:
            self._k_st_window = k
        if not diag.holding and self._arrival_stamp is not None:
            self._k_st = [min(self._k_st[0], k), max(self._k_st[1], k)]

    def _wire(self, diag: ControlDiagnostics, now: float) -> ControllerDiagnostics:
        age = math.inf if self._arrival_stamp is None else max(0.0, now - self._arrival_stamp)
        return to_wire(diag, age, faults_of(diag, 2 if self.inbox.foreign_within() else 1))

    def _note_hold(self, diag: ControlDiagnostics) -> None:
        """Remember why the controller holds (health reads it from its own thread)."""
        holding = diag.holding
        self._hold_key = (diag.rejection, diag.waiting_for) if holding else ("", "")
        self._hold_reason = REJECTION_FAULTS.get(diag.rejection, Fault.NONE) if holding else Fault.NONE
        self._hold_detail = hold_detail(diag) if holding else ""

    def _on_hold_edge(self, holding: bool) -> None:
        """Publish a hold (or its end) at once: diagnostics now, health from the worker."""
        diag = self.controller.diagnostics()
        self._diag_pub.put(self._wire(diag, diag.stamp))
        self._note_hold(diag)
        if holding:
            self.hold_events += 1
            log.warning("%s: %s (t=%.3f s)", self.name, self._hold_detail, diag.stamp)
        else:
            log.info("%s: tracking again at t=%.3f s", self.name, diag.stamp)
        if self.worker is not None:
            self.worker.post(lambda: self._edge_health_pub.put(self.health()))

    def _report_progress(self, now: float) -> None:
        """One progress line (module docstring): read here, on the loop thread (a simulator's
        state is only read on its own thread), logged from the worker."""
        task = self.robot.task_state()  # type: ignore[union-attr]
        sim = now - self._sim0
        wall = time.monotonic() - self._wall0
        parts = [f"t = {sim:.1f} s sim"]
        if wall > 0.0:
            parts.append(f"{sim / wall:.2f}x real time")
        erased = task.get("erased_fraction")
        if isinstance(erased, (int, float)):
            parts.append(f"erased {100.0 * erased:.0f}% of the ink")
        if "plug_inserted" in task:
            depth_mm = 1e3 * float(task.get("insertion_depth", 0.0))
            parts.append(f"plug {'in' if task['plug_inserted'] else 'out'} ({depth_mm:.1f} mm deep)")
        k_now, k_top = self.controller.k_st, max(self._k_st_window, self.controller.k_st)
        self._k_st_window = 0.0
        parts.append(f"k_st {k_now:.0f} N/m (up to {k_top:.0f} since the last line)")
        line = f"{self.name}: " + ", ".join(parts)
        if self.worker is None or not self.worker.post(lambda: log.info("%s", line)):
            log.info("%s", line)

    def _task_state(self, now: float) -> Callable[[], TaskState] | None:
        """Read the scene's task state and success check here, on the loop thread (a simulator is
        read on its own thread); the returned call builds the message (on the worker). None when
        the check failed: counted and logged, the loop goes on."""
        name, spec = self._task  # type: ignore[misc]
        robot = self.robot
        try:
            state = robot.task_state()  # type: ignore[union-attr]
            success = bool(spec.success(robot, robot.scene))  # type: ignore[union-attr]
        except Exception as exc:
            self.task_errors += 1
            if self.task_errors in (1, 10, 100) or self.task_errors % 1000 == 0:
                log.warning("%s: task state of %s: %s (%d errors)", self.name, name, exc, self.task_errors)
            return None
        return lambda: TaskState.from_task_state(now, name, success, state)

    def _render(self, names: list[str]) -> None:
        robot = self.robot
        assert robot is not None
        assert self.worker is not None
        if self._snap_pub is not None:  # --cameras snapshot: what to draw, read here, sent off the loop
            snap = robot.scene_snapshot()
            self.worker.post(lambda p=self._snap_pub, m=snap: p.put(m))
            self.snapshots_sent += 1
            if self._expected_cams:
                self._snap_stamps.append(snap.stamp)
            return
        for cam in names:
            try:
                frame = robot.cameras[cam].read()  # in simulation: renders now, on this thread
            except ImpactError as exc:  # a camera that fails must not stop the arm's loop
                self.camera_errors += 1
                if self.camera_errors in (1, 10, 100) or self.camera_errors % 1000 == 0:
                    log.warning("%s: camera %s: %s (%d errors)", self.name, cam, exc, self.camera_errors)
                continue
            pub = self._cam_pubs[cam]
            self.worker.post(lambda p=pub, f=frame: p.put(f))

    # ------------------------------------------------------------ health

    def health_status(self) -> tuple[Status, str]:
        status, detail = super().health_status()
        if not self._ready:
            return status, detail or "starting"
        if self._failure:
            return Status.FAULT, self._failure
        if self._holding:
            return max(status, Status.DEGRADED), self._hold_detail or f"holding at k_min: {self._hold_reason.name}"
        if self.inbox.foreign_within():
            inbox = self.inbox
            who = f"{inbox.commander:08x}" + (f" ({inbox.commander_name})" if inbox.commander_name else "")
            return max(status, Status.DEGRADED), f"rejecting targets from other sources: {who} commands"
        if self._arrival_stamp is None and status == Status.OK:
            return status, "waiting for the first target"
        return status, detail

    def counters(self) -> dict[str, int]:
        out = super().counters()
        if not self._ready:
            return out
        c = self.controller.counters
        out |= {f"control.{f.name}": getattr(c, f.name) for f in dataclasses.fields(c)}  # every safety event
        out |= self.inbox.counters()
        out |= {
            "loop.ticks": self.loop.ticks,
            "control.targets_rejected": c.targets_rejected,
            "control.hold_events": self.hold_events,
            "tau.max_abs_mNm": round(self.tau_max_abs * 1e3),
            "tau.max_step_mNm": round(self.tau_max_step * 1e3),
            "lockstep.timeouts": self.lockstep_timeouts,
            "camera.errors": self.camera_errors,
            "task.errors": self.task_errors,
        }
        if self.worker is not None:
            out |= {"publish.dropped": self.worker.dropped, "publish.failed": self.worker.failed}
        return {k: v for k, v in out.items() if v}

    # ------------------------------------------------------------ lifecycle

    def _wait_for_camera_nodes(self) -> None:
        """Lockstep with --cameras snapshot: the frames of the first states must not be lost to a
        camera node still starting, so wait (bounded by --camera-wait) until one subscribes."""
        pub, wait = self._snap_pub, self.options.camera_wait
        if pub is None or self._realtime or wait <= 0.0 or pub.matched():
            return
        log.info("%s: waiting up to %.0f s for a camera node (python -m impact_hal.nodes.camera)", self.name, wait)
        deadline = time.monotonic() + wait
        while not pub.matched():
            if self.wait(0.02):
                return
            if time.monotonic() > deadline:
                log.warning("%s: no camera node subscribed within %.0f s; running without frames", self.name, wait)
                return

    def spin(self) -> None:
        self._wait_for_camera_nodes()
        self._wall0 = time.monotonic()
        opts = self.options
        tuning = LoopTuning(rt_priority=opts.rt_priority) if opts.tuning else None
        try:
            if tuning is None:
                self._pacer.run(self)
                return
            with tuning:
                log.info("%s: loop thread: %s", self.name, ", ".join(tuning.applied) or "no tuning applied")
                self._tuning = tuning
                self._pacer.run(self)
        except Exception as exc:
            self._failure = f"control loop failed: {type(exc).__name__}: {exc}"
            raise
        finally:
            self._tuning = None

    def summary(self) -> dict[str, Any]:
        """What the run did (JSON-ready): time, final state, task state, stiffness, limits, tick
        timing, the targets' latency split (`TargetLatency`), camera errors, counters. Frozen at
        stop: after `on_stop` it returns what it said then (the robot is disconnected)."""
        if self._final_summary is not None:
            return self._final_summary
        robot, loop = self.robot, self.loop
        assert robot is not None
        last = loop.last_state
        final: dict[str, Any] = {}
        if last is not None:
            final = {
                "stamp": last.stamp,
                "q": last.q.tolist(),
                "dq": last.dq.tolist(),
                "tcp_position": last.tcp_pose.position.tolist(),
                "tcp_quaternion": last.tcp_pose.quaternion.tolist(),
            }
        task = {k: v for k, v in robot.task_state().items() if isinstance(v, (int, float, bool, str))}
        k_lo, k_hi = self._k_st
        return {
            "node": self.name,
            "backend": getattr(robot, "backend", "?"),
            "clock": self.options.clock,
            "ticks": loop.ticks,
            "sim_s": round(loop.ticks * self.dt, 6),
            "wall_s": round(time.monotonic() - self._wall0, 3),
            "final": final,
            "task_state": task,
            "k_st_min": None if math.isinf(k_lo) else round(k_lo, 2),
            "k_st_max": round(k_hi, 2),
            "peak_force_n": round(self._peak_force, 3),
            "tau_max_abs_nm": round(self.tau_max_abs, 4),
            "tau_max_step_nm": round(self.tau_max_step, 4),
            "tick_p50_us": round(loop.timer.p50_us, 1) if loop.ticks else None,
            "tick_p99_us": round(loop.timer.p99_us, 1) if loop.ticks else None,
            "tick_max_us": round(loop.timer.max_us, 1) if loop.ticks else None,
            "latency": self.latency.summary(),
            "camera": {
                "errors": self.camera_errors,
                "mode": self.options.cameras,
                "snapshots_sent": self.snapshots_sent,
                "frame_waits": self.frame_waits,
                "frame_wait_timeouts": self.frame_wait_timeouts,
            },
            "overruns": self.overruns,
            "lockstep_timeouts": self.lockstep_timeouts,
            "hold_events": self.hold_events,
            "counters": self.counters(),
        }

    def on_stop(self) -> None:
        if self.robot is not None and self.robot.is_connected:
            if self._ready and self._task_pub is not None and self.loop.last_state is not None:
                final = self._task_state(self.loop.last_state.stamp + self.dt)  # the loop has stopped
                if final is not None:
                    self._task_pub.put(final())  # the end state, success included, for whoever listens
            self._final_summary = self.summary()
            text = json.dumps(self._final_summary)
            path = self.options.summary
            if path is not None:  # first: the print below may find stdout gone (a `| tee` killed by Ctrl-C)
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text(text)
                except OSError as exc:
                    log.error("%s: cannot write the summary to %s: %s", self.name, path, exc)
            print_summary(text)
        if self.worker is not None:
            self.worker.close()
        self._shutdown_robot()

    def _shutdown_robot(self) -> None:
        robot = self.robot
        if robot is not None and robot.is_connected:
            try:
                robot.disconnect()
            except Exception:
                log.exception("%s: disconnecting the robot failed", self.name)


def _without_cameras(config: ImpactConfig) -> ImpactConfig:
    """`config` with no camera and no camera device: the robot of ``--cameras node`` on hardware."""
    options = {k: v for k, v in config.backend.options.items() if k != "camera_devices"}
    return dataclasses.replace(config, cameras=(), backend=dataclasses.replace(config.backend, options=options))


def _scene_task(robot: Robot) -> tuple[str, Any] | None:
    """(name, `TaskSpec`) of the registered task that runs in `robot`'s scene, or None."""
    from impact_hal.tasks import TASKS

    scene = robot.scene
    if scene is None:
        return None
    return next(((name, spec) for name, spec in TASKS.items() if spec.scene == scene.name), None)


def print_summary(text: str) -> None:
    """Print the run summary line; a closed stdout (its reader died: ``| tee`` on Ctrl-C) is
    logged and stdout pointed at /dev/null, so neither this nor the interpreter's final flush
    raises (BrokenPipeError) and the shutdown goes on."""
    try:
        print(text, flush=True)
    except (BrokenPipeError, ValueError) as exc:  # ValueError: stdout already closed
        log.warning("controller: stdout is closed (%s): the summary was not printed", type(exc).__name__)
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)


# ---------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("controller", __doc__, config_required=True)
    d = ControllerOptions()
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=d.clock, help="wall-paced or lockstep")
    p.add_argument("--state-rate", type=float, default=d.state_rate, help="state publication rate, Hz (<= 1000)")
    p.add_argument("--diagnostics-rate", type=float, default=d.diagnostics_rate, help="diagnostics rate, Hz")
    p.add_argument(
        "--cameras",
        choices=CAMERA_MODES,
        default=d.cameras,
        help="inline: render / read the cameras in this process; snapshot: publish scene snapshots at "
        "--camera-fps for camera nodes (python -m impact_hal.nodes.camera) to render; node: camera nodes own "
        "the cameras (snapshot in simulation; on hardware this process opens no camera)",
    )
    p.add_argument(
        "--camera-wait",
        type=float,
        default=d.camera_wait,
        help="lockstep with --cameras snapshot: wall s to wait for a camera node to subscribe (0: do not wait)",
    )
    p.add_argument("--camera-fps", type=float, default=d.camera_fps, help="frames per second per camera (0: none)")
    p.add_argument("--target-timeout", type=float, default=None, help="watchdog, s of the clock in use (0.1)")
    p.add_argument("--period", type=float, default=d.period, help="lockstep: policy period, s (20 ms = 20 ticks)")
    p.add_argument("--lockstep-timeout", type=float, default=d.lockstep_timeout, help="lockstep: wall s per target")
    p.add_argument("--start-timeout", type=float, default=d.start_timeout, help="lockstep: wall s for the first")
    p.add_argument(
        "--sim-seconds",
        type=float,
        default=d.sim_seconds,
        help="stop after this backend time from the start (0: never)",
    )
    p.add_argument("--seed", type=int, default=None, help="scene seed of the reset (default: the config's)")
    p.add_argument(
        "--rt-priority", type=int, default=d.rt_priority, help="SCHED_FIFO priority of the loop thread (0: none)"
    )
    p.add_argument(
        "--no-tuning",
        action="store_true",
        help=f"leave timer slack, GIL switch interval ({LOOP_SWITCH_INTERVAL * 1e6:.0f} us) and GC as they are",
    )
    p.add_argument("--spin", type=float, default=d.spin, help="realtime: s before each deadline spent yielding")
    p.add_argument(
        "--progress", type=float, default=d.progress, help="s of backend time between progress lines (0: none)"
    )
    p.add_argument(
        "--task-rate", type=float, default=d.task_rate, help="simulation: task state rate, Hz of backend time (0: none)"
    )
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> ControllerNode:
    options = ControllerOptions(
        clock=args.clock,
        state_rate=args.state_rate,
        diagnostics_rate=args.diagnostics_rate,
        camera_fps=args.camera_fps,
        cameras=args.cameras,
        camera_wait=args.camera_wait,
        target_timeout=args.target_timeout,
        period=args.period,
        lockstep_timeout=args.lockstep_timeout,
        start_timeout=args.start_timeout,
        sim_seconds=args.sim_seconds,
        seed=args.seed,
        summary=args.summary,
        tuning=not args.no_tuning,
        rt_priority=args.rt_priority,
        spin=args.spin,
        progress=args.progress,
        task_rate=args.task_rate,
    )
    return ControllerNode(config, options, name=args.name, transport=node_transport(config, args), handle_signals=True)


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build)


if __name__ == "__main__":
    sys.exit(main())
