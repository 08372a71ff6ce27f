"""Golden wire bytes: one checked-in message per type and flag combination (tests/golden/wire.json).

Each case encodes to exactly its bytes and decodes back to exactly its fields, so a change of any
wire constant (magic, version, type ids, flag bits, layouts, field order) fails here; clients in
other languages test their codec against the same file (docs/wire.md). A deliberate change of the
schema regenerates the file with

    .venv/bin/python tests/test_wire_golden.py --regenerate

(and bumps `codec.VERSION`, see docs/wire.md).
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import json
import math
import struct
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from impact_hal.errors import ValidationError
from impact_hal.transport.codec import HEADER_SIZE, decode_with_header, encode
from impact_hal.transport.errors import DecodeError
from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    ControllerDiagnostics,
    EpisodeEvent,
    EpisodeKind,
    Fault,
    Health,
    Status,
    TaskState,
)
from impact_hal.transport.messages import RobotObservation as Obs
from impact_hal.types import (
    ArmState,
    CameraFrame,
    GripperCommand,
    GripperState,
    ImpedanceTarget,
    Pose,
    SceneSnapshot,
    TeleopSample,
    Twist,
    Wrench,
)

GOLDEN = Path(__file__).parent / "golden" / "wire.json"
HEADER = {"seq": 7, "source": 0x01020304, "sent_ns": 123456789}  # the header fields every case is encoded with

# The flag bits each type may carry (header bytes 6-7, docs/wire.md); any other bit is rejected.
ALLOWED_FLAGS = {
    "Pose": 0,
    "Twist": 0,
    "Wrench": 0,
    "ArmState": 0,
    "GripperState": 0b1,
    "GripperCommand": 0,
    "CameraFrame": 0,
    "TeleopSample": 0b111,
    "ImpedanceTarget": 0b111,
    "RobotObservation": 0b11,
    "ControllerDiagnostics": 0b1,
    "Health": 0,
    "EpisodeEvent": 0,
    "CommandClaim": 0,
    "TaskState": 0b1111,
    "SceneSnapshot": 0,
}

# Binary-exact values where possible, so every other language reads the same numbers.
Q = [0.5, -0.5, 0.5, 0.5]  # a unit quaternion, every component non-zero
INK = (True, False, True, True, False, False, False, True, False, True, False)  # 11 cells: a 2-byte mask


def _arm() -> ArmState:
    q = np.array([0.0, -0.25, 0.5, -2.0, 0.125, 1.5, 0.75])
    return ArmState(
        q, q * 0.5, q * -4.0, Pose([0.375, -0.0625, 0.5], Q), Twist([0.25, 0.0, -0.5], [0.0, 1.0, 0.0]), 2.25
    )


def _stiffness() -> np.ndarray:
    k = np.diag([800.0, 400.0, 400.0, 30.0, 30.0, 30.0])
    k[0, 1] = k[1, 0] = 16.0
    return k


def _target(gripper: bool, k_st: bool, stiffness: bool) -> ImpedanceTarget:
    return ImpedanceTarget(
        Pose([0.5, 0.125, 0.25], Q),
        3.5,
        Twist([0.0625, -0.125, 0.0], [0.0, 0.0, 0.25]),
        gripper=GripperCommand(0.04, 0.1, 20.0) if gripper else None,
        k_st=650.0 if k_st else None,
        stiffness=_stiffness() if stiffness else None,
    )


def _observation(gripper: bool, detected: bool) -> Obs:
    g = GripperState(0.03125, -0.5, 12.0, detected, 2.0) if gripper else None
    return Obs(_arm(), Wrench([1.0, -2.0, 3.5], [0.25, -0.125, 0.5], 2.125), g)


def _diagnostics(holding: bool) -> ControllerDiagnostics:
    return ControllerDiagnostics(
        4.5,
        600.0,
        _stiffness(),
        np.array([1.0, -2.0, 3.0, 0.5, -0.25, 0.125]),
        np.array([0.01, 0.0, -0.02, 0.0, 0.03, 0.0]),
        target_age=0.25,
        faults=Fault.TARGET_JUMP | Fault.TORQUE_LIMIT if holding else Fault.NONE,
        holding=holding,
    )


def _teleop(clutch: bool, retain: bool, discard: bool) -> TeleopSample:
    return TeleopSample(Pose([0.125, 0.25, -0.375], Q), clutch, 0.75, 1.75, retain=retain, discard=discard)


def _cases() -> dict[str, Callable[[], Any]]:
    cases: dict[str, Callable[[], Any]] = {
        "pose": lambda: Pose([0.5, -0.25, 0.125], Q),
        "twist": lambda: Twist([0.5, -1.0, 0.25], [-0.125, 2.0, 0.0]),
        "wrench": lambda: Wrench([1.0, -2.0, 3.5], [0.25, -0.125, 0.5], 1.5),
        "arm_state": _arm,
        "gripper_state": lambda: GripperState(0.0625, 0.125, 5.0, False, 1.25),
        "gripper_state_object_detected": lambda: GripperState(0.0625, 0.125, 5.0, True, 1.25),
        "gripper_command": lambda: GripperCommand(0.08, 0.1, 40.0),
        "camera_frame": lambda: CameraFrame(
            "wrist",
            np.arange(18, dtype=np.uint8).reshape(2, 3, 3),
            np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]),
            np.array([[1.0, 0.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.25], [0.0, 0.0, 0.0, 1.0]]),
            3.0,
        ),
        "health": lambda: Health(
            "recorder", Status.DEGRADED, 12.5, 5.0, {"target.rx": 3, "frames": 2**40}, "slow disk"
        ),
        "episode_event": lambda: EpisodeEvent(EpisodeKind.RETAIN, 4, 9.0, "wipe the whiteboard"),
        "episode_event_pause": lambda: EpisodeEvent(EpisodeKind.PAUSE, 4, 9.5, "wipe the whiteboard"),
        "episode_event_resume": lambda: EpisodeEvent(EpisodeKind.RESUME, 4, 10.25, "wipe the whiteboard"),
        "task_state": lambda: TaskState(2.5, ""),
        "task_state_ink": lambda: TaskState(2.5, "wipe", False, 0.375, INK),
        "task_state_ink_success": lambda: TaskState(40.0, "wipe", True, 1.0, (True,) * len(INK)),
        "task_state_plug": lambda: TaskState(3.0, "plug", False, None, (), 0.0046875),
        "task_state_plug_inserted_success": lambda: TaskState(30.0, "plug", True, None, (), 0.0125, True),
        "scene_snapshot": lambda: SceneSnapshot(
            12.5, 7, [0.5, -0.25, 0.125, -2.0, 0.0, 1.5, 0.75, 0.03125, 0.03125], [[0.5, 0.0, 0.25, *Q]], INK
        ),
        "scene_snapshot_no_bodies": lambda: SceneSnapshot(0.0, -1, [0.0] * 9, np.zeros((0, 7)), ()),
        "command_claim": lambda: CommandClaim(CommandKind.CLAIM, 6.5, "teleop"),
        "command_release": lambda: CommandClaim(CommandKind.RELEASE, 7.0, ""),
        "controller_diagnostics": lambda: _diagnostics(False),
        "controller_diagnostics_holding": lambda: _diagnostics(True),
        "robot_observation": lambda: _observation(False, False),
        "robot_observation_gripper": lambda: _observation(True, False),
        "robot_observation_gripper_object_detected": lambda: _observation(True, True),
    }
    for bits in itertools.product((False, True), repeat=3):
        suffix = "".join(f"_{n}" for n, b in zip(("clutch", "retain", "discard"), bits, strict=True) if b)
        cases[f"teleop_sample{suffix}"] = lambda bits=bits: _teleop(*bits)
    for g, k, s in itertools.product((False, True), repeat=3):
        if k and s:
            continue  # k_st and stiffness are exclusive
        suffix = "".join(f"_{n}" for n, b in zip(("gripper", "k_st", "stiffness"), (g, k, s), strict=True) if b)
        cases[f"impedance_target{suffix}"] = lambda g=g, k=k, s=s: _target(g, k, s)
    return cases


CASES = _cases()


def fields(msg: Any) -> Any:
    """A message as plain JSON values: what a client in another language should decode."""
    if dataclasses.is_dataclass(msg):
        return {f.name: fields(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, enum.Enum):
        return int(msg.value)
    if isinstance(msg, tuple):
        return [fields(v) for v in msg]
    return msg


def golden_entry(msg: Any) -> dict[str, Any]:
    data = encode(msg, **HEADER)
    flags = struct.unpack_from("<H", data, 6)[0]
    return {"type": type(msg).__name__, "flags": flags, "hex": data.hex(), "message": fields(msg)}


def regenerate() -> None:
    doc = {
        "about": "impact_hal wire schema v1 golden messages (docs/wire.md); regenerate: "
        "python tests/test_wire_golden.py --regenerate",
        "header": HEADER,
        "allowed_flags": ALLOWED_FLAGS,
        "cases": {name: golden_entry(build()) for name, build in CASES.items()},
    }
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")


@pytest.fixture(scope="module")
def golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text())


def test_every_case_is_checked_in(golden: dict[str, Any]) -> None:
    assert sorted(golden["cases"]) == sorted(CASES)
    assert golden["header"] == HEADER and golden["allowed_flags"] == ALLOWED_FLAGS
    covered = {(c["type"], c["flags"]) for c in golden["cases"].values()}
    assert {t for t, _ in covered} == set(ALLOWED_FLAGS)  # every message type
    for c in golden["cases"].values():
        assert c["flags"] & ~ALLOWED_FLAGS[c["type"]] == 0
    assert {f for t, f in covered if t == "TeleopSample"} == set(range(8))
    assert {f for t, f in covered if t == "ImpedanceTarget"} == {0, 1, 2, 3, 4, 5}
    assert {f for t, f in covered if t == "RobotObservation"} == {0, 1, 3}
    assert {f for t, f in covered if t == "TaskState"} == {0, 2, 3, 4, 13}


@pytest.mark.parametrize("name", sorted(CASES))
def test_encodes_to_the_golden_bytes(name: str, golden: dict[str, Any]) -> None:
    entry = golden["cases"][name]
    data = encode(CASES[name](), **HEADER)
    assert data.hex() == entry["hex"], f"{name}: the wire bytes changed (a schema change needs a new VERSION)"


@pytest.mark.parametrize("name", sorted(CASES))
def test_decodes_the_golden_bytes(name: str, golden: dict[str, Any]) -> None:
    entry = golden["cases"][name]
    data = bytes.fromhex(entry["hex"])
    header, msg = decode_with_header(data)
    assert type(msg).__name__ == entry["type"]
    assert fields(msg) == entry["message"]
    assert (header.seq, header.source, header.sent_ns) == (HEADER["seq"], HEADER["source"], HEADER["sent_ns"])
    assert header.flags == entry["flags"] and header.payload_len == len(data) - HEADER_SIZE


@pytest.mark.parametrize("name", sorted(CASES))
def test_unknown_flag_bits_are_rejected(name: str, golden: dict[str, Any]) -> None:
    entry = golden["cases"][name]
    data = bytearray.fromhex(entry["hex"])
    for bit in range(16):
        if ALLOWED_FLAGS[entry["type"]] >> bit & 1:
            continue
        struct.pack_into("<H", data, 6, entry["flags"] | 1 << bit)
        with pytest.raises(DecodeError) as info:
            decode_with_header(bytes(data))
        assert info.value.reason == "flags", (name, bit)


def _rejected(data: bytes | bytearray, reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        decode_with_header(bytes(data))
    assert info.value.reason == reason


def test_reserved_fields_must_be_zero(golden: dict[str, Any]) -> None:
    """Every reserved field of the layouts (docs/wire.md), at its byte offset."""
    offsets = {
        "pose": [(36, "<I")],  # the header's reserved word
        "health": [(HEADER_SIZE + 6, "<H")],
        "episode_event": [(HEADER_SIZE + 1, "<B")],
        "camera_frame": [(HEADER_SIZE + 6, "<H")],
        "arm_state": [(HEADER_SIZE + 4, "<I")],
        "robot_observation": [(HEADER_SIZE + 4, "<I")],
        "controller_diagnostics": [(HEADER_SIZE + 4, "<I")],
        "command_claim": [(HEADER_SIZE + 2, "<H"), (HEADER_SIZE + 4, "<I")],
        "task_state_ink": [(HEADER_SIZE + 3, "<B"), (HEADER_SIZE + 4, "<I")],
    }
    for name, places in offsets.items():
        for offset, fmt in places:
            data = bytearray.fromhex(golden["cases"][name]["hex"])
            struct.pack_into(fmt, data, offset, 1)
            _rejected(data, "invalid")


def test_camera_pixel_encoding_and_sizes(golden: dict[str, Any]) -> None:
    data = bytearray.fromhex(golden["cases"]["camera_frame"]["hex"])
    bad = bytearray(data)
    bad[HEADER_SIZE + 4] = 1  # not rgb8
    _rejected(bad, "invalid")
    for offset in (HEADER_SIZE, HEADER_SIZE + 2):  # height or width 0
        bad = bytearray(data)
        struct.pack_into("<H", bad, offset, 0)
        _rejected(bad, "invalid")


def test_task_state_absent_fields_and_mask_padding_must_be_zero(golden: dict[str, Any]) -> None:
    """A field whose flag is clear is 0 on the wire, and so are the ink mask's unused bits."""
    plug = bytearray.fromhex(golden["cases"]["task_state_plug"]["hex"])
    struct.pack_into("<d", plug, HEADER_SIZE + 8, 0.5)  # an erased fraction without the ink flag
    _rejected(plug, "invalid")
    plug = bytearray.fromhex(golden["cases"]["task_state_plug"]["hex"])
    struct.pack_into("<H", plug, HEADER_SIZE, 3)  # ink cells without the ink flag (and no mask bytes)
    _rejected(plug, "invalid")
    ink = bytearray.fromhex(golden["cases"]["task_state_ink"]["hex"])
    struct.pack_into("<d", ink, HEADER_SIZE + 16, 0.01)  # a depth without the plug flag
    _rejected(ink, "invalid")
    ink = bytearray.fromhex(golden["cases"]["task_state_ink"]["hex"])
    ink[-1] |= 0x80  # bit 15 of the mask: past the 11 cells
    _rejected(ink, "invalid")
    ink = bytearray.fromhex(golden["cases"]["task_state_ink"]["hex"])
    struct.pack_into("<H", ink, 6, golden["cases"]["task_state_ink"]["flags"] | 1 << 3)  # inserted, no plug
    _rejected(ink, "flags")
    ink = bytearray.fromhex(golden["cases"]["task_state_ink"]["hex"])
    assert len(ink) == HEADER_SIZE + 24 + len("wipe") + 2  # 11 cells in 2 bytes
    assert ink[-2:] == bytes([0x8D, 0x02])  # cell i is bit i % 8 of byte i // 8 (LSB first)
    _rejected(ink[:-1], "length")


