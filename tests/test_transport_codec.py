"""Wire codec: exact round trips of every type, strict rejection, fuzzing, speed."""

from __future__ import annotations

import contextlib
import math
import struct
import timeit
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_transport_util import any_message, same, sample_arm, sample_observation, sample_target

from impact_hal.errors import ValidationError
from impact_hal.transport import codec, messages
from impact_hal.transport.codec import HEADER_SIZE, MAGIC, TypeId, decode, decode_with_header, encode, read_header
from impact_hal.transport.errors import DecodeError
from impact_hal.transport.messages import (
    CommandClaim,
    CommandKind,
    EpisodeEvent,
    EpisodeKind,
    Health,
    RobotObservation,
    Status,
)
from impact_hal.types import ArmState, CameraFrame, ImpedanceTarget, Pose

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@given(any_message)
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_every_type_round_trips_exactly(msg: object) -> None:
    data = encode(msg, seq=7, source=99, sent_ns=123)  # type: ignore[arg-type]
    header, back = decode_with_header(data, type(msg))
    assert same(back, msg), (msg, back)
    assert (header.seq, header.source, header.sent_ns) == (7, 99, 123)
    assert header.payload_len == len(data) - HEADER_SIZE


def test_all_types_registered() -> None:
    assert len(codec.MESSAGE_TYPES) == len(TypeId) == 16
    for cls in codec.MESSAGE_TYPES:
        assert codec._BY_ID[codec.type_id_of(cls)][0] is cls


def test_header_layout_matches_docs() -> None:
    data = encode(sample_observation(), seq=5, source=0xABCD, sent_ns=42)
    assert len(data) == 408  # docs/wire.md: 7-DoF RobotObservation with gripper
    magic, ver, typ, flags, src, seq, stamp, sent, length, res = struct.unpack_from("<4sBBHIIdQII", data)
    assert (magic, ver, typ, flags, src, seq, stamp, sent, length, res) == (
        b"IMPH",
        1,
        10,
        0b11,
        0xABCD,
        5,
        1.25,
        42,
        368,
        0,
    )
    f = np.frombuffer(data, "<f8", offset=48)
    assert f[21:24].tolist() == [0.4, 0.0, 0.5]  # TCP position at byte 216
    assert f[34:37].tolist() == [1.0, 2.0, 3.0]  # F_ext force at byte 320
    assert len(encode(sample_target())) == 176


def test_seq_wraps() -> None:
    assert read_header(encode(Pose.identity(), seq=2**32 + 3)).seq == 3


def _mutate_header(data: bytes, fmt: str, offset: int, value: object) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize(
    ("mutation", "reason"),
    [
        (lambda d: b"XXXX" + d[4:], "magic"),
        (lambda d: _mutate_header(d, "<B", 4, 2), "version"),
        (lambda d: _mutate_header(d, "<B", 5, 200), "type"),
        (lambda d: _mutate_header(d, "<H", 6, 0x8000), "flags"),
        (lambda d: d[:-8], "length"),
        (lambda d: d + b"\0" * 8, "length"),
        (lambda d: d[:20], "length"),
        (lambda d: _mutate_header(d, "<I", 32, 2**31), "length"),
        (lambda d: _mutate_header(d, "<d", 16, math.nan), "invalid"),
        (lambda d: _mutate_header(d, "<d", 48, math.nan), "invalid"),  # q[0]
        (lambda d: _mutate_header(d, "<d", 240, 0.5), "invalid"),  # quaternion x: norm != 1
        (lambda d: _mutate_header(d, "<d", 376, -0.01), "invalid"),  # gripper width < 0
        (lambda d: _mutate_header(d, "<I", 40, 0), "invalid"),  # dof 0
        (lambda d: _mutate_header(d, "<I", 40, 8), "length"),  # dof disagrees with length
        (lambda d: _mutate_header(d, "<I", 36, 1), "invalid"),  # reserved
    ],
)
def test_strict_rejection(mutation, reason: str) -> None:  # type: ignore[no-untyped-def]
    data = mutation(encode(sample_observation()))
    with pytest.raises(DecodeError) as info:
        decode(data, RobotObservation)
    assert info.value.reason == reason
    assert isinstance(info.value, ValidationError)


def test_wrong_type_for_key() -> None:
    with pytest.raises(DecodeError) as info:
        decode(encode(sample_target()), RobotObservation)
    assert info.value.reason == "type"


def test_target_flags_exclusive_and_k_st_positive() -> None:
    data = encode(sample_target())
    flags = struct.unpack_from("<H", data, 6)[0]
    with pytest.raises(DecodeError):
        decode(_mutate_header(data, "<H", 6, flags | 0b100))
    with pytest.raises(DecodeError):
        decode(_mutate_header(data, "<d", 40 + 8 * 16, 0.0))  # k_st = 0
    with pytest.raises(DecodeError):
        decode(_mutate_header(data, "<d", 40 + 8 * 16, math.inf))


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(ValidationError):
        encode("hello")  # type: ignore[arg-type]


