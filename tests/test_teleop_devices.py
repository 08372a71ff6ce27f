"""Teleop devices: keyboard (injected bytes and a real pty), SpaceMouse (fake reader, missing
package), VR stream (a real WebSocket on 127.0.0.1)."""

from __future__ import annotations

import json
import math
import os
import select
import sys
import time
from collections import namedtuple
from typing import Any

import numpy as np
import pytest

from impact_hal.errors import DeviceNotConnectedError, DeviceNotFoundError, ValidationError
from impact_hal.teleop import (
    ClutchMapper,
    KeyboardConfig,
    KeyboardTeleop,
    SpaceMouseConfig,
    SpaceMouseTeleop,
    VRStreamTeleop,
    parse_vr_message,
)
from impact_hal.teleop.keyboard import KITTY_POP, KITTY_PUSH
from impact_hal.types import Pose, TeleopSample


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


# ------------------------------------------------------------------------------ keyboard


def keyboard(clock: FakeClock, **cfg: float) -> KeyboardTeleop:
    kb = KeyboardTeleop(config=KeyboardConfig(**cfg), clock=clock, use_stdin=False)
    kb.connect()
    return kb


def test_keyboard_needs_connecting() -> None:
    with pytest.raises(DeviceNotConnectedError):
        KeyboardTeleop(use_stdin=False).read()


def test_keyboard_integrates_key_presses_at_the_configured_speed() -> None:
    clock = FakeClock()
    kb = keyboard(clock, speed=0.2, hold=0.1, first_hold=0.1)
    kb.read()
    kb.feed(b"w")
    kb.read()  # the press starts now
    clock.t = 0.05
    np.testing.assert_allclose(kb.read().pose.position, [0.01, 0.0, 0.0], atol=1e-12)
    clock.t = 0.5  # the press moved for `first_hold` seconds only
    np.testing.assert_allclose(kb.read().pose.position, [0.02, 0.0, 0.0], atol=1e-12)
    kb.feed(b"AEq")  # +y, -z, +z (the later press of the same axis wins)
    kb.read()
    clock.t = 0.6
    np.testing.assert_allclose(kb.read().pose.position, [0.02, 0.02, 0.02], atol=1e-12)


def test_keyboard_rotates_about_the_device_axes() -> None:
    clock = FakeClock()
    kb = keyboard(clock, angular_speed=1.0, hold=0.2, first_hold=0.2)
    kb.feed(b"u")
    kb.read()
    clock.t = 1.0
    r = kb.read().pose.rotation()
    np.testing.assert_allclose(r, [[math.cos(0.2), -math.sin(0.2), 0], [math.sin(0.2), math.cos(0.2), 0], [0, 0, 1]])


def test_keyboard_buttons() -> None:
    clock = FakeClock()
    kb = keyboard(clock, trigger_step=0.25)
    kb.feed(b" gg+")
    s = kb.read()
    assert s.clutch and s.trigger == pytest.approx(0.75)
    kb.feed(b"h ")
    s = kb.read()
    assert not s.clutch and s.trigger == pytest.approx(0.5)
    kb.feed(b"\r")  # released: retain acts at once
    assert kb.read().retain
    assert not kb.read().retain  # momentary
    kb.feed(b"\x7f")
    assert kb.read().discard
    kb.feed(b"X")
    assert kb.read().discard and not kb.read().discard


def test_keyboard_ignores_escape_sequences() -> None:
    clock = FakeClock()
    kb = keyboard(clock)
    kb.feed(b"\x1b[A\x1b[1;5D\x1bOA")  # arrow up, ctrl-left, SS3 arrow: none is 'A' (+y) or 'D'
    kb.read()
    clock.t = 1.0
    np.testing.assert_allclose(kb.read().pose.position, 0.0)


def _drive(kb: KeyboardTeleop, clock: FakeClock, keys: list[tuple[float, bytes]], until: float) -> np.ndarray:
    """Read at 50 Hz from t = 0 to `until`, feeding each key at the first read at or after its time;
    returns (t, x) per read."""
    pending = sorted(keys)
    out = []
    for i in range(round(until / 0.02) + 1):
        clock.t = 0.02 * i
        while pending and pending[0][0] <= clock.t + 1e-9:
            kb.feed(pending.pop(0)[1])
        out.append((clock.t, kb.read().pose.position[0]))
    return np.array(out)