# ------------------------------------------------------------ the sending side's limits


def test_encode_limits_the_dof() -> None:
    n = 64
    arm = ArmState(np.zeros(n), np.zeros(n), np.zeros(n), Pose.identity(), Twist(), 0.0)
    assert decode_with_header(encode(arm))[1].dof == n
    big = ArmState(np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1), Pose.identity(), Twist(), 0.0)
    with pytest.raises(ValidationError, match="at most 64 joints"):
        encode(big)
    with pytest.raises(ValidationError, match="at most 64 joints"):
        encode(Obs(big, Wrench(), None))
    assert decode_with_header(encode(Obs(arm, Wrench(), None)))[1].arm.dof == n


def test_encode_limits_the_camera_frame() -> None:
    px = np.zeros((1, 1, 3), dtype=np.uint8)
    name = "c" * 255
    frame = CameraFrame(name, px, np.eye(3), np.eye(4), 0.0)
    assert decode_with_header(encode(frame))[1].name == name
    with pytest.raises(ValidationError, match="255"):
        encode(CameraFrame("c" * 256, px, np.eye(3), np.eye(4), 0.0))
    for shape in ((1, 65535, 3), (65535, 1, 3)):  # the largest u16 sizes
        frame = CameraFrame("c", np.zeros(shape, dtype=np.uint8), np.eye(3), np.eye(4), 0.0)
        assert decode_with_header(encode(frame))[1].rgb.shape == shape
    for shape in ((1, 65536, 3), (65536, 1, 3)):
        with pytest.raises(ValidationError, match="u16"):
            encode(CameraFrame("c", np.zeros(shape, dtype=np.uint8), np.eye(3), np.eye(4), 0.0))


