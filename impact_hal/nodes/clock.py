"""How the controller node paces its 1 kHz loop: the two clocks of DESIGN.md.

- `WallPacer` (``realtime`` on a simulator): one tick per wall-clock period, sleeping to each
  tick's deadline (optionally only to `spin` before it, then yielding until it); a tick that
  runs late (a camera render) is caught up by running the next ticks back to back, and a lag
  beyond `MAX_LAG` is dropped (counted as an overrun). With the loop thread's timer slack at
  1 us (`LoopTuning`) a sleep overshoots by ~10-25 us; yielding the last 100 us instead cut
  that to ~5 us but made target-to-torque worse (p50 +30-80 us): a target callback that
  arrives during the yield loop keeps losing the GIL to it and misses the tick. So `SPIN` is 0.
- `SelfPacedPacer` (``realtime`` on hardware): no sleeping; the backend's blocking `read`
  (libfranka's readOnce) paces the loop.

  In both realtime pacers the tick itself takes the newest target, between the state read and
  the compute (so a target that arrives while the loop sleeps, or while `read` blocks on the
  robot's next packet, is used by the very next torque).
- `LockstepPacer` (``lockstep``, simulation only): the simulation advances by one policy period
  (`period`, e.g. 20 ms = 20 ticks) only after the target for that period has arrived, so the
  result never depends on CPU speed. The protocol, per period k starting at sim time t_k:

  1. the controller publishes the state stamped t_k (the *boundary state*: the very state the
     period's first tick has just read; re-sent every 50 ms while it waits, in case one is
     lost);
  2. the operator answers with a target stamped with the stamp of the state it was computed
     from; the *matching rule*: the first new target with ``stamp >= t_k - dt/2`` belongs to
     period k (older ones are ignored);
  3. the controller applies it (restamped t_k, its arrival in sim time) and runs the period's
     ticks back to back, then goes to period k+1. The wait is event driven and sits inside
     the period's first tick, between its `read` and its compute: the subscriber wakes it, and
     the target's torque follows at once (compute + write).

  If no matching target comes within `timeout` wall seconds (`start_timeout` for the first
  one; 0 = wait forever), the pacer stops waiting: it runs whole periods paced by the wall
  clock with the last target, so the controller's watchdog holds at ``k_min`` once that target
  is older than the target timeout (sim time), and the fault is published. Any new target
  then re-synchronises (and lockstep resumes); results are deterministic only for runs
  without such a timeout (counted as ``lockstep.timeouts``).

The pacers drive a `Stepper` (the controller node) through a narrow interface.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from impact_hal.errors import ConfigError
from impact_hal.nodes.common import Arrival, TargetInbox

if TYPE_CHECKING:
    from impact_hal.types import ArmState

__all__ = [
    "MAX_LAG",
    "SPIN",
    "Boundary",
    "LockstepPacer",
    "Pacer",
    "SelfPacedPacer",
    "Stepper",
    "WallPacer",
    "make_pacer",
]

log = logging.getLogger(__name__)

MAX_LAG = 0.1  # s behind the wall clock before the realtime pacer gives up catching up
REPUBLISH = 0.05  # s between re-sends of the boundary state while waiting for a target
SPIN = 0.0  # s before a realtime deadline at which the pacer stops sleeping and yields (module docstring)


# Lockstep: called by a period's first tick with the state it read, before the compute; returns
# the target to track from this tick on and its stamp, or None to keep the current one.
Boundary = Callable[["ArmState"], "tuple[Arrival, float] | None"]


class _StoppedError(Exception):
    """Raised by a boundary when the node stops while waiting: the tick ends before its compute."""


class Stepper(Protocol):
    """What a pacer needs from the controller node."""

    dt: float
    inbox: TargetInbox
    overruns: int
    lockstep_timeouts: int
    boundary_every: int  # ticks per lockstep period (0: no boundaries)

    @property
    def stopping(self) -> bool: ...

    @property
    def applied(self) -> int: ...

    def now(self) -> float: ...

    def tick(self, boundary: Boundary | None = None) -> None:
        """One control tick; realtime: with the newest target; `boundary`: see `Boundary`."""

    def publish_boundary(self, state: ArmState) -> None:
        """Publish `state` as the boundary state of the period starting now."""


class Pacer(Protocol):
    def run(self, ctl: Stepper) -> None: ...


class SelfPacedPacer:
    """Hardware: the backend's blocking read paces the loop; the pacer never sleeps."""

    def run(self, ctl: Stepper) -> None:
        while not ctl.stopping:
            ctl.tick()


class WallPacer:
    """Simulation in realtime: sleep to each tick's wall-clock deadline (the last `spin`
    seconds, if any, yielding in a loop instead: see the module docstring)."""

    def __init__(self, spin: float = SPIN) -> None:
        if not (math.isfinite(spin) and spin >= 0.0):
            raise ConfigError(f"spin must be >= 0 s, got {spin}")
        self.spin = spin

    def run(self, ctl: Stepper) -> None:
        dt = ctl.dt
        deadline = time.monotonic()
        while not ctl.stopping:
            ctl.tick()
            deadline = _sleep_until(deadline + dt, ctl, self.spin)


