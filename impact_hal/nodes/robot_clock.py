"""Robot time away from the robot: a local clock mapped to the controller's from its state stream.

A process that does not own the arm (a camera node) sees the robot clock only in the stamps of
the ``state`` messages (`RobotObservation`, ~250 Hz). Each message gives one sample of the offset
``robot - local``: its stamp minus its local arrival time (``time.monotonic``). The state is
stamped when the controller read it, so the sample is low by the message's delay (the rest of
the tick, encoding, Zenoh, decoding), and a delay is never negative: the true offset is at least
every sample. `RobotClock` therefore takes the **maximum over a sliding window** (2 s by
default), which is the sample of the least delayed message in the window, rejecting the jitter
(a mean would carry the mean delay).

Error bound. With `d_min` the smallest delay in the window and `r` the rate at which the two
clocks drift apart, a time mapped now is off the robot clock by ``e`` in
``[-(d_min + |r| W), +|r| W]`` for the window length `W`: early by at most the smallest delay, late
by no more than the drift over the window. On one host `d_min` is tens of microseconds (tested:
`tests/test_nodes_camera_hardware.py`); across a network, the least one-way latency in 2 s;
``|r| W`` is below 0.2 ms for 100 ppm over 2 s. A stamp that goes back (a restarted controller or
fake, a new clock epoch) starts the window afresh (counted, `resets`).

`StateHistory` keeps the TCP poses of the last states, to find the one nearest an instant of
robot time (the pose of the arm when a frame was captured).
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from impact_hal.transport.messages import RobotObservation

__all__ = ["DEFAULT_WINDOW", "RobotClock", "StateHistory"]

DEFAULT_WINDOW = 2.0  # s of local time the offset's maximum is taken over


class RobotClock:
    """Local time -> robot time, from (robot stamp, local arrival) samples; thread-safe."""

    def __init__(self, window: float = DEFAULT_WINDOW, local: Callable[[], float] = time.monotonic) -> None:
        if not window > 0.0:
            raise ValueError(f"clock window: > 0 s, got {window}")
        self.window = float(window)
        self._local = local
        self._lock = threading.Lock()
        self._samples: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets decreasing
        self._offset: float | None = None
        self._last_stamp = -float("inf")
        self.synced_at: float | None = None  # local time of the first sample of this epoch
        self.samples = 0
        self.resets = 0
        self.last_arrival: float | None = None

    def observe(self, stamp: float, arrival: float | None = None) -> None:
        """One message stamped `stamp` (robot s) that arrived at local time `arrival` (default: now)."""
        t = self._local() if arrival is None else float(arrival)
        offset = float(stamp) - t
        with self._lock:
            if stamp < self._last_stamp:  # the robot clock went back: a new epoch
                self._samples.clear()
                self.resets += 1
                self.synced_at = None
            self._last_stamp = float(stamp)
            q = self._samples
            while q and q[-1][1] <= offset:  # never again the maximum: a newer sample is at least as high
                q.pop()
            q.append((t, offset))
            while q[0][0] < t - self.window:
                q.popleft()
            self._offset = q[0][1]
            self.samples += 1
            self.last_arrival = t
            if self.synced_at is None:
                self.synced_at = t

    @property
    def synced(self) -> bool:
        return self.synced_at is not None

    def offset(self) -> float | None:
        """robot - local (s), None before the first sample."""
        with self._lock:
            return self._offset if self.synced_at is not None else None

    def to_robot(self, local: float) -> float | None:
        """The robot time of local instant `local`, None before the first sample."""
        off = self.offset()
        return None if off is None else local + off

    def now(self) -> float | None:
        """Robot time now, None before the first sample."""
        return self.to_robot(self._local())

    def age(self) -> float:
        """Local s since the newest sample (inf before any)."""
        last = self.last_arrival
        return float("inf") if last is None else self._local() - last


class StateHistory:
    """The TCP poses (4x4, base frame) of the newest `size` states, by robot stamp; thread-safe."""

    def __init__(self, size: int = 128) -> None:
        self._stamps: deque[float] = deque(maxlen=size)
        self._poses: deque[np.ndarray] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, obs: RobotObservation) -> None:
        with self._lock:
            if self._stamps and obs.stamp < self._stamps[-1]:  # a new clock epoch: forget the old one
                self._stamps.clear()
                self._poses.clear()
            self._stamps.append(obs.stamp)
            self._poses.append(obs.arm.tcp_pose.matrix())

    def __len__(self) -> int:
        with self._lock:
            return len(self._stamps)

    def nearest(self, stamp: float | None) -> tuple[np.ndarray, float] | None:
        """The TCP pose whose state stamp is nearest `stamp` and that stamp; the newest for None;
        None while there is none."""
        with self._lock:
            if not self._stamps:
                return None
            if stamp is None:
                return self._poses[-1], self._stamps[-1]
            stamps = list(self._stamps)
            i = bisect.bisect_left(stamps, stamp)
            if i == len(stamps) or (i > 0 and stamp - stamps[i - 1] <= stamps[i] - stamp):
                i -= 1
            return self._poses[i], stamps[i]
