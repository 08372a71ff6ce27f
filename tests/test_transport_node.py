"""Node runtime over real Zenoh sessions on loopback (a free rendezvous port per test)."""

from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from test_transport_util import same, sample_observation, sample_target  # noqa: E402

from impact_hal.transport import keys  # noqa: E402
from impact_hal.transport.codec import encode  # noqa: E402
from impact_hal.transport.messages import Health, RobotObservation, Status  # noqa: E402
from impact_hal.transport.node import Node  # noqa: E402
from impact_hal.transport.session import TransportConfig, free_port, open_session  # noqa: E402
from impact_hal.transport.watchdog import Watchdog  # noqa: E402
from impact_hal.types import ImpedanceTarget  # noqa: E402

ROBOT = "testbot"
REPO = Path(__file__).resolve().parents[1]


def wait_for(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture
def transport() -> TransportConfig:
    return TransportConfig(port=free_port())


@pytest.fixture
def nodes(transport: TransportConfig) -> Iterator[Callable[..., Node]]:
    made: list[Node] = []

    def make(name: str, **kw: object) -> Node:
        n = Node(name, ROBOT, transport=transport, **kw)  # type: ignore[arg-type]
        made.append(n)
        return n

    yield make
    for n in made:
        n.close()


def test_typed_pub_sub(nodes: Callable[..., Node]) -> None:
    ctrl, rec = nodes("controller"), nodes("recorder")
    got: list[RobotObservation] = []
    rec.subscribe(keys.state(ROBOT), RobotObservation, got.append)
    pub = ctrl.publisher(keys.state(ROBOT), RobotObservation)
    assert wait_for(pub.matched)
    obs = sample_observation()
    for _ in range(50):
        pub.put(obs)
    assert wait_for(lambda: len(got) == 50), (len(got), rec.stats(keys.state(ROBOT)).snapshot())
    assert all(same(m, obs) for m in got)
    st = rec.stats(keys.state(ROBOT))
    assert (st.accepted, st.lost, st.dropped_total) == (50, 0, 0)
    assert ctrl.counters()["state.tx"] == 50
    with pytest.raises(TypeError):
        pub.put(sample_target())  # type: ignore[arg-type]


def test_malformed_messages_dropped_counted_node_survives(nodes: Callable[..., Node], transport) -> None:  # type: ignore[no-untyped-def]
    ctrl = nodes("controller")
    wd = Watchdog(0.1)
    latest = ctrl.latest(keys.target(ROBOT), ImpedanceTarget, watchdog=wd)
    health: list[Health] = []
    ctrl.subscribe(keys.health(ROBOT), Health, health.append)
    raw = open_session(transport)
    try:
        pub = raw.declare_publisher(keys.target(ROBOT))
        assert wait_for(lambda: pub.matching_status.matching)
        good = encode(sample_target(), seq=1, source=7)
        v2 = bytearray(good)
        v2[4] = 2
        nan = bytearray(good)
        struct.pack_into("<d", nan, 40, float("nan"))
        for bad in (
            b"",
            b"junk",
            bytes(v2),
            bytes(nan),
            encode(sample_observation()),
            good[:-1],
            b"IMPH" + good[4:] + b"x",
        ):
            pub.put(bad)
        pub.put(good)
        assert wait_for(lambda: latest.count == 1)
        assert same(latest.get(), sample_target()) and not wd.is_stale()
        st = ctrl.stats(keys.target(ROBOT))
        assert wait_for(lambda: st.received == 8)
        assert st.dropped == {"length": 4, "version": 1, "invalid": 1, "type": 1}
        # the node keeps running: health still flows, reports the drops, and goes DEGRADED once
        assert wait_for(lambda: any(h.node == "controller" and h.counter("target.dropped") == 7 for h in health), 3.0)
        assert any(h.node == "controller" and h.status == Status.DEGRADED for h in health)
        pub.put(encode(sample_target(), seq=5, source=7))
        assert wait_for(lambda: latest.count == 2)
        assert st.lost == 3  # seq 1 -> 5 from the same source
    finally:
        raw.close()


def test_callback_errors_counted(nodes: Callable[..., Node]) -> None:
    a, b = nodes("a"), nodes("b")

    def boom(msg: object) -> None:
        raise RuntimeError("subscriber bug")

    b.subscribe(keys.target(ROBOT), ImpedanceTarget, boom)
    pub = a.publisher(keys.target(ROBOT), ImpedanceTarget)
    assert wait_for(pub.matched)
    pub.put(sample_target())
    pub.put(sample_target())
    assert wait_for(lambda: b.stats(keys.target(ROBOT)).callback_errors == 2)


def test_liveliness_and_health(nodes: Callable[..., Node], transport: TransportConfig) -> None:
    watcher = open_session(transport)
    try:
        events: list[tuple[str, str]] = []
        watcher.liveliness().declare_subscriber(keys.alive_all(ROBOT), lambda s: events.append(_event(s)), history=True)
        health: list[Health] = []
        sub = watcher.declare_subscriber(keys.health(ROBOT), lambda s: health.append(_decode_health(s)))
        node = nodes("policy", health_period=0.2)
        alive = keys.alive(ROBOT, "policy")
        assert wait_for(lambda: (alive, "PUT") in events)
        replies = list(watcher.liveliness().get(keys.alive_all(ROBOT), timeout=2.0))
        assert alive in [str(r.ok.key_expr) for r in replies if r.ok is not None]
        assert wait_for(lambda: len(health) >= 3, 3.0)
        h = health[-1]
        assert h.node == "policy" and h.status == Status.OK and h.uptime > 0.2
        node.close()
        assert wait_for(lambda: (alive, "DELETE") in events)
        sub.undeclare()
    finally:
        watcher.close()


def _event(sample: object) -> tuple[str, str]:
    kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"  # type: ignore[attr-defined]
    return str(sample.key_expr), kind  # type: ignore[attr-defined]


def _decode_health(sample: object) -> Health:
    from impact_hal.transport.codec import decode

    return decode(sample.payload.to_bytes(), Health)  # type: ignore[attr-defined]


class Ticker(Node):
    period = 0.01

    def __init__(self, *a: object, **kw: object) -> None:
        super().__init__(*a, **kw)  # type: ignore[arg-type]
        self.ticks = 0

    def tick(self) -> None:
        self.ticks += 1
        if self.ticks == 20:
            self.stop()


def test_run_ticks_and_returns_zero(transport: TransportConfig) -> None:
    node = Ticker("ticker", ROBOT, transport=transport)
    t = time.monotonic()
    assert node.run() == 0
    assert node.ticks == 20 and node.closed and 0.15 < time.monotonic() - t < 2.0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_clean_exit(transport: TransportConfig, sig: int) -> None:
    watcher = open_session(transport)
    events: list[tuple[str, str]] = []
    watcher.liveliness().declare_subscriber(keys.alive_all(ROBOT), lambda s: events.append(_event(s)), history=True)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "impact_hal.transport", "--robot", ROBOT, "--name", "probe"]
    proc = subprocess.Popen([*cmd, "--zenoh-port", str(transport.port)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        alive = keys.alive(ROBOT, "probe")
        assert wait_for(lambda: (alive, "PUT") in events, 15.0), "probe node never came up"
        t = time.monotonic()
        proc.send_signal(sig)
        assert proc.wait(timeout=5.0) == 0
        assert time.monotonic() - t < 2.0
        assert wait_for(lambda: (alive, "DELETE") in events, 3.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        watcher.close()


def test_any_node_may_start_first_and_rendezvous_fails_over(transport: TransportConfig) -> None:
    """The rendezvous holder leaves; the others stay meshed and a newcomer still joins."""
    a = Node("a", ROBOT, transport=transport, health_period=None)
    b = Node("b", ROBOT, transport=transport, health_period=None)
    c = Node("c", ROBOT, transport=transport, health_period=None)
    d: Node | None = None
    try:
        got: dict[str, list[object]] = {"b": [], "d": []}
        b.subscribe(keys.target(ROBOT), ImpedanceTarget, got["b"].append)
        pub_c = c.publisher(keys.target(ROBOT), ImpedanceTarget)
        assert wait_for(pub_c.matched)
        a.close()  # a held the rendezvous port
        time.sleep(0.3)
        pub_c.put(sample_target())
        assert wait_for(lambda: len(got["b"]) == 1)  # b and c stay meshed without the holder
        assert wait_for(lambda: _port_free(transport.port), 2.0)
        d = Node("d", ROBOT, transport=transport, health_period=None)  # takes the port; b, c reconnect
        assert not _port_free(transport.port)
        d.subscribe(keys.target(ROBOT), ImpedanceTarget, got["d"].append)
        assert wait_for(lambda: bool(got["d"]) or _put_until(pub_c, got["d"]), 8.0)
    finally:
        for n in (a, b, c, d):
            if n is not None:
                n.close()


def _port_free(port: int) -> bool:
    """No listener on `port` (SO_REUSEADDR: closed connections in TIME_WAIT do not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _put_until(pub: object, sink: list[object]) -> bool:
    pub.put(sample_target())  # type: ignore[attr-defined]
    time.sleep(0.05)
    return bool(sink)


def test_client_mode(transport: TransportConfig) -> None:
    """A client reaches a peer graph through the rendezvous; an unreachable router fails fast."""
    from impact_hal.transport.errors import TransportError

    with pytest.raises(TransportError, match="client"):
        open_session(TransportConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",)))
    peer = Node("peer", ROBOT, transport=transport, health_period=0.1)
    client = Node("remote", ROBOT, transport=TransportConfig(mode="client", port=transport.port), health_period=None)
    try:
        seen: list[Health] = []
        client.subscribe(keys.health(ROBOT), Health, seen.append)
        assert wait_for(lambda: any(h.node == "peer" for h in seen), 3.0)
    finally:
        client.close()
        peer.close()


# ------------------------------------------------------------ sequence accounting (no session)


def _feed(stats: object, source: int, seqs: list[int]) -> None:
    for s in seqs:
        stats.accept(source, s)  # type: ignore[attr-defined]


def test_sequence_gaps_count_as_lost_across_the_u32_wrap() -> None:
    from impact_hal.transport.node import KeyStats

    st = KeyStats()
    top = 2**32 - 3
    _feed(st, 7, [top, top + 1, top + 2, 0, 1, 4, 5])  # wraps at 2^32; 2 and 3 lost
    assert (st.lost, st.reordered, st.resyncs) == (2, 0, 0)
    _feed(st, 9, [10, 9, 11, 11])  # another source: its own count; one late, one duplicate
    assert (st.lost, st.reordered, st.resyncs) == (2, 2, 0)
    assert st.snapshot()["reordered"] == 2 and "resyncs" not in st.snapshot()


def test_a_forged_seq_is_a_resync_not_billions_lost() -> None:
    """One forged far-ahead seq used to add up to 2^31 to `lost` and make every later genuine
    message `reordered`: now it costs two resyncs, and the genuine stream counts normally."""
    from impact_hal.transport.node import SEQ_WINDOW, KeyStats

    st = KeyStats()
    _feed(st, 5, list(range(100, 110)))
    _feed(st, 5, [109 + 0x80000001])  # forged: far beyond the window
    _feed(st, 5, list(range(110, 200)))  # the genuine publisher carries on
    assert (st.lost, st.reordered, st.resyncs) == (0, 0, 2)
    # a publisher that restarted (seq back to 0 after a long run) resyncs too; a jump just inside
    # the window is a gap
    _feed(st, 6, [10**6, 10**6 + 1, 0, 1, 1 + SEQ_WINDOW])
    assert (st.lost, st.reordered, st.resyncs) == (SEQ_WINDOW - 1, 0, 3)


def test_a_forged_seq_within_the_window_costs_a_bounded_count() -> None:
    from impact_hal.transport.node import RESYNC_AFTER, KeyStats

    st = KeyStats()
    _feed(st, 5, [10, 11])
    _feed(st, 5, [11 + 1000])  # forged, plausible: 999 "lost"
    _feed(st, 5, list(range(12, 112)))  # genuine: behind it for RESYNC_AFTER messages, then resynced
    assert st.lost == 999 and st.reordered == RESYNC_AFTER and st.resyncs == 1
    # a genuine late message is a gap when it is missed, then reordered (no resync)
    _feed(st, 5, [113, 112, 114])
    assert (st.reordered, st.resyncs, st.lost) == (RESYNC_AFTER + 1, 1, 1000)
