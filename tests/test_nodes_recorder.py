"""The recorder node on loopback: messages from a test publisher become an episode that loads."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_nodes_util import wait_for

from impact_hal.model import PANDA_HOME, default_model
from impact_hal.transport.messages import ControllerDiagnostics, EpisodeEvent, EpisodeKind, RobotObservation
from impact_hal.types import ArmState, CameraFrame, GripperCommand, GripperState, ImpedanceTarget, Twist, Wrench

H, W = 24, 32
ROBOT = "recbot"


def _obs(t: float) -> RobotObservation:
    z = np.zeros(7)
    tcp = default_model().fk(PANDA_HOME)
    return RobotObservation(
        ArmState(PANDA_HOME, z, z, tcp, Twist(), t), Wrench(stamp=t), GripperState(0.05, 0, 1.5, True, t)
    )


def _diag(t: float, k: float) -> ControllerDiagnostics:
    return ControllerDiagnostics(t, k, np.eye(6) * k, np.zeros(6), np.zeros(6), 0.01)


def _frame(name: str, t: float, v: int) -> CameraFrame:
    return CameraFrame(name, np.full((H, W, 3), v, np.uint8), np.eye(3), np.eye(4), t)


class _Source:
    """Publishes a recorder's inputs: a 5 ms state stream, 50 Hz diagnostics and targets, 20 fps cameras."""

    def __init__(self, src: Any) -> None:
        from impact_hal.transport import keys

        self.state = src.publisher(keys.state(ROBOT), RobotObservation)
        self.diag = src.publisher(keys.diagnostics(ROBOT), ControllerDiagnostics)
        self.target = src.publisher(keys.target(ROBOT), ImpedanceTarget)
        self.wrist = src.publisher(keys.camera(ROBOT, "wrist"), CameraFrame)
        self.back = src.publisher(keys.camera(ROBOT, "back"), CameraFrame)
        self.episode = src.publisher(keys.episode(ROBOT), EpisodeEvent)
        for pub in (self.state, self.diag, self.target, self.wrist, self.back, self.episode):
            assert wait_for(pub.matched, 20.0)

    def __call__(
        self, ep: int, end: EpisodeKind | None, t0: float, clutch: dict[int, EpisodeKind] | None = None
    ) -> None:
        """One episode; `clutch` maps a state index to the PAUSE / RESUME the teleop node sends
        there (before that step's target, stamped with its state)."""
        tcp = default_model().fk(PANDA_HOME)
        self.episode.put(EpisodeEvent(EpisodeKind.START, ep, t0, "wipe"))
        time.sleep(0.05)
        for i in range(200):  # 1 s of a 5 ms state stream -> 50 frames (sample-and-hold)
            t = t0 + 0.005 * i
            if clutch and i in clutch:
                self.episode.put(EpisodeEvent(clutch[i], ep, t, "wipe"))
            if i % 4 == 0:
                self.diag.put(_diag(t, 200.0 + i))
                self.target.put(ImpedanceTarget(tcp, gripper=GripperCommand(0.03), stamp=t))
            if i % 10 == 0:  # 20 fps cameras: held between frames
                self.wrist.put(_frame("wrist", t, i))
                self.back.put(_frame("back", t, 255 - i))
            time.sleep(0.001)
            self.state.put(_obs(t))
            time.sleep(0.001)
        time.sleep(0.05)
        if end is not None:
            self.episode.put(EpisodeEvent(end, ep, t0 + 1.0, "wipe"))


