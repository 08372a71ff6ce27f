"""The policy node: a trained Imp-ACT checkpoint turned into ``impact/<robot>/target``.

``python -m impact_hal.nodes.policy --checkpoint DIR [--config CFG] [--rate 50] [--lockstep]``

`CFG` defaults to ``configs/mujoco_wipe_learned.toml`` (the wipe demo's config on the learned
law); ``configs/graph/deploy_policy.toml`` starts the node next to a controller on that config.

It subscribes to ``state`` (`RobotObservation`) and ``camera/*`` (`CameraFrame`, the newest
frame of each camera the checkpoint was trained on) and steps at `rate` Hz of *backend* time,
paced like the teleop node: a step on the first state at or after each due time, with that
state, so a lockstep controller's boundary state of each period triggers exactly one answer.
Each step builds the 18-D state with `impact_hal.dataset.features.state_vector`, calls
`ImpACTPolicy.select_target` (a model query per step, folded in by ACT temporal ensembling
when the checkpoint's config enables it) and publishes the `ImpedanceTarget`, stamped with the
state's stamp (the lockstep matching rule) and carrying the predicted ``k_st`` clamped to the
config's ``[controller] k_min, k_max``.

The controller must run the learned stiffness law to apply that ``k_st``: set

    [controller]
    stiffness = "learned"

in the controller's config (any other law ignores the target's ``k_st``; the node warns when
its own config names another law). Until every camera has delivered a frame the node sends
nothing, or with ``--lockstep`` (a lockstep controller needs an answer every period) it holds
the pose the robot was in at the episode's first step at ``k_min``.

Frames in lockstep: a state is answered only with frames rendered from it. Zenoh hands the
frames and the state to their subscribers in either order, so a step waits until each camera's
newest frame is *current* for the state (stamp t): stamped t (rendered at that tick), or older
but with no newer one due before t (its stamp plus the shortest interval seen between that
camera's frames is after t: a camera slower than the policy, or staggered over the period, as
the controller node's own camera schedule is). Until a camera has sent two frames its interval
is unknown and only a frame stamped t will do. The wait is bounded (``--frame-wait``, wall s,
0.5 by default): past it the node steps with the newest frames it has (or, a camera with none
yet, holds as above), counts it (``policy.frame_timeouts``) and logs it. A lockstep
controller waits for the answer meanwhile, so at its start (no frames before its first tick;
each camera's interval not yet known) a few steps pay the whole wait. Without ``--lockstep``
the node steps at once with the newest frames.

Episodes: an ``EpisodeEvent`` START on ``episode``, the node's start, and a state stamped
before the last step's (the backend was reset: a new episode on a restarted clock) reset what
is per episode: the policy (its ensembling history), the pacing (the next step is on the next
state), the last target and the pose held while waiting for frames. So one policy process
serves episode after episode.

Command: the node claims command of the robot (`CommandClaim` on ``command``, with its targets'
source) before its first target, keeps the claim alive on steps without a target and releases
it when it stops (docs/wire.md, "One commander"). On a hold edge seen on ``diagnostics`` it logs
one line with the reason and the resume rule: the controller resumes on a target within the
jump limits of the held pose, which a policy's next prediction usually is (the TCP rests near
the held pose); if its targets stay too far, reset the episode or move the robot back.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from impact_hal.dataset.features import state_vector
from impact_hal.errors import ConfigError, ImpactError
from impact_hal.nodes.common import HoldWatch, describe_hold, node_parser, node_transport, run_node
from impact_hal.transport import keys
from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    ControllerDiagnostics,
    EpisodeEvent,
    EpisodeKind,
    RobotObservation,
    Status,
)
from impact_hal.transport.node import Node
from impact_hal.types import CameraFrame, GripperState, ImpedanceTarget, Pose

if TYPE_CHECKING:
    from impact_hal.config import ImpactConfig
    from impact_hal.learning.policy import ImpACTPolicy
    from impact_hal.transport.session import TransportConfig

__all__ = ["PolicyNode", "build_parser", "main"]

log = logging.getLogger(__name__)

MIN_RATE, MAX_RATE = 1.0, 1000.0
FRAME_WAIT_S = 0.5  # wall s a lockstep step waits for its frames (module docstring)
STAMP_EPS = 1e-9  # s: a frame rendered at the state's tick carries the state's stamp
WAIT_POLL_S = 0.05  # s between checks of `stopping` while waiting
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "mujoco_wipe_learned.toml"


class PolicyNode(Node):
    """Runs an `ImpACTPolicy` on the robot's streams and publishes its targets (module docstring)."""

    def __init__(
        self,
        policy: ImpACTPolicy,
        robot: str = "panda",
        *,
        name: str = "policy",
        rate: float = 50.0,
        every_step: bool = False,
        frame_wait: float = FRAME_WAIT_S,
        transport: TransportConfig | None = None,
        handle_signals: bool = False,
    ) -> None:
        if not MIN_RATE <= rate <= MAX_RATE:
            raise ConfigError(f"rate must be in [{MIN_RATE}, {MAX_RATE}] Hz, got {rate}")
        if not frame_wait >= 0.0:
            raise ConfigError(f"frame wait must be >= 0 s, got {frame_wait}")
        super().__init__(name, robot, transport=transport, handle_signals=handle_signals)
        self.policy = policy
        self.cameras = tuple(policy.config.camera_names)
        self.step_period = 1.0 / rate
        self.every_step = every_step
        self.frame_wait = frame_wait
        self.steps = 0
        self.targets = 0
        self.standing = 0  # targets sent while waiting for camera frames (every_step)
        self.waiting = 0  # steps skipped while waiting for camera frames
        self.errors = 0
        self.frame_timeouts = 0  # lockstep steps taken without every camera's current frame
        self.resets = 0
        self.infer_max_s = 0.0
        self.last_target: ImpedanceTarget | None = None
        self._obs: RobotObservation | None = None
        # the state and the frames arrive on Zenoh threads; the loop waits on them under this
        self._cv = threading.Condition()
        self._frames: dict[str, CameraFrame] = {}
        self._interval: dict[str, float] = {}  # per camera: the shortest interval seen between frames
        self._next_due = -float("inf")
        self._last_step: float | None = None  # the stamp of this episode's last step
        self._hold_pose: Pose | None = None
        self._reset_pending = True
        self._claimed = False
        self.holds = HoldWatch()
        self.subscribe(keys.state(robot), RobotObservation, self._on_state)
        self.subscribe(keys.cameras_all(robot), CameraFrame, self._on_frame)
        self.subscribe(keys.episode(robot), EpisodeEvent, self._on_event)
        self.subscribe(keys.diagnostics(robot), ControllerDiagnostics, self.holds.on_diagnostics)
        self._target_pub = self.publisher(keys.target(robot), ImpedanceTarget)
        self._command_pub = self.publisher(keys.command(robot), CommandClaim, source=self._target_pub.source)

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_state(self, obs: RobotObservation) -> None:
        with self._cv:
            self._obs = obs
            self._cv.notify_all()

    def _on_frame(self, frame: CameraFrame) -> None:
        name = frame.name
        if name not in self.cameras:
            return
        with self._cv:
            prev = self._frames.get(name)
            if prev is not None and frame.stamp < prev.stamp - STAMP_EPS:  # a restarted clock
                self._interval.pop(name, None)
            elif prev is not None and frame.stamp > prev.stamp + STAMP_EPS:
                gap = frame.stamp - prev.stamp
                self._interval[name] = min(gap, self._interval.get(name, gap))
            self._frames[name] = frame
            self._cv.notify_all()

    def _on_event(self, event: EpisodeEvent) -> None:
        if event.kind == EpisodeKind.START:
            self._reset_pending = True  # done on the loop thread, before the next step

    # ------------------------------------------------------------------ loop

    def spin(self) -> None:
        last: RobotObservation | None = None
        while not self.stopping:
            with self._cv:
                obs = self._obs
                if obs is None or obs is last:
                    self._cv.wait(WAIT_POLL_S)
                    continue
            last = obs
            if self._last_step is not None and obs.stamp < self._last_step - STAMP_EPS:
                self._reset_pending = True  # the backend's clock went back: a new episode
            if self._reset_pending:
                self._reset()
            if obs.stamp + STAMP_EPS >= self._next_due:
                self._next_due = obs.stamp + self.step_period
                self._last_step = obs.stamp
                self._step(obs, self._frames_for(obs) if self.every_step else None)

    def _reset(self) -> None:
        """Forget the episode: the policy's history, the pacing, the last target, the held pose."""
        self._reset_pending = False
        self.policy.reset()
        self._next_due = -float("inf")
        self._last_step = None
        self.last_target = None
        self._hold_pose = None
        self.resets += 1

    def current(self, frame: CameraFrame | None, stamp: float) -> bool:
        """Whether `frame` is the one its camera has for a state stamped `stamp` (module
        docstring): rendered at that tick, or older with no newer frame due by then."""
        if frame is None or frame.stamp > stamp + STAMP_EPS:  # none, or a frame of a previous episode
            return False
        if frame.stamp >= stamp - STAMP_EPS:
            return True
        interval = self._interval.get(frame.name)
        return interval is not None and frame.stamp + interval > stamp + STAMP_EPS

    def _frames_for(self, obs: RobotObservation) -> dict[str, CameraFrame]:
        """Lockstep: the frames for `obs`, once every camera's is current or after `frame_wait`."""
        stamp = obs.stamp
        deadline = time.monotonic() + self.frame_wait
        with self._cv:
            while True:
                frames = dict(self._frames)
                stale = [c for c in self.cameras if not self.current(frames.get(c), stamp)]
                left = deadline - time.monotonic()
                if not stale or left <= 0.0 or self.stopping:
                    break
                self._cv.wait(min(left, WAIT_POLL_S))
        if stale and not self.stopping:
            self.frame_timeouts += 1
            if self.frame_timeouts in (1, 10, 100) or self.frame_timeouts % 1000 == 0:
                have = {c: round(frames[c].stamp, 6) for c in stale if c in frames}
                log.warning(
                    "%s: no current frame of t=%.6f s from %s within %.2f s (newest: %s): stepping with the newest "
                    "frames, holding while a camera has none (%d so far)",
                    self.name,
                    stamp,
                    stale,
                    self.frame_wait,
                    have or "none",
                    self.frame_timeouts,
                )
        return frames

    def _step(self, obs: RobotObservation, frames: dict[str, CameraFrame] | None = None) -> None:
        """One policy step on `obs` with `frames` (default: the newest of each camera)."""
        if self._reset_pending:
            self._reset()
        if self._hold_pose is None:
            self._hold_pose = obs.arm.tcp_pose
        edge = self.holds.take()
        if edge is not None:
            log.warning(
                "%s: %s. The policy's next target must be within that limit (TCP now at %s); if the hold "
                "lasts, reset the episode or bring the robot back",
                self.name,
                describe_hold(edge),
                np.round(obs.arm.tcp_pose.position, 3).tolist(),
            )
        if not self._claimed:
            self._claim(CommandKind.CLAIM, obs.stamp)
        self.steps += 1
        if frames is None:
            with self._cv:
                frames = dict(self._frames)
        missing = [c for c in self.cameras if c not in frames]
        if missing:
            self.waiting += 1
            if self.waiting in (1, 50) or self.waiting % 500 == 0:
                log.info("%s: waiting for camera frames from %s", self.name, missing)
            if self.every_step:
                self._put(ImpedanceTarget(self._hold_pose, obs.stamp, k_st=self.policy.k_min))
                self.standing += 1
            else:
                self._claim(CommandKind.CLAIM, obs.stamp)  # nothing to send: keep command
            return
        # decoded frames are read-only views of the message: torch warns on (and may not) share those
        images = {c: _writable(frames[c].rgb) for c in self.cameras}
        gripper = obs.gripper or GripperState(0.0, 0.0, 0.0, False, obs.stamp)
        t0 = time.perf_counter()
        try:
            target = self.policy.select_target(images, state_vector(obs.arm, gripper, obs.wrench), obs.stamp)
        except (ValueError, KeyError) as exc:  # a non-finite prediction or state: send nothing
            self.errors += 1
            if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                log.warning("%s: no target at t=%.3f s: %s (%d so far)", self.name, obs.stamp, exc, self.errors)
            self._claim(CommandKind.CLAIM, obs.stamp)
            return
        dt = time.perf_counter() - t0
        if dt > self.infer_max_s:
            self.infer_max_s = dt
        self.last_target = target
        self._put(target)
        self.targets += 1

    def _put(self, target: ImpedanceTarget) -> None:
        self._target_pub.put(target)

    def _claim(self, kind: CommandKind, stamp: float) -> None:
        self._command_pub.put(CommandClaim(kind, stamp, self.name))
        self._claimed = kind == CommandKind.CLAIM

    def on_stop(self) -> None:
        if self._claimed:
            self._claim(CommandKind.RELEASE, 0.0)

    # ------------------------------------------------------------------ health

    def health_status(self) -> tuple[Status, str]:
        status, detail = super().health_status()
        if status != Status.OK:
            return status, detail
        if self._obs is None:
            return status, "waiting for robot state"
        missing = [c for c in self.cameras if c not in self._frames]
        if missing:
            return status, f"waiting for camera frames: {', '.join(missing)}"
        return status, detail

    def counters(self) -> dict[str, int]:
        out = super().counters()
        out |= {
            "policy.steps": self.steps,
            "policy.targets": self.targets,
            "policy.standing": self.standing,
            "policy.waiting": self.waiting,
            "policy.errors": self.errors,
            "policy.frame_timeouts": self.frame_timeouts,
            "policy.resets": self.resets,
            "policy.infer_max_ms": round(self.infer_max_s * 1e3),
            "controller.holds": self.holds.holds,
        }
        return {k: v for k, v in out.items() if v}


