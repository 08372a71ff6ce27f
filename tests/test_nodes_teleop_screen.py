"""The teleop terminal UI: the snapshot tracker, the panel, plain lines without a TTY, a stalled or
broken terminal, and a real terminal (tmux) driven with keys against a scripted controller."""

from __future__ import annotations

import contextlib
import io
import os
import select
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from impact_hal.nodes.teleop_screen import (
    EpisodeEnd,
    EpisodeState,
    HoldRecord,
    StatusTracker,
    TeleopStatus,
    TeleopTUI,
    describe_faults,
    events,
    keys_help,
    render,
)
from impact_hal.teleop import KeyboardConfig, KeyboardTeleop
from impact_hal.teleop.clutch import EpisodeOutcome
from impact_hal.teleop.keyboard import key_bindings
from impact_hal.transport.messages import ControllerDiagnostics, EpisodeKind, Fault, Health, RobotObservation, Status
from impact_hal.types import ArmState, GripperCommand, GripperState, ImpedanceTarget, Pose, Twist, Wrench

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _obs(t: float, width: float = 0.02, force: tuple[float, float, float] = (3.0, 4.0, 0.0)) -> RobotObservation:
    z = np.zeros(7)
    return RobotObservation(
        ArmState(z, z, z, Pose(np.array([0.4, 0.0, 0.3])), Twist(), t),
        Wrench(np.array(force), stamp=t),
        GripperState(width, 0.0, 0.0, False, t),
    )


def _diag(t: float, holding: bool, faults: Fault = Fault.NONE, k_st: float = 200.0) -> ControllerDiagnostics:
    return ControllerDiagnostics(t, k_st, np.eye(6), np.zeros(6), np.zeros(6), 0.01, faults, holding)


def _text(status: TeleopStatus) -> str:
    return "\n".join(t for t, _ in render(status, key_bindings()))


# ------------------------------------------------------------------------------ pieces


def test_faults_say_why_and_what_ends_the_hold() -> None:
    reason, waits, notes = describe_faults(Fault.TARGET_STALE | Fault.ENERGY_TANK)
    assert reason == "TARGET_STALE" and "fresh targets" in waits and notes == "energy tank empty"
    assert describe_faults(Fault.NONE) == ("", "", "")
    reason, waits, _ = describe_faults(Fault.TARGET_JUMP)
    assert reason == "TARGET_JUMP" and "jump limit of the held pose" in waits


def test_keys_help_lists_both_devices() -> None:
    text = keys_help()
    for needle in ("Space", "W S / A D / Q E", "Enter", "X or Backspace", "twice within 2 s", "button 0", "puck"):
        assert needle in text


def test_tracker_follows_the_episode_the_gripper_and_the_controller() -> None:
    clock = Clock()
    kb = KeyboardTeleop(config=KeyboardConfig(), clock=clock, use_stdin=False)
    kb.connect()
    tr = StatusTracker(kb, clock=clock)
    tr.start_episode_at(7)
    tr.on_observation(_obs(10.0))
    s = tr.snapshot()
    assert (s.episode, s.episode_state, s.engaged, s.gripper_width) == (7, EpisodeState.WAITING, False, 0.02)
    assert s.force == pytest.approx(5.0) and s.k_st is None and s.controller_age == float("inf")
    kb.feed(b" ")
    kb.read()
    tr.on_episode(EpisodeKind.START, 7, 10.0)
    tr.on_target(ImpedanceTarget(Pose.identity(), 10.0, gripper=GripperCommand(0.02)))
    tr.on_diagnostics(_diag(10.0, False))
    tr.on_observation(_obs(12.5))
    s = tr.snapshot()
    assert s.engaged and s.episode_state is EpisodeState.RECORDING and s.episode_elapsed == pytest.approx(2.5)
    assert s.gripper_command == 0.02 and s.k_st == 200.0 and s.controller_age == 0.0
    # a hold: the reason from the bits, what it waits for in the controller's words once its health arrives
    tr.on_diagnostics(_diag(12.5, True, Fault.TARGET_STALE))
    s = tr.snapshot()
    assert s.holding and s.holds == 1 and s.hold.reason == "TARGET_STALE" and "fresh targets" in s.hold.waits_for
    tr.on_health(Health("teleop", Status.DEGRADED, 1.0, 0.0, detail="waiting for x"))  # not the controller
    detail = "holding at k_min: TARGET_STALE (STALE); waiting for a fresh target"
    tr.on_health(Health("controller", Status.DEGRADED, 1.0, 0.0, detail=detail))
    assert tr.snapshot().hold.waits_for == "a fresh target"
    tr.on_diagnostics(_diag(12.517, False))
    s = tr.snapshot()
    assert not s.holding and s.holds == 1 and s.hold.duration == pytest.approx(0.017)
    kb.feed(b" ")
    kb.read()
    assert tr.snapshot().episode_state is EpisodeState.PAUSED
    kb.feed(b"\r")  # released: retains at once
    kb.read()
    tr.on_episode(EpisodeKind.RETAIN, 7, 14.0)
    s = tr.snapshot()
    assert s.last_episode == EpisodeEnd(7, EpisodeOutcome.RETAIN, 4.0)
    assert s.episode == 8 and s.episode_state is EpisodeState.WAITING
    clock.t = 3.0
    assert tr.snapshot().controller_age == 3.0