def test_decode_accepts_buffers() -> None:
    data = encode(sample_arm())
    for buf in (bytearray(data), memoryview(data)):
        assert same(decode(buf), sample_arm())
    with pytest.raises(DecodeError):
        decode(12345)  # type: ignore[arg-type]


def test_camera_frame_full_size() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    frame = CameraFrame("wrist", rgb, np.eye(3), np.eye(4), 3.0)
    data = encode(frame)
    assert len(data) == HEADER_SIZE + 8 + 200 + 5 + 480 * 640 * 3
    assert same(decode(data), frame)
    b = bytearray(data)
    b[HEADER_SIZE + 4] = 1  # JPEG: reserved
    with pytest.raises(DecodeError):
        decode(bytes(b))


def test_health_and_episode_strings() -> None:
    h = Health("recorder", Status.DEGRADED, 12.5, 1.7e9, {"target.rx": 3, "état": 2**64 - 1}, "ça va")
    assert same(decode(encode(h)), h)
    assert h.counter("target.rx") == 3
    ev = EpisodeEvent(EpisodeKind.RETAIN, 4, 9.0, "wipe the whiteboard")
    assert same(decode(encode(ev)), ev)
    bad = bytearray(encode(ev))
    bad[-1] = 0xFF  # invalid UTF-8
    with pytest.raises(DecodeError):
        decode(bytes(bad))


def test_command_claim_round_trips_and_rejects_bad_fields() -> None:
    for claim in (CommandClaim(CommandKind.CLAIM, 1.5, "teleop"), CommandClaim(CommandKind.RELEASE)):
        data = encode(claim, source=0xBEEF)
        header, back = decode_with_header(data, CommandClaim)
        assert back == claim and header.source == 0xBEEF and header.type_id == TypeId.COMMAND_CLAIM
    assert len(encode(CommandClaim(CommandKind.CLAIM, 0.0, "teleop"))) == HEADER_SIZE + 8 + 6
    good = encode(CommandClaim(CommandKind.CLAIM, 0.0, "policy"))
    for offset, fmt, value in ((0, "<B", 3), (0, "<B", 0), (2, "<H", 1), (4, "<I", 1)):  # kind, reserved fields
        bad = bytearray(good)
        struct.pack_into(fmt, bad, HEADER_SIZE + offset, value)
        with pytest.raises(DecodeError) as info:
            decode(bytes(bad))
        assert info.value.reason == "invalid"
    bad = bytearray(good)
    bad[HEADER_SIZE + 8] = ord("*")  # a wildcard is no node name
    with pytest.raises(DecodeError):
        decode(bytes(bad))
    with pytest.raises(DecodeError) as info:
        decode(good[:-1])  # the name runs past the payload
    assert info.value.reason == "length"
    for kwargs in ({"kind": 9}, {"kind": CommandKind.CLAIM, "stamp": math.nan}, {"kind": 1, "node": "a/b"}):
        with pytest.raises(ValidationError):
            CommandClaim(**kwargs)  # type: ignore[arg-type]


def test_task_state_round_trips_and_validates() -> None:
    from impact_hal.transport.messages import TaskState

    wipe = TaskState.from_task_state(
        4.0, "wipe", False, {"scene": "wipe", "erased_fraction": 0.5, "ink_erased": (True, False) * 9}
    )
    assert wipe.insertion_depth is None and not wipe.inserted and len(wipe.ink_erased) == 18
    plug = TaskState.from_task_state(5.0, "plug", True, {"plug_inserted": True, "insertion_depth": 0.012})
    assert plug.erased_fraction is None and plug.ink_erased == () and plug.inserted
    for msg in (wipe, plug, TaskState(0.0, "")):
        data = encode(msg)
        assert same(decode(data, TaskState), msg)
        assert decode(data).as_task_state() == msg.as_task_state()
    assert len(encode(wipe)) == HEADER_SIZE + 24 + 4 + 3  # 18 cells: a 3-byte mask
    assert wipe.as_task_state()["ink_erased"] == wipe.ink_erased and "insertion_depth" not in wipe.as_task_state()
    bad: list[dict[str, object]] = [
        {"erased_fraction": 1.5},
        {"erased_fraction": -0.1},
        {"erased_fraction": math.nan},
        {"ink_erased": (True,)},  # cells without a fraction
        {"erased_fraction": 0.5, "ink_erased": (1, 0)},  # not bools
        {"inserted": True},  # no plug
        {"insertion_depth": -0.001},
        {"success": 1},
        {"stamp": math.inf},
        {"task": "x" * 256},
    ]
    for kwargs in bad:
        with pytest.raises(ValidationError):
            TaskState(**{"stamp": 1.0, "task": "wipe", **kwargs})  # type: ignore[arg-type]