def _writable(rgb: np.ndarray) -> np.ndarray:
    """`rgb`, copied when it is read-only (torch tensors cannot share a read-only buffer)."""
    return rgb if rgb.flags.writeable else rgb.copy()


# ---------------------------------------------------------------------------- command line


def intra_op_threads(requested: int, cores: int | None = None) -> int:
    """Threads for the model's CPU kernels: `requested` if > 0, else the cores this process may
    use but one, and at least one. Inference on every core starves the controller process
    beside it, and OpenMP's spinning threads collapse under contention (measured on 2 cores
    under load: `cpu_fast` 1013 ms per query with 2 threads, 39 ms with 1)."""
    if requested > 0:
        return requested
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            cores = os.cpu_count() or 1
    return max(1, cores - 1)


def build_parser() -> argparse.ArgumentParser:
    p = node_parser("policy", __doc__)
    p.set_defaults(config=str(DEFAULT_CONFIG))
    p.add_argument("--checkpoint", required=True, help="checkpoint directory (or a training run: its latest)")
    p.add_argument("--rate", type=float, default=50.0, help="policy rate, Hz of backend time (1 / lockstep period)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the controller runs lockstep: answer every step, with frames of its state (hold until the cameras speak)",
    )
    p.add_argument(
        "--frame-wait",
        type=float,
        default=FRAME_WAIT_S,
        help="lockstep: wall s a step waits for its state's frames, then steps with the newest",
    )
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch intra-op threads (0: the usable cores but one, left for the controller's 1 kHz loop)",
    )
    return p


