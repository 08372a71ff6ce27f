"""Rendering outside the physics loop: camera frames drawn from a `SceneSnapshot`.

A camera read in the physics process stops the physics for the whole render, and on a machine
without a GPU that render (Mesa's llvmpipe) costs more than the physics it interrupts. Here a
renderer keeps its own copy of the simulated scene, built from the same config and scene
description, and draws it from a snapshot of the state the physics reached:

- `SceneRenderer`: the renderer itself, in the calling process (the camera node runs one);
- `RenderWorkers`: renderers in worker processes (the cameras split over them), frames back
  over shared memory, so that physics steps on while a frame is drawn (`impact record`,
  `impact demo`);
- `InlineFrames`: the same interface over the robot's own cameras, for robots that have no
  snapshot (real hardware, the mock) or when workers are off.

A frame is stamped with the backend time of the snapshot it was drawn from, whoever drew it, and
the same snapshot gives the same pixels in every renderer of one engine (tested).
"""

from __future__ import annotations

import contextlib
import mmap
import os
import socket
import subprocess
import sys
import tempfile
import threading
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import replace
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from impact_hal.config import ImpactConfig, create_robot, load_backend
from impact_hal.errors import DeviceError, ImpactError, UnsupportedOperationError
from impact_hal.interfaces import Robot
from impact_hal.types import CameraFrame, CameraSpec, SceneSnapshot

__all__ = ["FrameSource", "InlineFrames", "RenderWorkers", "SceneRenderer", "frame_source", "renders_snapshots"]

START_TIMEOUT = 60.0  # s for a worker to import its engine, build the scene and open a GL context
RENDER_TIMEOUT = 30.0  # s for one frame set; far above any real render, it only catches a hung worker


def renders_snapshots(config: ImpactConfig) -> bool:
    """True when the configured backend can pose a scene from a snapshot (the simulators)."""
    cls = load_backend(config.backend.name)
    return cls._show_snapshot is not Robot._show_snapshot


class SceneRenderer:
    """Draws `cameras` (default: all the config's) of the configured simulated robot from
    snapshots; its robot is never stepped."""

    def __init__(self, config: ImpactConfig, cameras: Sequence[str] | None = None) -> None:
        if not renders_snapshots(config):
            raise UnsupportedOperationError(
                config.backend.name, "SceneRenderer", "only simulated robots can be rendered from a snapshot"
            )
        names = tuple(c.name for c in config.cameras) if cameras is None else tuple(cameras)
        unknown = sorted(set(names) - {c.name for c in config.cameras})
        if unknown:
            raise DeviceError(f"no camera {unknown} in the config; cameras: {[c.name for c in config.cameras]}")
        self.cameras = names
        self._robot = create_robot(config)
        self._robot.connect()
        try:  # the first render opens the GL context (100s of ms): here, not on the first frame asked for
            self.render(self._robot.scene_snapshot())
        except BaseException:
            self._robot.disconnect()
            raise

    def render(self, snapshot: SceneSnapshot) -> dict[str, CameraFrame]:
        """Pose the scene as `snapshot` says and read each camera; frames carry its stamp."""
        self._robot.show_snapshot(snapshot)
        out: dict[str, CameraFrame] = {}
        for name in self.cameras:
            frame = self._robot.cameras[name].read()
            out[name] = replace(frame, stamp=snapshot.stamp)
        return out

    def close(self) -> None:
        self._robot.disconnect()


class FrameSource(Protocol):
    """Camera frames of one robot, asked for at one instant and taken later: `submit` records
    what to draw now and returns a ticket, `collect(ticket)` returns its frames. Tickets are
    collected in the order they were submitted."""

    cameras: tuple[str, ...]

    def submit(self, robot: Robot) -> int: ...

    def collect(self, ticket: int) -> dict[str, CameraFrame]: ...

    def close(self) -> None: ...