def _sleep_until(deadline: float, ctl: Stepper, spin: float = 0.0) -> float:
    """Sleep to `deadline`; returns the next base deadline (reset if more than MAX_LAG late).

    The last `spin` seconds are spent in ``time.sleep(0)``: it does not overshoot and releases
    the GIL on every call, but a waiting thread mostly fails to take it in that instant."""
    now = time.monotonic()
    delay = deadline - now
    if delay > 0.0:
        if delay > spin:
            time.sleep(delay - spin)
        monotonic, sleep = time.monotonic, time.sleep
        while monotonic() < deadline:
            sleep(0.0)
    elif delay < -MAX_LAG:
        ctl.overruns += 1
        return now
    return deadline


class LockstepPacer:
    """Simulation advanced period by period, each after its target arrived (module docstring)."""

    def __init__(self, period: float, timeout: float, start_timeout: float = 0.0) -> None:
        if not (math.isfinite(period) and period > 0.0):
            raise ConfigError(f"lockstep period must be > 0 s, got {period}")
        if timeout < 0.0 or start_timeout < 0.0:
            raise ConfigError("lockstep timeouts must be >= 0 (0 = wait forever)")
        self.period = period
        self.timeout = timeout
        self.start_timeout = start_timeout

    def run(self, ctl: Stepper) -> None:
        n = round(self.period / ctl.dt)
        if n < 1 or abs(n * ctl.dt - self.period) > 1e-9:
            raise ConfigError(f"lockstep period {self.period} s is not a whole number of {ctl.dt} s ticks")
        ctl.boundary_every = n
        eps = 0.5 * ctl.dt
        synced, first = True, True
        while not ctl.stopping:
            t_k = ctl.now()
            timeout = (self.start_timeout if first else self.timeout) if synced else -1.0
            min_stamp = t_k - eps if synced else -math.inf
            boundary = _Period(ctl, t_k, min_stamp, timeout)
            try:
                ctl.tick(boundary)  # the period's first tick: read, boundary (publish, wait), compute, write
            except _StoppedError:
                return
            arrival = boundary.arrival
            if arrival is not None:
                if not synced:
                    log.info("lockstep: target at t=%.3f s, synchronised again", t_k)
                synced, first = True, False
            elif synced:
                ctl.lockstep_timeouts += 1
                synced = False
                log.warning(
                    "lockstep: no target for the period starting at t=%.3f s within %.2f s: running on the "
                    "wall clock, holding once the last target is stale (is the operator running at 1/%.3f s?)",
                    t_k,
                    timeout,
                    self.period,
                )
            deadline = time.monotonic()
            for _ in range(n - 1):
                if not synced:
                    deadline = _sleep_until(deadline + ctl.dt, ctl)
                if ctl.stopping:
                    return
                ctl.tick()
            if not synced:
                _sleep_until(deadline + ctl.dt, ctl)


class _Period:
    """The `Boundary` of one lockstep period starting at `t_k`: publish the state the first tick
    read, then wait for the first new target stamped at or after `min_stamp` within `timeout`
    wall s (0: forever; < 0: do not wait), re-sending the state every REPUBLISH s. `arrival`:
    what came (None: nothing in time). Raises `_StoppedError` if the node stops meanwhile."""

    def __init__(self, ctl: Stepper, t_k: float, min_stamp: float, timeout: float) -> None:
        self.ctl = ctl
        self.t_k = t_k
        self.min_stamp = min_stamp
        self.timeout = timeout
        self.arrival: Arrival | None = None

    def __call__(self, state: ArmState) -> tuple[Arrival, float] | None:
        self.ctl.publish_boundary(state)
        self.arrival = self._wait(state)
        return None if self.arrival is None else (self.arrival, self.t_k)

    def _wait(self, state: ArmState) -> Arrival | None:
        ctl, min_stamp, timeout = self.ctl, self.min_stamp, self.timeout
        inbox = ctl.inbox
        start = time.monotonic()
        deadline = math.inf if timeout == 0.0 else start + max(timeout, 0.0)
        last_sent = start
        while not ctl.stopping:
            inbox.event.clear()  # clear before looking: a target set after this wakes the wait below
            a = inbox.latest
            if a is not None and a.n != ctl.applied and a.target.stamp >= min_stamp:
                return a
            now = time.monotonic()
            if now >= deadline:
                return None
            if now - last_sent >= REPUBLISH:
                ctl.publish_boundary(state)
                last_sent = now
            inbox.event.wait(min(REPUBLISH, deadline - now))
        raise _StoppedError


def make_pacer(
    clock: str, simulated: bool, period: float, timeout: float, start_timeout: float, spin: float = SPIN
) -> Pacer:
    """The pacer of a clock mode (``realtime`` | ``lockstep``) for a simulated or real robot."""
    factories = {
        "realtime": lambda: WallPacer(spin) if simulated else SelfPacedPacer(),
        "lockstep": lambda: _lockstep(simulated, period, timeout, start_timeout),
    }
    try:
        return factories[clock]()  # type: ignore[no-any-return]
    except KeyError:
        raise ConfigError(f"unknown clock {clock!r}; choose one of {sorted(factories)}") from None


def _lockstep(simulated: bool, period: float, timeout: float, start_timeout: float) -> LockstepPacer:
    if not simulated:
        raise ConfigError("--clock lockstep needs a simulated backend (hardware runs on its own clock): use realtime")
    return LockstepPacer(period, timeout, start_timeout)