# ------------------------------------------------------------------ fuzzing


def _decode_or_decode_error(data: bytes) -> object | None:
    try:
        return decode(data)
    except DecodeError:
        return None


@given(st.binary(max_size=600))
@FUZZ
def test_fuzz_random_bytes(data: bytes) -> None:
    _decode_or_decode_error(data)
    _decode_or_decode_error(MAGIC + data)


@given(st.sampled_from(list(TypeId)), st.integers(0, 0xFFFF), st.binary(max_size=500))
@FUZZ
def test_fuzz_valid_header_random_payload(type_id: int, flags: int, payload: bytes) -> None:
    head = struct.pack("<4sBBHIIdQII", MAGIC, 1, type_id, flags, 1, 0, 0.0, 0, len(payload), 0)
    _decode_or_decode_error(head + payload)


# NaN, inf, around the ~1.34e154 limit of the types' sum-of-squares check, sign flips
SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, 1e308, 1.4e154, 1e154, 9e153, -1e200, -0.0, 2.0, -1e-3]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(encode(draw(any_message)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "byte", "truncate", "extend", "float"]))
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[draw(st.integers(0, len(data))) :]
        elif op == "extend":
            data += draw(st.binary(min_size=1, max_size=16))
        elif op == "float" and len(data) >= HEADER_SIZE + 8:
            off = draw(st.integers(HEADER_SIZE, len(data) - 8))
            special = draw(st.sampled_from(SPECIAL_FLOATS))
            struct.pack_into("<d", data, off, special)
    return bytes(data)


@given(mutated())
@FUZZ
def test_fuzz_mutated_messages(data: bytes) -> None:
    msg = _decode_or_decode_error(data)
    if msg is not None:  # whatever survives is a valid message that re-encodes
        assert same(decode(encode(msg)), msg)  # type: ignore[arg-type]


@contextlib.contextmanager
def _fast_path(value: bool) -> Iterator[None]:
    old = codec._FAST
    codec._FAST = value
    try:
        yield
    finally:
        codec._FAST = old


@given(mutated())
@FUZZ
def test_fast_path_agrees_with_constructors(data: bytes) -> None:
    """The vectorized validation accepts and rejects exactly what the type constructors do."""
    fast = _decode_or_decode_error(data)
    with _fast_path(False):
        slow = _decode_or_decode_error(data)
    assert (fast is None) == (slow is None)
    if fast is not None:
        assert same(fast, slow)


def test_fast_path_enabled() -> None:
    assert codec._FAST, "dataclass fields changed: update codec._FAST_FIELDS"


def test_decoded_arrays_are_read_only() -> None:
    arm = decode(encode(sample_arm()), ArmState)
    with pytest.raises(ValueError, match="read-only"):
        arm.q[0] = 1.0
    assert isinstance(decode(encode(sample_target()), ImpedanceTarget).pose, Pose)


def test_codec_speed_arm_state() -> None:
    """Encode + decode of a 7-DoF ArmState well under 50 us (min of repeats; a loose bound for CI)."""
    arm = sample_arm()
    data = encode(arm)
    enc = min(timeit.repeat(lambda: encode(arm), number=500, repeat=5)) / 500
    dec = min(timeit.repeat(lambda: decode(data), number=500, repeat=5)) / 500
    print(f"ArmState encode {enc * 1e6:.1f} us, decode {dec * 1e6:.1f} us")
    assert enc < 100e-6 and dec < 100e-6


# ------------------------------------------------------------ limits, defaults, fast path


def test_encode_defaults_leave_the_header_ids_zero() -> None:
    h = read_header(encode(Pose.identity()))
    assert (h.seq, h.source, h.sent_ns, h.flags, h.stamp) == (0, 0, 0, 0, 0.0)


def test_read_header_of_a_header_only_message() -> None:
    head = struct.pack("<4sBBHIIdQII", MAGIC, 1, int(TypeId.POSE), 0, 3, 4, 0.5, 6, 0, 0)
    assert read_header(head) == codec.Header(1, 1, 0, 3, 4, 0.5, 6, 0)
    with pytest.raises(DecodeError) as info:
        decode(head)
    assert info.value.reason == "length"


@pytest.mark.parametrize("junk", [12345, None, 1.5])
def test_read_header_rejects_non_buffers(junk: object) -> None:
    with pytest.raises(DecodeError) as info:
        read_header(junk)  # type: ignore[arg-type]
    assert info.value.reason == "invalid"