# ------------------------------------------------------- slow paths return their message


BIG = 1e154  # each array's sum of squares is finite, the whole float block's overflows


@pytest.mark.parametrize(
    "msg",
    [
        Wrench([BIG, 0.0, 0.0], [BIG, 0.0, 0.0], 1.0),
        Twist([BIG, 0.0, 0.0], [0.0, -BIG, 0.0]),
        ArmState(np.array([BIG, 0.0]), np.array([0.0, BIG]), np.zeros(2), Pose.identity(), Twist(), 0.5),
        GripperState(BIG, BIG, 1.0, True, 0.0),
        GripperCommand(BIG, BIG, 1.0),
        ImpedanceTarget(Pose([BIG, 0.0, 0.0], Q), 0.0, Twist([BIG, 0.0, 0.0], [0.0, 0.0, 0.0]), k_st=5.0),
        Obs(ArmState(np.full(1, BIG), np.full(1, BIG), np.zeros(1), Pose.identity(), Twist(), 0.5), Wrench(), None),
    ],
    ids=lambda m: type(m).__name__,
)
def test_values_the_fast_check_refuses_but_the_types_accept_decode(msg: Any) -> None:
    back = decode_with_header(encode(msg))[1]
    assert fields(back) == fields(msg)


@pytest.mark.parametrize("name", ["pose", "twist", "wrench", "arm_state", "gripper_command", "impedance_target"])
def test_a_nan_anywhere_is_a_decode_error(name: str, golden: dict[str, Any]) -> None:
    data = bytearray.fromhex(golden["cases"][name]["hex"])
    off = 8 if name == "arm_state" else 0
    for i in range(HEADER_SIZE + off, len(data), 8):
        bad = bytearray(data)
        struct.pack_into("<d", bad, i, math.nan)
        _rejected(bad, "invalid")


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit("usage: python tests/test_wire_golden.py --regenerate  (rewrites tests/golden/wire.json)")
    regenerate()
    print(f"wrote {GOLDEN.relative_to(Path.cwd()) if GOLDEN.is_relative_to(Path.cwd()) else GOLDEN}")