def _build(args: argparse.Namespace, config: ImpactConfig) -> PolicyNode:
    ctrl = config.controller
    if ctrl.stiffness != "learned":
        log.warning(
            "%s: [controller] stiffness is %r in %s: the controller applies the policy's k_st only "
            'with stiffness = "learned"',
            args.name,
            ctrl.stiffness,
            args.config,
        )
    import torch

    from impact_hal.learning.policy import ImpACTPolicy

    torch.set_num_threads(intra_op_threads(args.threads))
    policy = ImpACTPolicy.load(args.checkpoint, device=args.device, k_min=ctrl.k_min, k_max=ctrl.k_max)
    log.info(
        "%s: %s on %s, cameras %s, k_st in [%.0f, %.0f] N/m, %.0f Hz%s",
        args.name,
        args.checkpoint,
        policy.device,
        list(policy.config.camera_names),
        policy.k_min,
        policy.k_max,
        args.rate,
        ", lockstep" if args.lockstep else "",
    )
    return PolicyNode(
        policy,
        config.robot,
        name=args.name,
        rate=args.rate,
        every_step=args.lockstep,
        frame_wait=args.frame_wait,
        transport=node_transport(config, args),
        handle_signals=True,
    )


def main(argv: list[str] | None = None) -> int:
    return run_node(build_parser(), argv, _build, bad_input=(ImpactError, FileNotFoundError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
