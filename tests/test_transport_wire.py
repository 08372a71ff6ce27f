"""A client written from docs/wire.md alone (raw zenoh + struct + numpy, no impact_hal codec)
reads the state a node publishes and sends a target the node decodes."""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from test_transport_util import sample_observation  # noqa: E402

from impact_hal.transport import keys  # noqa: E402
from impact_hal.transport.messages import RobotObservation  # noqa: E402
from impact_hal.transport.node import Node  # noqa: E402
from impact_hal.transport.session import TransportConfig, free_port  # noqa: E402
from impact_hal.types import ImpedanceTarget  # noqa: E402

# ---------------------------------------------------------------- the raw client (docs/wire.md)

HEADER = struct.Struct("<4sBBHIIdQII")
STATE_TYPE, TARGET_TYPE = 10, 9


def raw_session(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def parse_state(b: bytes) -> dict[str, object]:
    magic, ver, typ, flags, _source, seq, stamp, _sent_ns, length, reserved = HEADER.unpack_from(b, 0)
    assert magic == b"IMPH" and ver == 1 and typ == STATE_TYPE and len(b) == 40 + length and reserved == 0
    n, _ = struct.unpack_from("<II", b, 40)
    f = np.frombuffer(b, "<f8", offset=48)
    a = 3 * n
    out: dict[str, object] = {
        "seq": seq,
        "stamp": stamp,
        "q": f[0:n],
        "dq": f[n : 2 * n],
        "tau": f[2 * n : a],
        "position": f[a : a + 3],
        "quaternion": f[a + 3 : a + 7],
        "linear": f[a + 7 : a + 10],
        "angular": f[a + 10 : a + 13],
        "force": f[a + 13 : a + 16],
        "torque": f[a + 16 : a + 19],
        "wrench_stamp": f[a + 19],
    }
    if flags & 1:
        out["gripper"] = f[a + 20 : a + 24]  # width, velocity, force, stamp
        out["object_detected"] = bool(flags & 2)
    return out


def make_target(position, quat_xyzw, *, k_st=None, gripper=None, stamp=0.0, seq=0, source=0x5EED) -> bytes:  # type: ignore[no-untyped-def]
    floats = [*position, *quat_xyzw, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    flags = 0
    if gripper is not None:
        flags |= 1
        floats += list(gripper)
    if k_st is not None:
        flags |= 2
        floats.append(k_st)
    payload = struct.pack(f"<{len(floats)}d", *floats)
    return (
        HEADER.pack(b"IMPH", 1, TARGET_TYPE, flags, source, seq, stamp, time.monotonic_ns(), len(payload), 0) + payload
    )


# ---------------------------------------------------------------- the test


def test_raw_client_reads_state_and_drives_target() -> None:
    port = free_port()
    node = Node("controller", "panda", transport=TransportConfig(port=port))
    client = raw_session(port)
    try:
        targets: list[ImpedanceTarget] = []
        arrived = threading.Event()

        def on_target(t: ImpedanceTarget) -> None:
            targets.append(t)
            arrived.set()

        node.subscribe(keys.target("panda"), ImpedanceTarget, on_target)
        states: list[dict[str, object]] = []
        client.declare_subscriber("impact/panda/state", lambda s: states.append(parse_state(s.payload.to_bytes())))
        pub = node.publisher(keys.state("panda"), RobotObservation)
        obs = sample_observation()
        deadline = time.monotonic() + 5.0
        while not states and time.monotonic() < deadline:
            pub.put(obs)
            time.sleep(0.01)
        assert states, "raw client received no state"
        s = states[-1]
        assert s["stamp"] == obs.stamp
        np.testing.assert_array_equal(s["q"], obs.arm.q)
        np.testing.assert_array_equal(s["dq"], obs.arm.dq)
        np.testing.assert_array_equal(s["tau"], obs.arm.tau)
        np.testing.assert_array_equal(s["position"], obs.arm.tcp_pose.position)
        np.testing.assert_array_equal(s["quaternion"], obs.arm.tcp_pose.quaternion)
        np.testing.assert_array_equal(s["angular"], obs.arm.tcp_twist.angular)
        np.testing.assert_array_equal(s["force"], obs.wrench.force)
        np.testing.assert_array_equal(s["torque"], obs.wrench.torque)
        assert obs.gripper is not None
        np.testing.assert_array_equal(s["gripper"], [0.04, 0.0, 5.0, 1.25])
        assert s["object_detected"] is True

        target_pub = client.declare_publisher("impact/panda/target")
        half = np.sqrt(0.5)
        msg = make_target([0.45, 0.05, 0.30], [half, half, 0.0, 0.0], k_st=650.0, gripper=(0.03, 0.1, 20.0), stamp=7.5)
        deadline = time.monotonic() + 5.0
        while not arrived.is_set() and time.monotonic() < deadline:
            target_pub.put(msg)
            arrived.wait(0.05)
        assert targets, "node decoded no target"
        t = targets[0]
        np.testing.assert_array_equal(t.pose.position, [0.45, 0.05, 0.30])
        np.testing.assert_array_equal(t.pose.quaternion, [half, half, 0.0, 0.0])
        assert t.k_st == 650.0 and t.stamp == 7.5 and t.stiffness is None
        assert t.gripper is not None and (t.gripper.width, t.gripper.speed, t.gripper.force) == (0.03, 0.1, 20.0)
        assert node.stats(keys.target("panda")).dropped_total == 0
    finally:
        client.close()
        node.close()


def make_claim(kind: int, name: bytes = b"client", source: int = 0x5EED) -> bytes:
    """docs/wire.md, CommandClaim (type 14): u8 kind, u8 name length, u16 + u32 reserved, name."""
    payload = struct.pack("<BBHI", kind, len(name), 0, 0) + name
    return HEADER.pack(b"IMPH", 1, 14, 0, source, 0, 0.0, time.monotonic_ns(), len(payload), 0) + payload


def test_raw_claim_and_release_reach_the_commander_inbox() -> None:
    """A claim sent per the page makes its source the commander; another source's raw target is
    then rejected; the release hands command over."""
    from impact_hal.nodes.common import TargetInbox
    from impact_hal.transport.messages import CommandClaim

    port = free_port()
    node = Node("inbox", "wirebot", transport=TransportConfig(port=port), health_period=None)
    inbox = TargetInbox(timeout=5.0)
    node.subscribe(keys.target("wirebot"), ImpedanceTarget, inbox.on_target, with_header=True)
    node.subscribe(keys.command("wirebot"), CommandClaim, inbox.on_command, with_header=True)
    session = raw_session(port)
    try:
        cmd = session.declare_publisher("impact/wirebot/command")
        tgt = session.declare_publisher("impact/wirebot/target")
        deadline = time.monotonic() + 10.0
        while inbox.commander != 0x5EED and time.monotonic() < deadline:
            cmd.put(make_claim(1))
            time.sleep(0.05)
        assert inbox.commander == 0x5EED and inbox.commander_name == "client"
        deadline = time.monotonic() + 5.0
        while inbox.foreign == 0 and time.monotonic() < deadline:
            tgt.put(make_target([0.4, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], source=0xBAD))
            time.sleep(0.02)
        assert inbox.foreign >= 1 and inbox.latest is None
        cmd.put(make_claim(2))
        deadline = time.monotonic() + 5.0
        while inbox.latest is None and time.monotonic() < deadline:
            tgt.put(make_target([0.4, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0], source=0xBAD))
            time.sleep(0.02)
        assert inbox.commander == 0xBAD and inbox.releases == 1 and inbox.latest is not None
    finally:
        session.close()
        node.close()
