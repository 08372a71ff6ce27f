"""Transport benchmark: target-to-torque latency and state loss across two processes.

``impact bench transport [--seconds 60] [--rate 1000] [--target-rate 72] [--lockstep-seconds 30]``

Two processes on one machine, connected by the default loopback session:

- the *controller* (a child process) is the real controller node
  (`impact_hal.nodes.controller.ControllerNode`, i.e. `ControlLoop` + `build_controller`, the
  adaptive law) on the mock backend (no MuJoCo), with its `LoopTuning` (timer slack 1 us, GIL
  switch interval 200 us, GC between ticks; ``--no-tuning`` to compare; ``--rt-priority N``
  for SCHED_FIFO and ``--spin S``, off by default). It publishes a 7-DoF `RobotObservation`
  on ``state`` at `--rate` Hz (up to every tick);
- the *operator* (this process) publishes `ImpedanceTarget`s on a 5 cm circle around the first
  TCP pose it sees, and counts the states it receives.

Two phases, one child each:

1. **realtime** (`--seconds`, the headline numbers ``target_to_torque_*``): the 1 kHz
   wall-paced loop (`WallPacer`); the operator publishes at `--target-rate` Hz (72: every
   phase of the 1 ms tick). Also the state loss at `--rate` over that time.
2. **lockstep** (`--lockstep-seconds` of sim time, ``lockstep_*``; 0 skips it): the
   simulation's deterministic clock (`LockstepPacer`, `--period` 20 ms); the operator answers
   every boundary state at once with a target stamped like it, and the controller runs the
   period's first tick as soon as that target is decoded.

Latency clock: the header's ``sent_ns`` (sender's CLOCK_MONOTONIC when it encodes; system-wide
on Linux) against CLOCK_MONOTONIC in the controller right after the first control tick that
used that target returns (`ControllerNode.target_hooks`: the torque is written, the tick's
state publishing comes after): a one-way measurement, no echo. It includes the transport
(encode, Zenoh, decode in the subscriber), the wait for the tick that takes it, and that tick
from the pick on: the restamp, the controller's compute (safety checks of the new target,
Algorithm 1, J^T F + null space) and `arm.write` on the mock. Splits:

- ``transport_*``: sent -> decoded in the subscriber (the controller's Zenoh thread). It
  includes the wait for the GIL while the loop runs a tick; that wait mostly overlaps the wait
  for the next tick, as such a target would have missed that tick's pick anyway.
- ``tick_wait_*``: decoded -> torque written; ``pick_to_torque_*``, its tail end: the loop took
  the target -> torque written (restamp, compute, write).
- ``tick_wait_floor_p50_us`` / ``_p99_us``: what any fixed-rate loop adds in realtime, the
  wait from a target's arrival at a uniformly random phase to the next tick: half a period at
  p50, 0.99 of one at p99 (500 / 990 us at 1 kHz). So a realtime p99 below one period is
  impossible by construction: target_to_torque_p99 is about 990 us + transport +
  pick_to_torque. (``tick_wait_p99`` itself can be lower: decodes delayed by the GIL cluster
  right after ticks.) Lockstep has no such wait (floor 0): only the transport, the loop's
  wake-up and compute + write, since the period's first tick read and published its state
  before waiting.

State loss counts the states the realtime controller published that the operator never
received (and sequence gaps as a cross-check). The machine's 1-minute load average at the start
and end of each phase is in the result: other processes on the same cores set the tail.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # when run as a script (the controller child)
    sys.path.insert(0, str(REPO))

from impact_hal.transport import keys  # noqa: E402
from impact_hal.transport.codec import decode, encode  # noqa: E402
from impact_hal.transport.keys import QoS  # noqa: E402
from impact_hal.transport.messages import RobotObservation  # noqa: E402
from impact_hal.transport.node import Node  # noqa: E402
from impact_hal.transport.session import TransportConfig, free_port  # noqa: E402
from impact_hal.types import ArmState, GripperState, ImpedanceTarget, Pose, Twist, Wrench  # noqa: E402

ROBOT = "bench"
LOCKSTEP_START_TIMEOUT = 30.0  # wall s for the first lockstep target (the operator is already up)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="measured realtime duration (s)")
    parser.add_argument(
        "--rate", type=float, default=1000.0, help="state rate (Hz, <= 1000); the loop runs at the mock's 1 kHz"
    )
    parser.add_argument(
        "--target-rate",
        type=float,
        default=72.0,
        help="realtime target rate (Hz); 72 (13.9 ms) sweeps every phase of the 1 ms tick, 100 would phase-lock to it",
    )
    parser.add_argument(
        "--lockstep-seconds", type=float, default=30.0, help="measured lockstep duration (sim s; 0: skip the phase)"
    )
    parser.add_argument("--period", type=float, default=0.02, help="lockstep policy period (s)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds (realtime) / sim s (lockstep) not measured")
    parser.add_argument("--port", type=int, default=0, help="rendezvous port (0: a free one)")
    parser.add_argument("--state-congestion", choices=("drop", "block"), default="drop")
    parser.add_argument("--no-express", action="store_true", help="let zenoh batch state and targets")
    parser.add_argument(
        "--switch-interval",
        type=float,
        default=None,
        help="sys.setswitchinterval in the operator (s); the controller's LoopTuning sets its own",
    )
    parser.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority of the controller loop")
    parser.add_argument("--no-tuning", action="store_true", help="run the controller loop without LoopTuning")
    parser.add_argument("--spin", type=float, default=None, help="realtime pacer's spin before each deadline (s)")
    parser.add_argument("--role", choices=("operator", "controller"), default="operator", help=argparse.SUPPRESS)
    parser.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime", help=argparse.SUPPRESS)
    parser.add_argument("--result-file", default="", help=argparse.SUPPRESS)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _qos(channel: str, args: argparse.Namespace) -> QoS:
    base = keys.CHANNELS[channel].qos
    congestion = args.state_congestion if channel == "state" else base.congestion
    return QoS(congestion, base.priority, express=base.express and not args.no_express)


def _arm(stamp: float) -> ArmState:
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    return ArmState(q, np.zeros(7), np.zeros(7), Pose([0.307, 0.0, 0.487], [1.0, 0.0, 0.0, 0.0]), Twist(), stamp)


# ---------------------------------------------------------------- controller (child process)


def _controller(args: argparse.Namespace) -> dict[str, Any]:
    from impact_hal.config import ImpactConfig
    from impact_hal.nodes.common import Arrival
    from impact_hal.nodes.controller import ControllerNode, ControllerOptions

    config = dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=())  # the mock backend, no cameras
    options = ControllerOptions(
        clock=args.clock,
        state_rate=args.rate,
        camera_fps=0.0,
        sim_seconds=args.warmup + args.seconds,
        period=args.period,
        start_timeout=LOCKSTEP_START_TIMEOUT,
        tuning=not args.no_tuning,
        rt_priority=args.rt_priority,
        **({} if args.spin is None else {"spin": args.spin}),
    )
    node = ControllerNode(
        config,
        options,
        name=f"bench_controller_{args.clock}",
        transport=TransportConfig(port=args.port),
        qos={"state": _qos("state", args)},
    )
    latency: list[float] = []
    transport: list[float] = []
    wait: list[float] = []
    pick: list[float] = []
    dt = node.dt

    def on_applied(arrival: Arrival) -> None:
        done_ns = time.monotonic_ns()
        if node.loop.ticks * dt < args.warmup:
            return
        sent, decoded = arrival.header.sent_ns, arrival.mono * 1e9
        latency.append((done_ns - sent) * 1e-3)
        transport.append((decoded - sent) * 1e-3)
        wait.append((done_ns - decoded) * 1e-3)
        pick.append((done_ns - node.picked_at * 1e9) * 1e-3)

    node.target_hooks.append(on_applied)
    deadline_end = time.monotonic() + 20.0
    while not node.state_matched() and time.monotonic() < deadline_end:
        time.sleep(0.01)
    load_start = os.getloadavg()[0]
    t0 = time.monotonic()
    node.on_start()
    node.spin()
    wall = time.monotonic() - t0
    load_end = os.getloadavg()[0]
    time.sleep(0.5)  # let the last states drain before closing
    counters = node.counters()
    timer = node.loop.timer
    result = {
        "published": counters.get("state.tx", 0),
        "control_period_us": dt * 1e6,
        "latency_us": latency,
        "transport_us": transport,
        "tick_wait_us": wait,
        "pick_to_torque_us": pick,
        "loadavg_1min_start_end": [round(load_start, 2), round(load_end, 2)],
        "controller": (
            f"ControlLoop + build_controller ({config.controller.stiffness}) on the mock backend, "
            f"{'LoopTuning' if options.tuning else 'no tuning'}, SCHED_FIFO {options.rt_priority or 'off'}"
        ),
        "controller_compute_p50_us": timer.p50_us,
        "controller_compute_p99_us": timer.p99_us,
        "loop_rate_hz": node.loop.ticks / max(1e-9, wall),
        "sim_per_wall": node.loop.ticks * dt / max(1e-9, wall),
        "overruns": node.overruns,
        "lockstep_timeouts": node.lockstep_timeouts,
        "targets_seen": counters.get("target.ok", 0),
        "targets_rejected": counters.get("control.targets_rejected", 0),
        "hold_events": counters.get("control.hold_events", 0),
    }
    node.on_stop()
    node.close()
    return result


# ---------------------------------------------------------------- operator (this process)


def _codec_timings() -> dict[str, float]:
    """Encode / decode cost of a 7-DoF ArmState and of the state message (min of 5 repeats, us)."""
    arm = _arm(1.0)
    obs = RobotObservation(arm, Wrench([1.0, 2.0, 3.0], stamp=1.0), GripperState(0.04, 0.0, 1.0, True, 1.0))
    target = ImpedanceTarget(Pose([0.307, 0.0, 0.487], [1.0, 0.0, 0.0, 0.0]), 1.0, k_st=600.0)
    out = {}
    for name, msg in (("arm_state", arm), ("robot_observation", obs), ("impedance_target", target)):
        data = encode(msg)
        out[f"{name}_encode_us"] = min(timeit.repeat(lambda m=msg: encode(m), number=2000, repeat=5)) / 2000 * 1e6
        out[f"{name}_decode_us"] = min(timeit.repeat(lambda d=data: decode(d), number=2000, repeat=5)) / 2000 * 1e6
    return {k: round(v, 2) for k, v in out.items()}


class _Operator:
    """This process's side: counts states; realtime: a timer publishes targets; lockstep: each
    boundary state is answered at once (on the subscriber's thread) with a target stamped like it."""

    def __init__(self, node: Node, args: argparse.Namespace) -> None:
        self.args = args
        self.received = 0
        self.first: Pose | None = None
        self.first_state = threading.Event()
        self.lockstep = False
        self._t0: float | None = None  # lockstep: the first boundary's stamp
        self._answered = -1
        self._pub = node.publisher(keys.target(ROBOT), ImpedanceTarget, qos=_qos("target", args))
        node.subscribe(keys.state(ROBOT), RobotObservation, self._on_state)

    def start(self, lockstep: bool) -> None:
        self.received = 0
        self.first = None
        self.first_state.clear()
        self.lockstep = lockstep
        self._t0 = None
        self._answered = -1

    def target(self, t: float, stamp: float) -> ImpedanceTarget:
        home = self.first
        assert home is not None
        cx, cy, cz = home.position.tolist()
        phase = 2.0 * math.pi * 0.5 * t  # 0.5 Hz circle of 5 cm radius through the start pose
        pos = [cx + 0.05 * (math.cos(phase) - 1.0), cy + 0.05 * math.sin(phase), cz]
        return ImpedanceTarget(Pose(pos, home.quaternion), stamp, k_st=600.0)

    def put(self, target: ImpedanceTarget) -> None:
        self._pub.put(target)

    def _on_state(self, msg: RobotObservation) -> None:
        self.received += 1
        if self.first is None:
            self.first = msg.arm.tcp_pose
            self.first_state.set()
        if not self.lockstep:
            return
        stamp = msg.stamp
        if self._t0 is None:
            self._t0 = stamp  # the controller's first lockstep message is the first boundary state
        x = (stamp - self._t0) / self.args.period
        k = round(x)
        if abs(x - k) * self.args.period < 0.25e-3 and k > self._answered:  # a boundary, not yet answered
            self._answered = k
            self.put(self.target(stamp - self._t0, stamp))


def _phase(op: _Operator, args: argparse.Namespace, port: int, clock: str, seconds: float) -> dict[str, Any]:
    """Run one controller child in `clock` for `seconds` (measured); its result."""
    op.start(lockstep=clock == "lockstep")
    result_file = Path(tempfile.mkdtemp(prefix="impact_bench_")) / "controller.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--role", "controller", "--port", str(port)]
    cmd += ["--clock", clock, "--result-file", str(result_file), "--period", str(args.period)]
    cmd += ["--seconds", str(seconds), "--rate", str(args.rate), "--warmup", str(args.warmup)]
    cmd += ["--state-congestion", args.state_congestion] + (["--no-express"] if args.no_express else [])
    cmd += ["--rt-priority", str(args.rt_priority)] + (["--no-tuning"] if args.no_tuning else [])
    cmd += [] if args.spin is None else ["--spin", str(args.spin)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    child = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)  # its summary line would corrupt our JSON
    sim = args.warmup + seconds
    hard_deadline = time.monotonic() + (sim if clock == "realtime" else LOCKSTEP_START_TIMEOUT + 2.0 * sim) + 60.0
    try:
        if not op.first_state.wait(30.0):
            raise RuntimeError(f"the {clock} controller process published no state within 30 s")
        period = 1.0 / args.target_rate
        next_t = time.monotonic()
        i = 0
        while child.poll() is None:
            if time.monotonic() > hard_deadline:
                raise RuntimeError(f"the {clock} controller process did not finish in time")
            if op.lockstep:  # the subscriber answers the boundary states
                time.sleep(0.05)
                continue
            op.put(op.target(i * period, i * period))
            i += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        if child.returncode != 0:
            raise RuntimeError(f"{clock} controller process failed with exit code {child.returncode}")
        ctrl: dict[str, Any] = json.loads(result_file.read_text())
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        shutil.rmtree(result_file.parent, ignore_errors=True)
    return ctrl