def test_recorder_node_writes_episodes_that_load(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.dataset import LeRobotDatasetReader
    from impact_hal.dataset.features import ACTION, ACTION_NAMES
    from impact_hal.nodes.recorder import RecorderNode
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    out = tmp_path / "ds"
    cams = (("wrist", H, W), ("back", H, W))
    rec = RecorderNode(out, ROBOT, cameras=cams, fps=50, task="wipe", transport=transport)
    src = Node("src", ROBOT, transport=transport, health_period=None)
    try:
        run = _Source(src)
        run(0, EpisodeKind.RETAIN, 10.0)
        run(1, EpisodeKind.DISCARD, 20.0)
        # the node's tick (run() calls it every 0.1 s) ends an episode whose end no state reached
        assert wait_for(lambda: rec.tick() or (rec.counts["saved"] == 1 and rec.counts["discarded"] == 1), 20.0)
        rec.flush()
        assert rec.counts["dropped"] == 0 and rec.counts["failed"] == 0
        assert rec.counters()["recorder.episodes"] == 1  # where a restarted teleop node continues
    finally:
        src.close()
        rec.on_stop()
        rec.close()
    with LeRobotDatasetReader(out) as ds:
        assert ds.num_episodes == 1
        rows = ds.episode(0)
        n = len(rows["timestamp"])
        assert n == 50  # from the START's stamp, every 20 ms, each stream paired by stamp
        assert np.allclose(np.diff(rows["timestamp"]), 0.02, atol=1e-4)
        act = rows[ACTION]
        assert act.shape == (n, 11) and np.allclose(act[:, ACTION_NAMES.index("gripper_command")], 0.03)
        k = act[:, ACTION_NAMES.index("k_st")]
        assert np.all(np.diff(k) >= 0) and k.min() >= 200.0 and k.max() <= 400.0
        img = ds.video_frame(0, "observation.images.wrist", n - 1)
        assert img.shape == (H, W, 3)


def test_recorder_process_finalizes_on_sigterm(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.dataset import LeRobotDatasetReader
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    out, port = tmp_path / "ds", free_port()
    cfg = tmp_path / "rec.toml"
    cfg.write_text(
        f'robot = "{ROBOT}"\n[backend]\nname = "mock"\n'
        f"[cameras.wrist]\nheight = {H}\nwidth = {W}\n[cameras.back]\nheight = {H}\nwidth = {W}\n"
    )
    cmd = [sys.executable, "-m", "impact_hal.nodes.recorder", "--config", str(cfg), "--out", str(out)]
    proc = subprocess.Popen([*cmd, "--zenoh-port", str(port)], stderr=subprocess.PIPE, text=True)
    src = Node("src", ROBOT, transport=TransportConfig(port=port), health_period=None)
    try:
        run = _Source(src)
        run(0, EpisodeKind.RETAIN, 5.0)
        run(1, None, 7.0)  # still recording when SIGTERM arrives: dropped
        proc.terminate()
        _, err = proc.communicate(timeout=30.0)
    finally:
        src.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    with LeRobotDatasetReader(out) as ds:
        assert ds.num_episodes == 1 and 45 <= ds.num_frames <= 50


def test_recorder_node_cuts_clutch_pauses_as_impact_record(tmp_path: Path) -> None:
    """PAUSE at 0.3 s and RESUME at 0.6 s of the episode: the 15 frames whose target was made
    while the clutch was released are cut, and the time line closes over the gap (every step
    1 / fps, as `EpisodeRecorder` writes it)."""
    pytest.importorskip("zenoh")
    from impact_hal.dataset import LeRobotDatasetReader
    from impact_hal.nodes.recorder import RecorderNode
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    out = tmp_path / "ds"
    cams = (("wrist", H, W), ("back", H, W))
    rec = RecorderNode(out, ROBOT, cameras=cams, fps=50, task="wipe", transport=transport)
    src = Node("src", ROBOT, transport=transport, health_period=None)
    try:
        run = _Source(src)
        run(0, EpisodeKind.RETAIN, 10.0, {60: EpisodeKind.PAUSE, 120: EpisodeKind.RESUME})
        assert wait_for(lambda: rec.tick() or rec.counts["saved"] == 1, 20.0)  # tick: as run() does
        rec.flush()
        assert rec.counts["failed"] == 0 and rec.counts["dropped"] == 0
        assert 14 <= rec.counts["cut"] <= 16, rec.counts  # 0.30-0.58 s: 15 targets, each held one frame
    finally:
        src.close()
        rec.on_stop()
        rec.close()
    with LeRobotDatasetReader(out) as ds:
        rows = ds.episode(0)
    n = len(rows["timestamp"])
    assert 45 - 16 <= n <= 50 - 14 and n + rec.counts["cut"] <= 50
    assert np.allclose(np.diff(rows["timestamp"]), 0.02, atol=1e-4)  # the pause is cut out of the time line
    assert rows["timestamp"][-1] - rows["timestamp"][0] == pytest.approx(0.02 * (n - 1), abs=1e-4)