class InlineFrames:
    """Reads the robot's cameras on `submit`, in the calling thread (no worker)."""

    def __init__(self, cameras: Sequence[str]) -> None:
        self.cameras = tuple(cameras)
        self._done: dict[int, dict[str, CameraFrame]] = {}
        self._next = 0

    def submit(self, robot: Robot) -> int:
        ticket = self._next
        self._next += 1
        self._done[ticket] = {c: robot.cameras[c].read() for c in self.cameras}
        return ticket

    def collect(self, ticket: int) -> dict[str, CameraFrame]:
        return self._done.pop(ticket)

    def close(self) -> None:
        self._done.clear()


def _serve(conn: Connection) -> None:
    """A worker's loop: receive the setup, build the renderer, then render each request into
    the shared frame slot it names."""
    try:
        config, cameras, paths = conn.recv()
        renderer = SceneRenderer(config, cameras)
        slots = [_map(p) for p in paths]
    except BaseException as exc:  # the parent shows it as the worker's start error
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready",))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the parent went away
                return
            if msg[0] == "stop":
                return
            _, ticket, slot, fields = msg
            try:
                frames = renderer.render(SceneSnapshot(*fields))
            except ImpactError as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
                continue
            offset, meta = 0, []
            for name in cameras:
                f = frames[name]
                n = f.rgb.nbytes
                slots[slot][offset : offset + n] = f.rgb.tobytes()
                meta.append((name, f.rgb.shape, f.intrinsics, f.extrinsics, f.stamp))
                offset += n
            conn.send(("ok", ticket, meta))
    finally:
        for m in slots:
            m.close()
        renderer.close()


def _map(path: str, size: int | None = None) -> mmap.mmap:
    """Map a frame slot file (creating it at `size` bytes when given)."""
    flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if size is not None else 0)
    fd = os.open(path, flags, 0o600)
    try:
        if size is not None:
            os.ftruncate(fd, size)
        return mmap.mmap(fd, 0)
    finally:
        os.close(fd)