def _latency(ctrl: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    lat, tr, wt, pk = (ctrl.pop(k) for k in ("latency_us", "transport_us", "tick_wait_us", "pick_to_torque_us"))
    out = {
        "targets_measured": len(lat),
        "target_to_torque_p50_us": _pct(lat, 50),
        "target_to_torque_p99_us": _pct(lat, 99),
        "target_to_torque_max_us": max(lat) if lat else math.nan,
        "transport_p50_us": _pct(tr, 50),
        "transport_p99_us": _pct(tr, 99),
        "tick_wait_p50_us": _pct(wt, 50),
        "tick_wait_p99_us": _pct(wt, 99),
        "pick_to_torque_p50_us": _pct(pk, 50),
        "pick_to_torque_p99_us": _pct(pk, 99),
    }
    return {prefix + k: round(v, 1) if isinstance(v, float) else v for k, v in out.items()}


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    if args.role == "controller":
        return _controller(args)
    port = args.port or free_port()
    node = Node("bench_operator", ROBOT, transport=TransportConfig(port=port), health_period=None)
    op = _Operator(node, args)
    try:
        ctrl = _phase(op, args, port, "realtime", args.seconds)
        time.sleep(0.2)
        received = op.received
        stats = node.stats(keys.state(ROBOT))
        lost, malformed = stats.lost, stats.dropped_total
        lockstep = _phase(op, args, port, "lockstep", args.lockstep_seconds) if args.lockstep_seconds > 0 else None
    finally:
        node.close()
    published = ctrl.pop("published")
    period_us = ctrl.pop("control_period_us")
    result: dict[str, Any] = {
        "seconds": args.seconds,
        "rate_hz": args.rate,
        "target_rate_hz": args.target_rate,
        "clock": "one-way, CLOCK_MONOTONIC (header sent_ns vs controller)",
        "latency_includes": (
            "transport (encode, zenoh, decode) + wait for the tick that takes the target + that tick from the pick "
            "(restamp, CartesianImpedanceController.compute, arm.write on the mock)"
        ),
        "state_qos": f"reliable, congestion {args.state_congestion}, express {_qos('state', args).express}",
        "target_qos": f"reliable, congestion drop, express {_qos('target', args).express}",
        "loadavg_1min_start_end": ctrl.pop("loadavg_1min_start_end"),
    }
    result |= _latency(ctrl)
    result |= {
        "tick_wait_floor_p50_us": round(0.5 * period_us, 1),
        "tick_wait_floor_p99_us": round(0.99 * period_us, 1),
        "state_published": published,
        "state_received": received,
        "state_loss": (published - received) / published if published else math.nan,
        "state_seq_gaps": lost,
        "state_dropped_malformed": malformed,
    }
    result |= {k: round(v, 2) if isinstance(v, float) else v for k, v in ctrl.items() if k != "lockstep_timeouts"}
    if lockstep is not None:
        lockstep.pop("published")
        lockstep.pop("control_period_us")
        result |= {
            "lockstep_seconds": args.lockstep_seconds,
            "lockstep_period_s": args.period,
            "lockstep_loadavg_1min_start_end": lockstep.pop("loadavg_1min_start_end"),
        }
        result |= _latency(lockstep, "lockstep_")
        result |= {
            "lockstep_tick_wait_floor_us": 0.0,
            "lockstep_timeouts": lockstep["lockstep_timeouts"],
            "lockstep_sim_per_wall": round(lockstep["sim_per_wall"], 2),
            "lockstep_targets_seen": lockstep["targets_seen"],
            "lockstep_hold_events": lockstep["hold_events"],
        }
    result |= _codec_timings()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    result = json.dumps(run(args))
    if args.result_file:  # the controller child: a file, as its latency lists outgrow a pipe buffer
        Path(args.result_file).write_text(result)
    else:
        print(result, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