def test_tracker_shows_a_pending_confirmation_with_its_time_left() -> None:
    clock = Clock()
    kb = KeyboardTeleop(config=KeyboardConfig(confirm_window=2.0), clock=clock, use_stdin=False)
    kb.connect()
    tr = StatusTracker(kb, clock=clock)
    tr.on_episode(EpisodeKind.START, 0, 0.0)
    kb.feed(b" \r")
    kb.read()
    clock.t = 0.5
    s = tr.snapshot()
    assert s.pending is not None and s.pending.outcome is EpisodeOutcome.RETAIN and s.pending_left == 1.5
    assert "press Enter again within 1.5 s to KEEP episode 0" in _text(s)
    clock.t = 2.5
    assert tr.snapshot().pending is None


# ------------------------------------------------------------------------------ the panel

BASE = TeleopStatus(stamp=12.0, k_st=200.0, force=5.0, controller_age=0.05, gripper_command=0.02, gripper_width=0.0198)


def test_the_panel_shows_each_state() -> None:
    released = _text(BASE)
    assert "CLUTCH   released" in released and "Space engages" in released
    assert "EPISODE  0  WAITING: engage the clutch to start it" in released
    assert "command 20.0 mm    measured 19.8 mm" in released
    assert "tracking    k_st 200 N/m    |F| 5.0 N" in released
    assert "Enter" in released and "W S / A D / Q E" in released  # the key map is on screen
    engaged = _text(replace(BASE, engaged=True, episode=3, episode_state=EpisodeState.RECORDING, episode_elapsed=4.25))
    assert "CLUTCH   ENGAGED" in engaged and "EPISODE  3  RECORDING  4.2 s" in engaged
    held = _text(replace(BASE, holding=True, holds=1, hold=HoldRecord("TARGET_STALE", "a fresh target", 0.01)))
    assert "HOLDING at k_min: TARGET_STALE; waiting for a fresh target" in held
    after = _text(replace(BASE, holds=2, hold=HoldRecord("TARGET_STALE", "a fresh target", 0.017)))
    assert "holds    2 (last: TARGET_STALE, 17 ms)" in after and "HOLDING" not in after
    done = _text(replace(BASE, last_episode=EpisodeEnd(2, EpisodeOutcome.DISCARD, 9.5)))
    assert "episode 2 discarded (dropped), 9.5 s" in done
    lost = _text(replace(BASE, controller_age=3.0))
    assert "no diagnostics (none for 3.0 s): is the controller running?" in lost
    sizes = {len(render(s, key_bindings())) for s in (BASE, replace(BASE, holding=True, hold=HoldRecord("a", "b", 0)))}
    assert len(sizes) == 1  # a fixed layout: the log region below never moves
    assert all(len(t) <= 40 for t, _ in render(BASE, key_bindings(), width=40))


