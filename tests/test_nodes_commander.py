"""One commander at a time (docs/wire.md, "One commander"): the controller's target inbox accepts
targets from one source; another source's targets never reach the loop, are counted and raise
MULTIPLE_SOURCES; command passes on a release, or after the commander's silence past the
watchdog. In process (the mock backend, ticks driven by the test) over real Zenoh publishers."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("zenoh")

from test_nodes_util import wait_for

from impact_hal.config import ImpactConfig
from impact_hal.nodes.common import TargetInbox
from impact_hal.nodes.controller import ControllerNode, ControllerOptions
from impact_hal.transport import keys
from impact_hal.transport.codec import Header
from impact_hal.transport.messages import CommandClaim, CommandKind, Fault, Status
from impact_hal.transport.node import Node
from impact_hal.transport.session import TransportConfig, free_port
from impact_hal.types import ImpedanceTarget, Pose

ROBOT = "cmdbot"
TIMEOUT = 0.1  # the controller's default target timeout: also the commander's silence limit


def _h(source: int) -> Header:
    return Header(1, 9, 0, source, 0, 0.0, time.monotonic_ns(), 0)


def _t(x: float = 0.3) -> ImpedanceTarget:
    return ImpedanceTarget(Pose([x, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0]), 0.0)


def test_inbox_takes_one_commander_and_hands_over_on_release_or_silence() -> None:
    inbox = TargetInbox(timeout=0.05)
    a, b = 0xA, 0xB
    inbox.on_target(_t(), _h(a))  # the first source after idle commands
    assert inbox.commander == a and inbox.latest is not None and inbox.latest.header.source == a
    first = inbox.latest
    inbox.on_target(_t(0.4), _h(b))  # another source: rejected, the slot is untouched
    assert inbox.latest is first and inbox.foreign == 1 and inbox.foreign_within()
    inbox.on_command(CommandClaim(CommandKind.CLAIM, 0.0, "intruder"), _h(b))  # refused while a is active
    assert inbox.commander == a and inbox.claims_refused == 1
    inbox.on_command(CommandClaim(CommandKind.RELEASE), _h(b))  # only the commander's release counts
    assert inbox.commander == a and inbox.releases == 0
    inbox.on_command(CommandClaim(CommandKind.RELEASE, 0.0, "a"), _h(a))
    assert inbox.commander == 0 and not inbox.commander_active()
    inbox.on_command(CommandClaim(CommandKind.CLAIM, 0.0, "b"), _h(b))  # idle: the claim is granted
    assert inbox.commander == b and inbox.commander_name == "b" and inbox.handovers == 1
    inbox.on_target(_t(0.5), _h(a))
    assert inbox.latest is first and inbox.foreign == 2  # b commands, though it sent no target yet
    for _ in range(3):  # b's claims keep command alive through a pause in its targets
        time.sleep(0.03)
        inbox.on_command(CommandClaim(CommandKind.CLAIM, 0.0, "b"), _h(b))
        inbox.on_target(_t(0.5), _h(a))
    assert inbox.commander == b and inbox.foreign == 5
    time.sleep(0.07)  # b falls silent past the timeout: the next source takes over
    inbox.on_target(_t(0.6), _h(a))
    assert inbox.commander == a and inbox.latest.target.pose.position[0] == pytest.approx(0.6)
    assert inbox.counters() == {
        "command.foreign_targets": 5,
        "command.handovers": 2,
        "command.claims": 4,
        "command.claims_refused": 1,
        "command.releases": 1,
    }
    assert not inbox.foreign_within(window=0.01)
    with pytest.raises(ValueError, match="timeout"):
        TargetInbox(timeout=0.0)


@pytest.fixture
def ctrl() -> Iterator[tuple[ControllerNode, Node]]:
    port = free_port()
    config = dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=())
    node = ControllerNode(
        config, ControllerOptions(camera_fps=0.0, progress=0.0), name="controller", transport=TransportConfig(port=port)
    )
    probe = Node("probe", ROBOT, transport=TransportConfig(port=port), health_period=None)
    yield node, probe
    probe.close()
    node.on_stop()
    node.close()


def _run(node: ControllerNode, ticks: int) -> None:
    for _ in range(ticks):
        node.tick()


def test_a_second_source_moves_nothing_until_the_commander_releases_or_falls_silent(
    ctrl: tuple[ControllerNode, Node],
) -> None:
    node, probe = ctrl
    pub_a = probe.publisher(keys.target(ROBOT), ImpedanceTarget)
    pub_b = probe.publisher(keys.target(ROBOT), ImpedanceTarget)
    cmd_a = probe.publisher(keys.command(ROBOT), CommandClaim, source=pub_a.source)
    cmd_b = probe.publisher(keys.command(ROBOT), CommandClaim, source=pub_b.source)
    assert wait_for(lambda: pub_a.matched() and cmd_a.matched(), 10.0)
    inbox = node.inbox
    node.tick()
    home = node.loop.last_state.tcp_pose  # type: ignore[union-attr]
    plus3 = ImpedanceTarget(Pose(home.position + np.array([0.03, 0.0, 0.0]), home.quaternion), 0.0)
    cmd_a.put(CommandClaim(CommandKind.CLAIM, 0.0, "a"))
    assert wait_for(lambda: inbox.commander == pub_a.source, 3.0)

    # a holds home, b sends +3 cm every period: 0.5 s of ticks
    for i in range(25):
        n, foreign = inbox.latest.n if inbox.latest else 0, inbox.foreign
        pub_a.put(ImpedanceTarget(home, 0.0))
        pub_b.put(plus3)
        delivered = lambda n=n, f=foreign: inbox.latest is not None and inbox.latest.n > n and inbox.foreign > f  # noqa: E731
        assert wait_for(delivered, 3.0)
        if i == 10:
            cmd_b.put(CommandClaim(CommandKind.CLAIM, 0.0, "b"))  # refused: a is active
        _run(node, 20)
    moved = node.loop.last_state.tcp_pose.position - home.position  # type: ignore[union-attr]
    assert np.linalg.norm(moved) < 1e-3, moved  # before: 36 mm toward b's +3 cm
    assert inbox.commander == pub_a.source and inbox.foreign == 25 and inbox.claims_refused == 1
    wire = node._wire(node.controller.diagnostics(), node.now())
    assert wire.faults & Fault.MULTIPLE_SOURCES and not wire.holding
    status, detail = node.health_status()
    assert status == Status.DEGRADED and "other sources" in detail
    assert node.counters()["command.foreign_targets"] == 25

    # a releases: b's next target is the first after idle, and moves the arm
    cmd_a.put(CommandClaim(CommandKind.RELEASE, 0.0, "a"))
    assert wait_for(lambda: inbox.commander == 0, 3.0)
    for _ in range(40):
        n = inbox.latest.n  # type: ignore[union-attr]
        pub_b.put(plus3)
        assert wait_for(lambda n=n: inbox.latest.n > n, 3.0)  # type: ignore[union-attr]
        _run(node, 20)
    assert inbox.commander == pub_b.source and inbox.handovers == 1 and inbox.releases == 1
    x = node.loop.last_state.tcp_pose.position[0] - home.position[0]  # type: ignore[union-attr]
    assert x > 0.02, x

    # a's targets are now the foreign ones; b falls silent past the watchdog: a takes over
    foreign = inbox.foreign
    pub_a.put(ImpedanceTarget(home, 0.0))
    assert wait_for(lambda: inbox.foreign == foreign + 1, 3.0)
    _run(node, 150)  # b silent: the controller holds (stale) ...
    assert node.controller.holding
    time.sleep(TIMEOUT + 0.05)  # ... and b's command lapses (wall clock)
    n = inbox.latest.n  # type: ignore[union-attr]
    pub_a.put(ImpedanceTarget(Pose(home.position + np.array([0.02, 0.0, 0.0]), home.quaternion), 0.0))
    assert wait_for(lambda: inbox.latest.n > n, 3.0)  # type: ignore[union-attr]
    assert inbox.commander == pub_a.source and inbox.handovers == 2
    _run(node, 5)
    assert not node.controller.holding  # within the jump limit of the held pose: tracking again


def test_every_safety_counter_is_in_health(ctrl: tuple[ControllerNode, Node], monkeypatch: pytest.MonkeyPatch) -> None:
    from impact_hal.control import SafetyCounters

    node, _ = ctrl
    names = [f.name for f in dataclasses.fields(SafetyCounters)]
    ones = SafetyCounters(**{n: i + 1 for i, n in enumerate(names)})
    monkeypatch.setattr(type(node.controller), "counters", property(lambda self: ones))
    out = node.counters()
    assert {f"control.{n}": i + 1 for i, n in enumerate(names)}.items() <= out.items()
    assert out["control.targets_rejected"] == ones.targets_rejected