def _velocity(track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(end time of each read interval, the x velocity over it)."""
    return track[1:, 0], np.diff(track[:, 1]) / np.diff(track[:, 0])


# A held key in a terminal without key-up reports: the first press, the 500 ms auto-repeat delay,
# then a repeat every 33 ms; the key is let go after the repeat at 1.49 s.
HELD_W = [(0.0, b"w")] + [(0.5 + 0.033 * k, b"w") for k in range(31)]


def test_a_held_key_moves_at_a_constant_speed_through_the_auto_repeat_delay() -> None:
    clock = FakeClock()
    kb = keyboard(clock, speed=0.1)  # default model: first press 0.65 s, each repeat 0.12 s
    t, v = _velocity(_drive(kb, clock, HELD_W, until=2.0))
    last = HELD_W[-1][0]
    moving = t <= last + 0.1  # up to the read before the motion ends (last repeat + 0.12 s)
    np.testing.assert_allclose(v[moving], 0.1, rtol=1e-9)
    np.testing.assert_allclose(v[t >= last + 0.14], 0.0, atol=1e-12)
    x_end = 0.1 * (math.ceil(last / 0.02) * 0.02 + 0.12)  # the last repeat is read at 1.50 s
    assert kb.read().pose.position[0] == pytest.approx(x_end, abs=1e-12)


def test_without_the_bridge_a_held_key_stutters() -> None:
    """The old model (each press moves 0.12 s): the 500 ms delay is a pause. Shows the test above
    tells the two apart."""
    clock = FakeClock()
    kb = keyboard(clock, speed=0.1, hold=0.12, first_hold=0.12)
    t, v = _velocity(_drive(kb, clock, HELD_W, until=2.0))
    assert np.all(v[(t > 0.14) & (t <= 0.5)] == 0.0)  # 12 mm, pause, ...
    np.testing.assert_allclose(v[(t > 0.54) & (t <= 1.5)], 0.1, rtol=1e-9)  # ... continue


def test_a_tap_moves_for_first_hold_and_a_second_tap_does_not_shorten_it() -> None:
    clock = FakeClock()
    kb = keyboard(clock, speed=0.1, first_hold=0.65, hold=0.12)
    track = _drive(kb, clock, [(0.0, b"d"), (0.2, b"d")], until=1.5)
    assert KeyboardConfig().first_hold == 0.65  # the default bridges a 600 ms auto-repeat delay
    y = kb.read().pose.position[1]
    assert y == pytest.approx(-0.1 * 0.65, abs=1e-12)
    assert track[-1, 1] == 0.0  # x untouched


def test_key_down_and_key_up_reports_move_from_press_to_release() -> None:
    """The kitty keyboard protocol: press (event 1), repeat (2), release (3)."""
    clock = FakeClock()
    kb = keyboard(clock, speed=0.1)
    keys = [(0.0, b"\x1b[119u"), (0.5, b"\x1b[119;1:2u"), (1.0, b"\x1b[119;1:3u")]
    t, v = _velocity(_drive(kb, clock, keys, until=2.0))
    assert kb.key_events_seen
    np.testing.assert_allclose(v[t <= 1.0], 0.1, rtol=1e-9)
    np.testing.assert_allclose(v[t > 1.0], 0.0, atol=1e-12)
    # shift keeps the key (W = w), ctrl / alt combinations are no motion; a lost key-up stops later
    kb2 = keyboard(clock := FakeClock(), speed=0.1, release_timeout=2.0)
    kb2.feed(b"\x1b[97;5u\x1b[97;3u")  # ctrl-a, alt-a
    kb2.read()
    clock.t = 1.0
    assert kb2.read().pose.position[1] == 0.0
    kb2.feed(b"\x1b[97;2u")  # shift-a, never released
    kb2.read()
    clock.t = 10.0
    assert kb2.read().pose.position[1] == pytest.approx(0.1 * 2.0)


def test_key_reports_of_buttons_act_on_press_only() -> None:
    clock = FakeClock()
    kb = keyboard(clock)
    kb.feed(b"\x1b[32u\x1b[32;1:2u\x1b[32;1:2u\x1b[32;1:3u")  # space: press, repeat, repeat, release
    assert kb.read().clutch  # toggled once
    kb.feed(b"\x1b[103u\x1b[103;1:2u\x1b[103;1:3u")  # g: press and a repeat step the trigger
    assert kb.read().trigger == pytest.approx(0.5)
    kb.feed(b"\x1b[?11u")  # a query answer is no key
    assert kb.read().clutch


def test_ctrl_c_reported_as_a_key_still_interrupts() -> None:
    import signal

    got: list[int] = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        kb = keyboard(FakeClock())
        kb.feed(b"\x1b[99;5u")  # ctrl-c under the kitty protocol: a key report, not SIGINT from the tty
        kb.read()
        assert _wait_for(lambda: got == [signal.SIGINT])
    finally:
        signal.signal(signal.SIGINT, old)


def _wait_for(cond: Any, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.005)
    return bool(cond())


def test_ending_an_episode_while_engaged_needs_a_second_press() -> None:
    from impact_hal.teleop.clutch import EpisodeOutcome

    clock = FakeClock()
    kb = keyboard(clock, confirm_window=2.0)
    kb.feed(b" ")
    assert kb.read().clutch
    kb.feed(b"\r")
    s = kb.read()
    assert not s.retain and s.clutch
    p = kb.pending_end
    assert p is not None and p.outcome is EpisodeOutcome.RETAIN and p.key == "Enter" and p.deadline == 2.0
    clock.t = 1.5
    kb.feed(b"\r")
    s = kb.read()
    assert s.retain and not s.clutch and kb.pending_end is None  # kept, and the clutch let go
    kb.feed(b" ")
    kb.read()
    clock.t = 10.0
    kb.feed(b"\r")
    kb.read()
    clock.t = 12.5  # the window passed: the second press only asks again
    assert kb.pending_end is None
    kb.feed(b"\r")
    assert not kb.read().retain and kb.pending_end is not None
    kb.feed(b"x")  # the other end key asks for its own confirmation, and ends nothing
    s = kb.read()
    assert not (s.retain or s.discard) and kb.pending_end.outcome is EpisodeOutcome.DISCARD
    kb.feed(b"\x7f")
    s = kb.read()
    assert s.discard and not s.retain and not s.clutch
    kb.feed(b"\r")  # released: at once
    assert kb.read().retain
    kb0 = keyboard(FakeClock(), confirm_window=0.0)
    kb0.feed(b" \r")
    assert kb0.read().retain  # no confirmation configured


def test_a_confirmed_retain_never_starts_the_next_episode_by_itself() -> None:
    from impact_hal.model import PANDA_HOME, default_model
    from impact_hal.nodes.operators import ClutchOperator
    from impact_hal.transport.messages import EpisodeKind, RobotObservation
    from impact_hal.types import ArmState, GripperState, Twist, Wrench

    z = np.zeros(7)
    tcp = default_model().fk(PANDA_HOME)

    def obs(t: float) -> RobotObservation:
        return RobotObservation(
            ArmState(PANDA_HOME, z, z, tcp, Twist(), t), Wrench(stamp=t), GripperState(0.02, 0, 0, True, t)
        )

    clock = FakeClock()
    kb = KeyboardTeleop(config=KeyboardConfig(), clock=clock, use_stdin=False)
    op = ClutchOperator(kb, ClutchMapper(), episodes=0)
    kb.feed(b" ")
    assert op.step(obs(0.0)).event == EpisodeKind.START
    kb.feed(b"\r")
    assert op.step(obs(0.02)).event is None  # waiting for the confirmation
    kb.feed(b"\r")
    assert op.step(obs(0.04)).event == EpisodeKind.RETAIN
    assert all(op.step(obs(0.06 + 0.02 * i)).event is None for i in range(20))  # no START until Space
    kb.feed(b" ")
    assert op.step(obs(1.0)).event == EpisodeKind.START
    op.close()


def test_keyboard_gripper_starts_from_the_measured_width() -> None:
    clock = FakeClock()
    tcp = Pose(np.array([0.4, 0.0, 0.3]))
    fresh = ClutchMapper().update(keyboard(clock).read(), tcp)
    assert fresh.target is None  # (released: nothing sent yet)
    kb = keyboard(clock, trigger_step=0.25)
    m = ClutchMapper()  # max_width 0.08
    kb.start_gripper_at(0.02, m.config.max_width)  # a held eraser, measured at 20 mm
    kb.feed(b" ")
    assert m.update(kb.read(), tcp).target.gripper.width == pytest.approx(0.02)  # not 80 mm
    kb.feed(b"h")
    assert m.update(kb.read(), tcp).target.gripper.width == pytest.approx(0.04)  # steps from there
    unseeded = keyboard(clock)
    unseeded.feed(b" ")
    assert ClutchMapper().update(unseeded.read(), tcp).target.gripper.width == pytest.approx(0.08)
    kb.start_gripper_at(0.2, 0.08)  # wider than the mapper's range: fully open
    assert kb.read().trigger == 0.0
    with pytest.raises(ValueError, match="max_width"):
        kb.start_gripper_at(0.02, 0.0)


def test_key_map_help_names_every_action_of_the_key_map() -> None:
    import re

    from impact_hal.teleop.keyboard import KEYMAP, key_bindings

    names = {"Space": " ", "Enter": "\r", "Backspace": "\x7f"}
    shown: set[int] = set()
    for b in key_bindings():
        if b.keys == "Ctrl-C":
            continue
        for token in re.split(r"\s+|/", b.keys):
            if token in ("", "or"):
                continue
            key = names.get(token, token)
            assert len(key) == 1, token
            assert ord(key) in KEYMAP, f"{token!r} shown in the help but not in KEYMAP"
            shown.add(ord(key))
    assert {KEYMAP[c] for c in shown} == set(KEYMAP.values())  # every action is on screen


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pty")
def test_keyboard_in_a_real_terminal_uses_cbreak_and_restores_it() -> None:
    import pty
    import termios

    master, slave = pty.openpty()
    try:
        before = termios.tcgetattr(slave)
        assert before[3] & termios.ICANON
        clock = FakeClock()
        kb = KeyboardTeleop(fd=slave, config=KeyboardConfig(speed=0.1, hold=1.0), clock=clock)
        with kb:
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # no line buffering
            assert kb.read().pose.position[0] == 0.0  # nothing typed: does not block
            os.write(master, b" d")  # no Enter needed
            deadline = time.monotonic() + 2.0
            s = kb.read()
            while not s.clutch and time.monotonic() < deadline:
                time.sleep(0.005)
                s = kb.read()
            assert s.clutch
            clock.t = 0.5
            np.testing.assert_allclose(kb.read().pose.position, [0.0, -0.05, 0.0], atol=1e-12)
        assert termios.tcgetattr(slave)[3] & termios.ICANON  # restored
        written = b""
        while select.select([master], [], [], 0.05)[0]:
            written += os.read(master, 1024)
        assert written.startswith(KITTY_PUSH) and written.endswith(KITTY_POP)  # key-up reports asked, then undone
    finally:
        os.close(master)
        os.close(slave)


def test_keyboard_drives_the_clutch_mapper() -> None:
    clock = FakeClock()
    kb = keyboard(clock, speed=0.1, hold=10.0)
    m = ClutchMapper()
    tcp = Pose(np.array([0.4, 0.0, 0.3]))
    kb.feed(b" ")
    m.update(kb.read(), tcp)
    kb.feed(b"q")
    m.update(kb.read(), tcp)
    clock.t = 0.2
    out = m.update(kb.read(), tcp)
    np.testing.assert_allclose(out.target.pose.position, [0.4, 0.0, 0.32], atol=1e-12)


# ------------------------------------------------------------------------------ SpaceMouse

State = namedtuple("State", "t x y z roll pitch yaw buttons")


def test_spacemouse_without_pyspacemouse_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # import fails as if not installed
    dev = SpaceMouseTeleop()
    with pytest.raises(DeviceNotFoundError, match="pip install pyspacemouse"):
        dev.connect()
    assert not dev.is_connected


def test_spacemouse_integrates_velocities_with_a_deadzone() -> None:
    clock = FakeClock()
    state = [State(0, 0.5, 0.02, -1.0, 0.0, 0.0, 1.0, [0, 0])]
    cfg = SpaceMouseConfig(speed=0.2, angular_speed=1.0, deadzone=0.1)
    with SpaceMouseTeleop(cfg, reader=lambda: state[0], clock=clock) as dev:
        dev.read()
        clock.t = 0.05
        s = dev.read()
    shaped_x = (0.5 - 0.1) / 0.9
    np.testing.assert_allclose(s.pose.position, [0.2 * 0.05 * shaped_x, 0.0, -0.2 * 0.05], atol=1e-12)
    np.testing.assert_allclose(
        s.pose.rotation()[:2, :2], [[math.cos(0.05), -math.sin(0.05)], [math.sin(0.05), math.cos(0.05)]]
    )


def test_spacemouse_buttons_short_and_long_presses() -> None:
    clock = FakeClock()
    buttons = [0, 0]
    reader = lambda: State(0, 0, 0, 0, 0, 0, 0, list(buttons))  # noqa: E731
    with SpaceMouseTeleop(SpaceMouseConfig(long_press=1.0), reader=reader, clock=clock) as dev:

        def at(t: float, b0: int, b1: int) -> TeleopSample:
            clock.t, buttons[:] = t, [b0, b1]
            return dev.read()

        assert not at(0.0, 1, 0).clutch  # toggles on release
        assert at(0.1, 0, 0).clutch
        assert at(0.2, 0, 1).trigger == 0.0
        assert at(0.3, 0, 0).trigger == 1.0
        held = [at(0.4 + 0.3 * i, 1, 0) for i in range(6)]  # held 1.5 s: a long press retains once
        assert [s.retain for s in held] == [False, False, False, False, True, False]
        assert not at(2.5, 0, 0).clutch  # the long press released the clutch; letting go does not toggle
        assert not at(2.6, 1, 0).clutch and at(2.7, 0, 0).clutch  # the next episode: engage again
        assert any(at(3.0 + 0.5 * i, 0, 1).discard for i in range(4))


def test_spacemouse_gripper_starts_from_the_measured_width() -> None:
    clock = FakeClock()
    buttons = [0, 0]
    reader = lambda: State(0, 0, 0, 0, 0, 0, 0, list(buttons))  # noqa: E731
    tcp = Pose(np.array([0.4, 0.0, 0.3]))
    with SpaceMouseTeleop(reader=reader, clock=clock) as dev:
        m = ClutchMapper()
        dev.start_gripper_at(0.02, m.config.max_width)
        buttons[:] = [1, 0]
        dev.read()
        clock.t, buttons[:] = 0.1, [0, 0]
        s = dev.read()
        assert s.clutch and m.update(s, tcp).target.gripper.width == pytest.approx(0.02)
        clock.t, buttons[:] = 0.2, [0, 1]
        dev.read()
        clock.t, buttons[:] = 0.3, [0, 0]
        assert dev.read().trigger == 0.0  # more than half closed: the button opens it
    assert dev.pending_end is None and dev.bindings()[0].keys == "button 0"


def test_spacemouse_stalled_reader_does_not_jump() -> None:
    clock = FakeClock()
    with SpaceMouseTeleop(
        SpaceMouseConfig(speed=1.0, max_dt=0.1), reader=lambda: State(0, 1, 0, 0, 0, 0, 0, []), clock=clock
    ) as dev:
        dev.read()
        clock.t = 5.0
        assert dev.read().pose.position[0] == pytest.approx(0.1 * (1.0 - 0.0) * 1.0)


# ------------------------------------------------------------------------------ VR stream

VALID: dict[str, Any] = {
    "stamp": 1.25,
    "position": [0.1, 1.2, -0.3],
    "orientation": [0.0, 0.0, 0.0, 1.0],
    "clutch": True,
    "trigger": 0.4,
    "retain": False,
    "discard": False,
}


def msg(**changes: Any) -> str:
    d = {**VALID, **changes}
    return json.dumps({k: v for k, v in d.items() if v is not ...})


def test_parse_valid_message() -> None:
    s = parse_vr_message(msg(orientation=[0.0, 0.0, 0.7072, 0.7072], v=1))
    assert s.clutch and s.trigger == 0.4 and s.stamp == 1.25
    np.testing.assert_allclose(np.linalg.norm(s.pose.quaternion), 1.0)  # renormalised


@pytest.mark.parametrize(
    "bad",
    [
        "not json",
        "[1, 2]",
        msg(stamp=...),
        msg(extra=1),
        msg(position=[0, 0]),
        msg(position=[0, 0, "1"]),
        msg(position=[0, 0, True]),
        msg(orientation=[0, 0, 0, 2.0]),
        msg(trigger=1.5),
        msg(trigger=True),
        msg(clutch=1),
        msg(stamp="now"),
        msg(v=2),
        msg().replace("1.25", "NaN"),
        msg().replace("1.25", "Infinity"),
        msg().encode(),
    ],
)
def test_parse_rejects_malformed_messages(bad: str | bytes) -> None:
    with pytest.raises(ValidationError):
        parse_vr_message(bad)


def _wait(cond: Any, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_vr_stream_over_a_real_websocket() -> None:
    pytest.importorskip("websockets")
    from websockets.sync.client import connect

    dev = VRStreamTeleop(port=0, max_age=None)
    with dev:
        assert dev.port > 0 and dev.read() is None
        with connect(f"ws://127.0.0.1:{dev.port}") as ws:
            ws.send(msg())
            ws.send("garbage")
            ws.send(msg(trigger=2.0))
            ws.send(b"\x00\x01")
            ws.send(msg(stamp=1.5, retain=True))  # a one-message press...
            ws.send(msg(stamp=1.75, clutch=False))  # ...immediately followed by a release
            assert _wait(lambda: dev.stats.received == 6)
            st = dev.stats
            assert (st.accepted, st.dropped, st.clients) == (3, 3, 1) and "binary" in st.last_error
            s = dev.read()
            assert s.stamp == 1.75 and not s.clutch and s.retain  # the press was latched
            assert not dev.read().retain
            np.testing.assert_allclose(s.pose.position, VALID["position"])
            ws.send(msg(stamp=2.0))
            assert _wait(lambda: dev.stats.accepted == 4)
            assert dev.read().clutch
        assert _wait(lambda: dev.stats.clients == 0)
        assert not dev.read().clutch  # the sender left: never keep following it
    assert not dev.is_connected


def test_vr_stream_goes_stale() -> None:
    pytest.importorskip("websockets")
    clock = FakeClock()
    dev = VRStreamTeleop(port=0, max_age=0.25, clock=clock)
    with dev:
        assert dev.ingest(msg())
        assert dev.read().clutch
        clock.t = 0.3
        assert not dev.read().clutch
        assert not dev.ingest("{}") and dev.stats.dropped == 1


def test_vr_stream_held_button_reads_held_between_messages() -> None:
    """A held A (retain) reads held on every read, not released and pressed again: the mapper
    ends an episode on each press edge, so that would end several episodes for one press."""
    pytest.importorskip("websockets")
    dev = VRStreamTeleop(port=0, max_age=None)
    with dev:
        assert dev.ingest(msg(retain=True))
        assert [dev.read().retain for _ in range(3)] == [True, True, True]  # polled faster than sent
        assert dev.ingest(msg(stamp=1.5, retain=True))
        assert dev.read().retain
        assert dev.ingest(msg(stamp=1.75))
        assert not dev.read().retain  # released


def test_vr_stream_port_in_use_is_a_clear_error() -> None:
    pytest.importorskip("websockets")
    with VRStreamTeleop(port=0) as first, pytest.raises(DeviceNotFoundError, match="cannot listen"):
        VRStreamTeleop(port=first.port).connect()