def test_plain_lines_report_each_change_even_a_hold_between_two_frames() -> None:
    lines: list[str] = []
    tui = TeleopTUI(key_bindings(), stream=io.StringIO(), emit=lines.append)
    assert not tui.tty
    frames = [
        BASE,
        replace(BASE, engaged=True, episode_state=EpisodeState.RECORDING),
        replace(
            BASE,
            engaged=True,
            episode_state=EpisodeState.RECORDING,
            holds=1,
            hold=HoldRecord("TARGET_STALE", "fresh targets", 0.012),
        ),
        replace(BASE, holding=True, holds=2, hold=HoldRecord("WORKSPACE", "a target inside", 0.0)),
        replace(BASE, holds=2, hold=HoldRecord("WORKSPACE", "a target inside", 0.3)),
        replace(BASE, last_episode=EpisodeEnd(0, EpisodeOutcome.RETAIN, 4.0), episode=1),
        replace(BASE, controller_age=2.0),
    ]
    for s in frames:
        tui.show(s)
        tui.frame()
    assert tui.stream.getvalue() == ""  # no panel without a TTY
    assert lines == [
        "clutch ENGAGED: the robot follows the device",
        "episode 0 started (recording while the clutch is engaged)",
        "controller held for 12 ms at k_min: TARGET_STALE; waiting for fresh targets",
        "clutch RELEASED: the robot holds its target; Space engages again",
        "controller HOLDING at k_min: WORKSPACE; waiting for a target inside",
        "controller tracking again after a 300 ms hold (WORKSPACE)",
        "episode 0 retained (kept), 4.0 s",
        "no controller diagnostics for 1 s: is the controller running?",
    ]
    assert events(BASE, BASE) == []


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pty")
def test_a_tty_gets_the_panel_and_a_scroll_region_and_drawing_is_fast() -> None:
    import pty

    master, slave = pty.openpty()
    out = os.fdopen(slave, "w")
    try:
        tui = TeleopTUI(key_bindings(), stream=out, emit=lambda _: None)
        assert tui.tty
        status = replace(BASE, engaged=True, episode_state=EpisodeState.RECORDING, episode_elapsed=1.0)
        for i in range(200):
            tui.show(replace(status, stamp=0.02 * i))
            tui.frame()
            while select.select([master], [], [], 0.0)[0]:
                screen = os.read(master, 65536)
        tui.close()
        st = tui.stats
        assert st.frames == 200
        assert st.mean_s < 0.005, st  # measured ~0.1 ms: far inside a 14-20 ms target period
        assert b"CLUTCH   ENGAGED" in screen and b"\x1b7" in screen and b"\x1b8" in screen
    finally:
        out.close()
        os.close(master)


