"""Property-based and fuzz tests of the wire codec (issue 15, item 6).

Property, for any byte string: `decode` either returns a valid message (a frozen dataclass of
the header's type that passes its own validation when rebuilt field by field, and re-encodes to
an equal message) or raises `DecodeError` with one of its documented reasons. Anything else (any
other exception, a warning raised as an error, a decoded object that fails validation) is a crash.

Inputs: random bytes; random payloads behind a valid header; and mutated valid messages of every
type the codec knows (the golden messages of tests/golden/wire.json, one per type and flag
combination, and hypothesis-generated ones): bit flips, byte overwrites, truncation, extension,
header field changes (magic, version, type, flags, source, seq, stamp, sent_ns, length, reserved),
a rewritten length after a resize, and NaN / inf / huge values injected into float fields.
The default variants take a few seconds; the ``soak`` ones (``make soak``) run many more examples, plus a
deterministic loop of 100k fuzzed messages that counts crashes (must be 0).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import struct
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from _fuzz import quick, soak
from hypothesis import given
from hypothesis import strategies as st
from test_transport_util import any_message, same

from impact_hal.transport import codec
from impact_hal.transport.codec import HEADER_SIZE, MAGIC, TypeId, decode, decode_with_header, encode
from impact_hal.transport.errors import DecodeError

GOLDEN = Path(__file__).parent / "golden" / "wire.json"
HEADER = struct.Struct("<4sBBHIIdQII")
# NaN with other payload bits and the sign bit, infinities, values around the ~1.34e154 limit of
# the codec's sum-of-squares fast check, the largest and smallest doubles, signed zero.
SPECIAL_FLOATS = (
    math.nan,
    -math.nan,
    struct.unpack("<d", struct.pack("<Q", 0x7FF0000000000001))[0],  # a signalling NaN
    struct.unpack("<d", struct.pack("<Q", 0xFFFFFFFFFFFFFFFF))[0],  # NaN, all bits set
    math.inf,
    -math.inf,
    1.7976931348623157e308,
    -1e300,
    1.4e154,
    1.3e154,
    5e-324,
    -0.0,
    2.0,
    -1.0,
)
INTERESTING_U32 = (0, 1, 2, 7, 13, 63, 64, 65, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFE, 0xFFFFFFFF)


def golden_seeds() -> list[tuple[str, bytes]]:
    """(name, bytes) of every golden message: each type and flag combination of the schema."""
    cases = json.loads(GOLDEN.read_text())["cases"]
    return [(name, bytes.fromhex(case["hex"])) for name, case in cases.items()]


SEEDS = golden_seeds()
SEEDS_BY_TYPE: dict[int, list[bytes]] = {}
for _name, _data in SEEDS:
    SEEDS_BY_TYPE.setdefault(_data[5], []).append(_data)
TYPE_IDS = sorted(int(t) for t in TypeId)


# --------------------------------------------------------------------------- the property


def rebuild(obj: Any) -> Any:
    """The same object built again through its constructors (every nested `__post_init__` runs)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        kw = {f.name: rebuild(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
        return type(obj)(**kw)
    if isinstance(obj, tuple):
        return tuple(rebuild(x) for x in obj)
    return obj


def check_valid(data: bytes, msg: object) -> None:
    """A decoded message must be a frozen dataclass of the header's type that validates and round-trips."""
    cls = type(msg)
    assert dataclasses.is_dataclass(msg), f"decode returned a {cls.__name__}, not a message dataclass"
    assert cls.__dataclass_params__.frozen, f"{cls.__name__} is not frozen"  # type: ignore[attr-defined]
    assert int(codec.type_id_of(cls)) == data[5], f"header type {data[5]} decoded as {cls.__name__}"
    rebuilt = rebuild(msg)  # raises ValidationError if the decoder let an invalid value through
    assert same(rebuilt, msg), f"{cls.__name__} changed when rebuilt"
    _, _, _, flags, source, seq, _, sent_ns, _, _ = HEADER.unpack_from(data, 0)
    header, again = decode_with_header(data, cls)
    assert (header.flags, header.source, header.seq, header.sent_ns) == (flags, source, seq, sent_ns)
    assert same(again, msg)
    assert same(decode(encode(msg, seq=seq, source=source, sent_ns=sent_ns)), msg)  # type: ignore[arg-type]


def outcome(data: bytes) -> str:
    """``"ok"`` or the `DecodeError` reason; any other exception (or an invalid result) propagates."""
    try:
        msg = decode(data)
    except DecodeError as exc:
        reason = exc.reason
    else:
        check_valid(data, msg)
        return "ok"
    assert reason in DecodeError.REASONS, f"undocumented reason {reason!r}"
    return reason


def assert_never_crashes(data: bytes) -> str:
    """`outcome`, with any other exception reported as a crash together with the input."""
    try:
        return outcome(data)
    except AssertionError:
        raise
    except BaseException as exc:  # the property: nothing but DecodeError may escape
        pytest.fail(f"decode crashed with {type(exc).__name__}: {exc}\ninput ({len(data)} bytes): {data.hex()}")


# --------------------------------------------------------------------------- mutations

Pick = Callable[[int, int], int]  # an integer in [lo, hi], inclusive: hypothesis' draw or a seeded RNG


def _set_header(data: bytearray, pick: Pick) -> None:
    field = pick(0, 9)
    if field == 0:  # magic
        data[0:4] = bytes(pick(0, 255) for _ in range(4))
    elif field == 1:  # version
        data[4] = pick(0, 255)
    elif field == 2:  # type: another known type (payload confusion) or any byte
        data[5] = TYPE_IDS[pick(0, len(TYPE_IDS) - 1)] if pick(0, 1) else pick(0, 255)
    elif field == 3:  # flags: one bit or any value
        struct.pack_into("<H", data, 6, (1 << pick(0, 15)) if pick(0, 1) else pick(0, 0xFFFF))
    elif field in (4, 5):  # source, seq
        struct.pack_into("<I", data, 8 if field == 4 else 12, INTERESTING_U32[pick(0, len(INTERESTING_U32) - 1)])
    elif field == 6:  # stamp
        struct.pack_into("<d", data, 16, SPECIAL_FLOATS[pick(0, len(SPECIAL_FLOATS) - 1)])
    elif field == 7:  # sent_ns
        struct.pack_into("<Q", data, 24, pick(0, 2**64 - 1))
    elif field == 8:  # length: off by a little, or anything
        length = struct.unpack_from("<I", data, 32)[0]
        new = length + pick(-16, 16) if pick(0, 1) else INTERESTING_U32[pick(0, len(INTERESTING_U32) - 1)]
        struct.pack_into("<I", data, 32, new & 0xFFFFFFFF)
    else:  # reserved
        struct.pack_into("<I", data, 36, pick(1, 0xFFFFFFFF))


def _fix_length(data: bytearray) -> None:
    if len(data) >= HEADER_SIZE:
        struct.pack_into("<I", data, 32, len(data) - HEADER_SIZE)


def mutate(seed: bytes, pick: Pick, n_ops: int) -> bytes:
    """`seed` after `n_ops` random mutations; header fields and the length word stay reachable."""
    data = bytearray(seed)
    for _ in range(n_ops):
        op = pick(0, 8)
        if op == 0 and data:  # bit flip
            i = pick(0, len(data) - 1)
            data[i] ^= 1 << pick(0, 7)
        elif op == 1 and data:  # byte overwrite
            data[pick(0, len(data) - 1)] = pick(0, 255)
        elif op == 2:  # truncate (maybe keeping the length word consistent)
            del data[pick(0, len(data)) :]
            if pick(0, 1):
                _fix_length(data)
        elif op == 3:  # extend (maybe keeping the length word consistent)
            data += bytes(pick(0, 255) for _ in range(pick(1, 64)))
            if pick(0, 1):
                _fix_length(data)
        elif op == 4 and len(data) >= HEADER_SIZE:  # one header field
            _set_header(data, pick)
        elif op in (5, 6) and len(data) >= HEADER_SIZE + 8:  # NaN/inf/huge into a float field (8-aligned)
            k = pick(0, (len(data) - HEADER_SIZE) // 8 - 1)
            struct.pack_into("<d", data, HEADER_SIZE + 8 * k, SPECIAL_FLOATS[pick(0, len(SPECIAL_FLOATS) - 1)])
        elif op == 7 and len(data) >= HEADER_SIZE + 4:  # a count word (dof, sizes) at a payload offset
            off = HEADER_SIZE + 4 * pick(0, min(3, (len(data) - HEADER_SIZE) // 4 - 1))
            struct.pack_into("<I", data, off, INTERESTING_U32[pick(0, len(INTERESTING_U32) - 1)])
        elif op == 8 and len(data) >= HEADER_SIZE + 1:  # a float of the payload at any (unaligned) offset
            off = pick(HEADER_SIZE, max(HEADER_SIZE, len(data) - 8))
            if off + 8 <= len(data):
                struct.pack_into("<d", data, off, SPECIAL_FLOATS[pick(0, len(SPECIAL_FLOATS) - 1)])
    return bytes(data)


def _draw_pick(draw: st.DrawFn) -> Pick:
    return lambda lo, hi: draw(st.integers(lo, hi))


@st.composite
def mutated_golden(draw: st.DrawFn, type_id: int | None = None) -> bytes:
    if type_id is None:
        pool = [d for _, d in SEEDS]
    else:  # a type without a golden message (test_every_message_type_has_a_golden_seed flags it): its header
        pool = SEEDS_BY_TYPE.get(type_id) or [HEADER.pack(MAGIC, 1, type_id, 0, 1, 0, 0.0, 0, 16, 0) + bytes(16)]
    return mutate(draw(st.sampled_from(pool)), _draw_pick(draw), draw(st.integers(1, 5)))


@st.composite
def mutated_generated(draw: st.DrawFn) -> bytes:
    data = encode(draw(any_message), seq=draw(st.integers(0, 2**32 - 1)), source=draw(st.integers(0, 2**32 - 1)))
    return mutate(data, _draw_pick(draw), draw(st.integers(1, 5)))


@st.composite
def valid_header_random_payload(draw: st.DrawFn) -> bytes:
    type_id = draw(st.sampled_from(TYPE_IDS))
    flags = draw(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7])) if draw(st.booleans()) else draw(st.integers(0, 0xFFFF))
    payload = draw(st.binary(max_size=700))
    return HEADER.pack(MAGIC, 1, type_id, flags, 1, 0, 0.0, 0, len(payload), 0) + payload


# --------------------------------------------------------------------------- sanity of the corpus


def test_every_message_type_has_a_golden_seed() -> None:
    """The mutation fuzzing starts from a valid message of every type the codec knows."""
    missing = sorted(set(TYPE_IDS) - set(SEEDS_BY_TYPE))
    assert not missing, f"no golden message for type ids {missing}: regenerate tests/golden/wire.json"


@pytest.mark.parametrize(("name", "data"), SEEDS, ids=[n for n, _ in SEEDS])
def test_golden_seeds_are_valid(name: str, data: bytes) -> None:
    assert outcome(data) == "ok"


def test_the_property_catches_an_invalid_decoded_message() -> None:
    """A decoder that let NaN through would fail `check_valid`: the property can fail."""
    wrench = next(d for n, d in SEEDS if n == "wrench")
    msg = decode(wrench)
    object.__setattr__(msg, "stamp", math.nan)  # what a lax decoder would return
    with pytest.raises(ValueError, match="stamp"):
        check_valid(wrench, msg)


def test_mutations_reach_every_outcome() -> None:
    """The mutator is not a no-op: over a few thousand mutants every rejection reason and valid
    messages all occur (so the fuzz loop really exercises the decoder's checks)."""
    pick = random.Random(1).randint
    seen = Counter(outcome(mutate(SEEDS[i % len(SEEDS)][1], pick, 1 + i % 3)) for i in range(4000))
    assert set(seen) == {"ok", *DecodeError.REASONS}, seen


# --------------------------------------------------------------------------- hypothesis (short default)


@given(st.binary(max_size=1024))
@quick(300)
def test_random_bytes(data: bytes) -> None:
    assert_never_crashes(data)
    assert_never_crashes(MAGIC + b"\x01" + data)


@given(valid_header_random_payload())
@quick(300)
def test_valid_header_random_payload(data: bytes) -> None:
    assert_never_crashes(data)


@pytest.mark.parametrize("type_id", TYPE_IDS, ids=[TypeId(t).name for t in TYPE_IDS])
@given(data=st.data())
@quick(40)
def test_mutated_golden_message_of_each_type(type_id: int, data: st.DataObject) -> None:
    assert_never_crashes(data.draw(mutated_golden(type_id)))


@given(mutated_generated())
@quick(150)
def test_mutated_generated_messages(data: bytes) -> None:
    assert_never_crashes(data)


# --------------------------------------------------------------------------- soaks (make soak)


@pytest.mark.soak
@given(st.one_of(st.binary(max_size=4096), valid_header_random_payload(), mutated_golden(), mutated_generated()))
@soak(3_000)
def test_soak_every_strategy(data: bytes) -> None:
    assert_never_crashes(data)


def fuzz_loop(n: int, seed: int) -> tuple[Counter[str], list[str]]:
    """`n` fuzzed messages (1 in 5 random bytes, the rest mutated golden messages) through decode,
    deterministic in `seed`: the outcome counts and a description of each crash."""
    rng = random.Random(seed)
    pick = rng.randint
    counts: Counter[str] = Counter()
    crashes: list[str] = []
    for i in range(n):
        if i % 5 == 0:
            data = rng.randbytes(rng.randint(0, 600))
            if i % 10 == 0:
                data = MAGIC + b"\x01" + data
        else:
            data = mutate(SEEDS[rng.randrange(len(SEEDS))][1], pick, rng.randint(1, 5))
        try:
            counts[outcome(data)] += 1
        except BaseException as exc:  # counted: the test asserts there are none
            counts["crash"] += 1
            if len(crashes) < 10:
                crashes.append(f"{type(exc).__name__}: {exc} <- {data.hex()}")
    return counts, crashes


def test_fuzz_loop_short() -> None:
    counts, crashes = fuzz_loop(3000, seed=15)
    assert counts["crash"] == 0, crashes
    assert counts["ok"] > 0 and sum(counts.values()) == 3000


@pytest.mark.soak
def test_fuzz_loop_100k_messages_no_crash() -> None:
    counts, crashes = fuzz_loop(100_000, seed=2026)
    print(f"\n100k fuzzed messages: {dict(counts)}")
    assert counts["crash"] == 0, crashes
    assert sum(counts.values()) == 100_000