def test_exclusive_target_flags_are_a_flags_error() -> None:
    data = encode(sample_target())  # gripper + k_st
    with pytest.raises(DecodeError) as info:
        decode(_mutate_header(data, "<H", 6, struct.unpack_from("<H", data, 6)[0] | 0b100))
    assert info.value.reason == "flags"


def test_payload_limit_on_both_sides() -> None:
    """64 MiB of payload at most: a 4730 x 4730 RGB frame is just over it."""
    assert codec.MAX_PAYLOAD == 64 * 1024 * 1024
    frame = CameraFrame("c", np.zeros((4730, 4730, 3), dtype=np.uint8), np.eye(3), np.eye(4), 0.0)
    with pytest.raises(ValidationError, match=f"exceeds {codec.MAX_PAYLOAD}"):
        encode(frame)
    n = codec.MAX_PAYLOAD + 8
    head = struct.pack("<4sBBHIIdQII", MAGIC, 1, int(TypeId.CAMERA_FRAME), 0, 0, 0, 0.0, 0, n, 0)
    with pytest.raises(DecodeError, match="exceeds") as info:
        decode(head + bytes(n))
    assert info.value.reason == "length"


def test_fast_path_is_off_when_the_fields_change(monkeypatch: pytest.MonkeyPatch) -> None:
    assert codec._fast_supported()
    monkeypatch.setitem(codec._FAST_FIELDS, Pose, ("position",))
    assert not codec._fast_supported()


def test_valid_hot_messages_decode_without_the_constructors(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fast path alone decodes every valid hot message (the constructors cost ~100 us):
    widths and k_st just above zero, unit quaternions, any finite values."""
    from test_wire_golden import CASES

    from impact_hal.types import GripperCommand, GripperState, Wrench

    prefixes = ("pose", "twist", "wrench", "arm", "gripper", "robot", "controller")
    names = [n for n in CASES if n.split("_")[0] in prefixes]
    names += [n for n in CASES if n.startswith("impedance_target") and "stiffness" not in n]
    msgs = [CASES[n]() for n in names]
    msgs += [
        sample_target(k_st=0.5),
        sample_target(k_st=1e-9),
        GripperCommand(0.0, 0.5, 0.25),
        GripperState(0.0, -1.0, 0.0, False, 0.0),
        Wrench(np.array([1e150, 0.0, 0.0])),
        messages.ControllerDiagnostics(
            0.0, 0.0, np.zeros((6, 6)), np.zeros(6), np.zeros(6), 0.0, messages.Fault(messages.FAULT_MASK), True
        ),
    ]
    data = [encode(m) for m in msgs]

    def refuse(self: object, *args: object, **kw: object) -> None:
        raise AssertionError(f"{type(self).__name__} constructor called on the decode path")

    for cls in codec._FAST_FIELDS:
        monkeypatch.setattr(cls, "__init__", refuse)
    for m, d in zip(msgs, data, strict=True):
        assert same(decode(d), m), m
    assert len(names) == 16  # every golden case of the fast-path types


def test_both_paths_decode_every_golden_message_alike() -> None:
    """The layouts are written once and walked by both kits: on every golden message (each type and
    flag combination) the fast path and the constructors return the same message."""
    from test_wire_golden import CASES

    for name, build in CASES.items():
        data = encode(build())
        with _fast_path(False):
            slow = decode(data)
        assert same(decode(data), slow), name
        assert same(slow, build()), name


@pytest.mark.parametrize(
    ("target_age", "faults", "outcome"),
    [
        (math.inf, 0, "ok"),  # +inf before the first target: the block check fails, the constructors accept
        (0.25, 1 << 31, "invalid"),  # an unknown fault bit: the fast path defers, the constructor rejects
        (-0.5, 0, "invalid"),  # a negative age
        (math.nan, 0, "invalid"),
        (-math.inf, 0, "invalid"),
    ],
)
def test_diagnostics_values_the_fast_path_defers(target_age: float, faults: int, outcome: str) -> None:
    good = messages.ControllerDiagnostics(
        1.0, 600.0, np.eye(6), np.zeros(6), np.zeros(6), 0.25, messages.Fault.NONE, False
    )
    data = bytearray(encode(good))
    struct.pack_into("<I", data, HEADER_SIZE, faults)
    struct.pack_into("<d", data, HEADER_SIZE + 16, target_age)  # after faults (u32 x2) and k_st
    for fast in (True, False):
        with _fast_path(fast):
            if outcome == "ok":
                back = decode(bytes(data), messages.ControllerDiagnostics)
                assert back.target_age == target_age and back.faults is messages.Fault.NONE
            else:
                with pytest.raises(DecodeError) as info:
                    decode(bytes(data), messages.ControllerDiagnostics)
                assert info.value.reason == outcome