class _StalledStream(io.StringIO):
    """A terminal that stopped reading (Ctrl-S, a stopped pager): every write blocks."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()
        self.writes = 0

    def isatty(self) -> bool:
        return True

    def write(self, s: str) -> int:
        self.writes += 1
        self.release.wait(10.0)
        return len(s)


def test_a_stalled_terminal_never_blocks_the_target_loop() -> None:
    stream = _StalledStream()
    tui = TeleopTUI(key_bindings(), stream=stream, rate=20.0, emit=lambda _: None).start()
    try:
        worst, period, t_next = 0.0, 0.02, time.perf_counter()
        for i in range(25):  # 0.5 s of a 50 Hz loop that hands every step's status to the screen
            t0 = time.perf_counter()
            tui.show(replace(BASE, stamp=0.02 * i))
            worst = max(worst, time.perf_counter() - t0)
            t_next += period
            time.sleep(max(t_next - time.perf_counter(), 0.0))
        assert stream.writes >= 1 and not stream.release.is_set()  # the drawing thread is stuck in write ...
        # ... and the loop never waited on it: a wait would last the 10 s stall, where a loaded
        # machine's scheduling costs milliseconds (a bound in ms made this test flaky under load)
        assert worst < 1.0
    finally:
        stream.release.set()
        tui.close()


def test_a_broken_pipe_stops_the_screen_not_the_node() -> None:
    r, w = os.pipe()
    os.close(r)
    stream = os.fdopen(w, "w")
    lines: list[str] = []
    tui = TeleopTUI(key_bindings(), stream=stream, tty=True, emit=lines.append)
    tui.show(BASE)
    tui.frame()  # BrokenPipeError inside: swallowed
    tui.show(replace(BASE, engaged=True))
    tui.frame()
    assert tui.stats.frames == 1 and lines == []  # stopped after the failure
    tui.close()
    with contextlib.suppress(BrokenPipeError):
        stream.close()


# ------------------------------------------------------------------------------ tmux

# A teleop loop as the node runs it (keyboard -> ClutchOperator -> targets, at 50 Hz), against a
# scripted controller: it holds (TARGET_STALE) while the file `hold` exists.
SCRIPT = textwrap.dedent(
    """
    import logging, sys, time
    from pathlib import Path
    import numpy as np
    from impact_hal.nodes.operators import ClutchOperator
    from impact_hal.teleop import ClutchMapper, KeyboardTeleop
    from impact_hal.nodes.teleop_screen import StatusTracker, TeleopTUI
    from impact_hal.transport.messages import ControllerDiagnostics, EpisodeKind, Fault, RobotObservation
    from impact_hal.types import ArmState, GripperState, Pose, Twist, Wrench

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    d = Path(sys.argv[1])
    kb = KeyboardTeleop()
    mapper = ClutchMapper()
    op = ClutchOperator(kb, mapper, episodes=0)
    kb.start_gripper_at(0.02, mapper.config.max_width)
    tracker = StatusTracker(kb)
    tui = TeleopTUI(kb.bindings()).start()
    z = np.zeros(7)
    episode, t = 0, 0.0
    while not (d / "stop").exists():
        t += 0.02
        obs = RobotObservation(ArmState(z, z, z, Pose(np.array([0.4, 0.0, 0.3])), Twist(), t),
                               Wrench(np.array([0.0, 0.0, 2.5]), stamp=t), GripperState(0.02, 0, 0, True, t))
        tracker.on_observation(obs)
        hold = (d / "hold").exists()
        tracker.on_diagnostics(ControllerDiagnostics(t, 200.0, np.eye(6), np.zeros(6), np.zeros(6), 0.01,
                                                     Fault.TARGET_STALE if hold else Fault.NONE, hold))
        out = op.step(obs)
        tracker.on_target(out.target)
        if out.event is not None:
            tracker.on_episode(out.event, episode, t)
            episode += out.event != EpisodeKind.START
        tui.show(tracker.snapshot())
        time.sleep(0.02)
    tui.close()
    op.close()
    """
)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_a_person_sees_every_state_in_a_real_terminal(tmp_path: Path) -> None:
    script = tmp_path / "teleop_screen.py"
    script.write_text(SCRIPT)
    sock = str(tmp_path / "tmux.sock")

    def tmux(*args: str) -> str:
        return subprocess.run(["tmux", "-S", sock, *args], check=True, capture_output=True, text=True).stdout

    def screen_shows(*needles: str, timeout: float = 15.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            screen = tmux("capture-pane", "-p", "-t", "teleop")
            if all(n in screen for n in needles) or time.monotonic() > deadline:
                for n in needles:
                    assert n in screen, f"{n!r} not on screen:\n{screen}"
                return screen
            time.sleep(0.1)

    env_cmd = f"cd {ROOT} && MUJOCO_GL=egl {sys.executable} {script} {tmp_path}"
    tmux("new-session", "-d", "-s", "teleop", "-x", "110", "-y", "40", env_cmd)
    try:
        screen = screen_shows("CLUTCH   released", "Space engages", "EPISODE  0  WAITING", "Enter")
        assert "W S / A D / Q E" in screen and "measured 20.0 mm" in screen  # the keys are on screen
        tmux("send-keys", "-t", "teleop", "Space")
        screen_shows("CLUTCH   ENGAGED", "EPISODE  0  RECORDING", "k_st 200 N/m", "|F| 2.5 N", "command 20.0 mm")
        (tmp_path / "hold").touch()
        screen_shows("HOLDING at k_min: TARGET_STALE; waiting for fresh targets")
        (tmp_path / "hold").unlink()
        screen_shows("tracking", "holds    1 (last: TARGET_STALE")
        tmux("send-keys", "-t", "teleop", "Enter")
        screen_shows("press Enter again within", "to KEEP episode 0")
        tmux("send-keys", "-t", "teleop", "Enter")
        screen = screen_shows("LAST     episode 0 retained (kept)", "EPISODE  1  WAITING", "CLUTCH   released")
        assert "clutch RELEASED" in screen  # the log region below the panel has the history
        (tmp_path / "stop").touch()
    finally:
        subprocess.run(["tmux", "-S", sock, "kill-server"], capture_output=True)