def _slot_dir() -> str:
    """Where frame slots live: RAM-backed /dev/shm where there is one."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()


class _Worker:
    """One render process (``python -m impact_hal.backends.render``: a fresh interpreter, so no
    GL context, thread or main module is inherited), its pipe and its shared frame slots."""

    def __init__(self, config: ImpactConfig, cameras: tuple[CameraSpec, ...], slots: int) -> None:
        self.cameras = tuple(c.name for c in cameras)
        size = max(1, sum(c.height * c.width * 3 for c in cameras))
        base = os.path.join(_slot_dir(), f"impact-render-{os.getpid()}-{uuid.uuid4().hex[:12]}")
        self.paths = [f"{base}-{i}" for i in range(slots)]
        self.memory = [_map(p, size) for p in self.paths]
        parent, child = socket.socketpair()
        self.conn = Connection(parent.detach())
        fd = child.detach()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "impact_hal.backends.render", str(fd)],
                pass_fds=(fd,),
                stdin=subprocess.DEVNULL,
            )
        finally:
            os.close(fd)
        self.conn.send((config, self.cameras, self.paths))

    def receive(self, timeout: float, what: str) -> tuple[Any, ...]:
        if not self.conn.poll(timeout):
            state = "exited" if self.process.poll() is not None else f"gave nothing for {timeout:.0f} s"
            raise DeviceError(f"render worker for {list(self.cameras)} {state} while {what}")
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            raise DeviceError(f"render worker for {list(self.cameras)} exited while {what}") from None

    def unlink(self) -> None:
        """Remove the slot files (the mappings stay valid in both processes)."""
        for p in self.paths:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(p)

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.conn.send(("stop",))
        try:
            self.process.wait(5.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(2.0)
        self.conn.close()
        for m in self.memory:
            m.close()
        self.unlink()


class RenderWorkers:
    """`FrameSource` over worker processes: `workers` processes, the cameras dealt out over
    them in turn, `slots` frame sets in flight at most (submit beyond that waits for the oldest)."""

    def __init__(self, config: ImpactConfig, cameras: Sequence[str] | None = None, workers: int = 1, slots: int = 2):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"render workers: at least 1, got {workers!r}")
        specs = {c.name: c for c in config.cameras}
        names = tuple(specs) if cameras is None else tuple(cameras)
        unknown = sorted(set(names) - set(specs))
        if unknown:
            raise DeviceError(f"no camera {unknown} in the config; cameras: {list(specs)}")
        self.cameras = names
        self._slots = int(slots)
        groups = [names[i :: min(workers, max(1, len(names)))] for i in range(min(workers, max(1, len(names))))]
        self._workers: list[_Worker] = []
        self._pending: deque[tuple[int, int]] = deque()  # (ticket, slot), oldest first
        self._ready: dict[int, dict[str, CameraFrame]] = {}
        self._next = 0
        self._lock = threading.Lock()
        try:
            for group in groups:
                self._workers.append(_Worker(config, tuple(specs[n] for n in group), self._slots))
            for w in self._workers:
                msg = w.receive(START_TIMEOUT, "starting")
                if msg[0] != "ready":
                    raise DeviceError(f"render worker for {list(w.cameras)} could not start: {msg[1]}")
                w.unlink()  # both sides hold the mapping now; nothing is left behind on a crash
        except BaseException:
            self.close()
            raise

    def submit(self, robot: Robot) -> int:
        """Snapshot `robot` now and hand it to the workers; returns the ticket to collect."""
        snap = robot.scene_snapshot()
        fields = (snap.stamp, snap.seed, snap.joints, snap.bodies, snap.erased)
        with self._lock:
            while len(self._pending) >= self._slots:
                self._take_oldest()
            ticket, self._next = self._next, self._next + 1
            slot = ticket % self._slots
            for w in self._workers:
                w.conn.send(("render", ticket, slot, fields))
            self._pending.append((ticket, slot))
        return ticket

    def _take_oldest(self) -> None:
        ticket, slot = self._pending.popleft()
        frames: dict[str, CameraFrame] = {}
        errors = []
        for w in self._workers:
            msg = w.receive(RENDER_TIMEOUT, f"rendering frame {ticket}")
            if msg[0] == "error":
                errors.append(msg[1])
                continue
            _, got, meta = msg
            if got != ticket:  # pipes are FIFO; anything else is a bug here, never a late frame
                raise DeviceError(f"render worker answered frame {got} for frame {ticket}")
            offset = 0
            for name, shape, k, e, stamp in meta:
                n = int(np.prod(shape))
                rgb = np.frombuffer(w.memory[slot], np.uint8, n, offset).reshape(shape)
                frames[name] = CameraFrame(name, rgb, k, e, stamp)  # CameraFrame copies the pixels
                offset += n
        if errors:
            raise DeviceError(f"render worker failed on frame {ticket}: {'; '.join(errors)}")
        self._ready[ticket] = frames

    def collect(self, ticket: int) -> dict[str, CameraFrame]:
        """The frames of `ticket` (waits for the workers where they are still drawing)."""
        with self._lock:
            while ticket not in self._ready:
                if not self._pending or self._pending[0][0] > ticket:
                    raise KeyError(f"frame {ticket} was never submitted or was already collected")
                self._take_oldest()
            return self._ready.pop(ticket)

    def close(self) -> None:
        for w in self._workers:
            w.close()
        self._workers.clear()
        self._pending.clear()
        self._ready.clear()

    def __enter__(self) -> RenderWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def frame_source(robot: Robot, config: ImpactConfig, cameras: Sequence[str], workers: int) -> FrameSource:
    """Render workers where the backend renders from snapshots and `workers` > 0, else the
    robot's own cameras in the calling thread."""
    if workers > 0 and renders_snapshots(config):
        return RenderWorkers(config, cameras, workers)
    return InlineFrames(cameras)


if __name__ == "__main__":  # a render worker, started by `_Worker` with its end of the pipe
    _serve(Connection(int(sys.argv[1])))
