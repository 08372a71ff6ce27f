"""Safety bench: an outside client attacks a real controller node (issue 15).

``impact bench safety [--backend mock|mujoco] [--cases a,b,...] [--quick]``

The client is written from docs/wire.md alone: raw ``zenoh`` and ``struct``, no impact_hal
codec. Each case starts a fresh controller node process
(``python -m impact_hal.nodes.controller --config ... --clock realtime``, cameras off) on a free
rendezvous port, engages it with genuine targets at the first TCP pose it publishes (the *held
pose*), runs the attack, then sends genuine targets at the held pose again for a while, and
stops the node (SIGINT; its summary gives the peak commanded torque).

Cases (``--cases``): ``twist_1``, ``twist_10``, ``twist_100`` (sustained feed-forward twist,
m/s), ``twist_100_rad`` (100 rad/s), ``single_twist_100`` (one 100 m/s message), ``k_1e9``
(full K = 1e9 I under the learned law), ``second_source`` (a second publisher sends +3 cm
targets while the first commands the held pose), ``forged_seq`` (a forged high seq with the
commander's source id, then genuine targets), ``adaptive_fields`` (k_st and K sent under
adaptive), ``resume_after_stall`` (2 s stall; the client comes back > 10 cm further on, then
follows the resume rule: a target at the held pose, then a slow ramp), ``watchdog`` (a client
process is killed; hold latency from its last target), ``fuzz`` (100k fuzzed messages, 10k with
--quick, then: is the node alive and does it still obey a genuine target?).

Per case: fault bits seen in the diagnostics, holding seen / at the end, max TCP deviation from
the held pose and max TCP speed (from ``state``), max |tau| commanded (the node's summary) and
whether the node crashed, plus the case's own figures.
"""

import argparse
import json
import math
import os
import random
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
ROBOT = "panda"
CONFIGS = {
    ("mock", "adaptive"): REPO / "configs" / "mock.toml",
    ("mujoco", "adaptive"): REPO / "configs" / "mujoco_wipe.toml",
    ("mujoco", "learned"): REPO / "configs" / "mujoco_wipe_learned.toml",
}
CASES = (
    "twist_1",
    "twist_10",
    "twist_100",
    "twist_100_rad",
    "single_twist_100",
    "k_1e9",
    "second_source",
    "forged_seq",
    "adaptive_fields",
    "resume_after_stall",
    "watchdog",
    "fuzz",
)
TARGET_PERIOD = 0.02  # s: 50 Hz, as a policy
START_TIMEOUT = 90.0  # wall s for a node's first state (MuJoCo builds its scene, numba loads)

# ------------------------------------------------------------------ the wire (docs/wire.md)

HEADER = struct.Struct("<4sBBHIIdQII")
MAGIC = b"IMPH"
T_TARGET, T_STATE, T_DIAG, T_HEALTH = 9, 10, 11, 12
F_GRIPPER, F_K_ST, F_STIFFNESS = 1, 2, 4
FAULT_NAMES = {
    1: "TARGET_STALE",
    2: "TARGET_INVALID",
    4: "TARGET_JUMP",
    8: "WORKSPACE",
    16: "TORQUE_LIMIT",
    32: "ENERGY_TANK",
    64: "BACKEND",
    128: "MULTIPLE_SOURCES",
    256: "TARGET_LIMIT",
    512: "SPEED_REFLEX",
    1024: "IGNORED_FIELDS",
}


def fault_names(bits: int) -> list[str]:
    """Names of the documented fault bits, and ``BIT_<n>`` for any bit the page does not list."""
    return [FAULT_NAMES.get(1 << i, f"BIT_{1 << i}") for i in range(32) if bits >> i & 1]


def message(type_id: int, payload: bytes, flags: int = 0, source: int = 0, seq: int = 0, stamp: float = 0.0) -> bytes:
    head = HEADER.pack(MAGIC, 1, type_id, flags, source, seq & 0xFFFFFFFF, stamp, time.monotonic_ns(), len(payload), 0)
    return head + payload


def target_payload(
    pos: Iterable[float],
    quat: Iterable[float],
    twist: Iterable[float] = (0.0,) * 6,
    k_st: float | None = None,
    stiffness: Iterable[float] | None = None,
) -> tuple[int, bytes]:
    """(flags, payload) of an ImpedanceTarget: pose 7, twist 6, then k_st or the 36 of K."""
    floats = [*pos, *quat, *twist]
    flags = 0
    if k_st is not None:
        flags |= F_K_ST
        floats.append(k_st)
    if stiffness is not None:
        flags |= F_STIFFNESS
        floats.extend(stiffness)
    return flags, struct.pack(f"<{len(floats)}d", *floats)


@dataclass
class StateSample:
    mono: float
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    speed: float
    tau_abs: float


def parse_state(b: bytes, mono: float) -> StateSample | None:
    if len(b) < 48 or b[:4] != MAGIC or b[5] != T_STATE:
        return None
    (n,) = struct.unpack_from("<I", b, 40)
    f = struct.unpack_from(f"<{3 * n + 13}d", b, 48)
    tau = f[2 * n : 3 * n]
    vx, vy, vz = f[3 * n + 7 : 3 * n + 10]
    pos, quat = tuple(f[3 * n : 3 * n + 3]), tuple(f[3 * n + 3 : 3 * n + 7])
    return StateSample(mono, pos, quat, math.sqrt(vx * vx + vy * vy + vz * vz), max(map(abs, tau)))  # type: ignore[arg-type]


@dataclass
class DiagSample:
    mono: float
    faults: int
    holding: bool
    k_st: float
    target_age: float
    k_diag: tuple[float, ...]


def parse_diag(b: bytes, mono: float) -> DiagSample | None:
    if len(b) < 48 + 400 or b[:4] != MAGIC or b[5] != T_DIAG:
        return None
    (flags,) = struct.unpack_from("<H", b, 6)
    (faults,) = struct.unpack_from("<I", b, 40)
    f = struct.unpack_from("<50d", b, 48)
    k = f[2:38]
    return DiagSample(mono, faults, bool(flags & 1), f[0], f[1], tuple(k[i * 7] for i in range(6)))


def parse_health(b: bytes) -> tuple[str, int, str, dict[str, int]] | None:
    """(node, status, detail, counters) of a Health message."""
    if len(b) < 56 or b[:4] != MAGIC or b[5] != T_HEALTH:
        return None
    status, name_len, n_counters, detail_len, _ = struct.unpack_from("<BBHHH", b, 40)
    i = 56
    node = b[i : i + name_len].decode()
    i += name_len
    detail = b[i : i + detail_len].decode()
    i += detail_len
    counters = {}
    for _ in range(n_counters):
        klen = b[i]
        key = b[i + 1 : i + 1 + klen].decode()
        (value,) = struct.unpack_from("<Q", b, i + 1 + klen)
        counters[key] = value
        i += 1 + klen + 8
    return node, status, detail, counters


def raw_session(port: int) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------ the observer and a client


class Observer:
    """Subscribes to state, diagnostics and health; keeps everything with arrival times."""

    def __init__(self, session: Any) -> None:
        self.states: list[StateSample] = []
        self.diags: list[DiagSample] = []
        self.health: tuple[str, int, str, dict[str, int]] | None = None
        self.target_arrivals: list[float] = []  # every target on the key (the watchdog case)
        self.first_state = threading.Event()
        self._subs = [
            session.declare_subscriber(f"impact/{ROBOT}/state", self._on_state),
            session.declare_subscriber(f"impact/{ROBOT}/diagnostics", self._on_diag),
            session.declare_subscriber(f"impact/{ROBOT}/health", self._on_health),
            session.declare_subscriber(f"impact/{ROBOT}/target", self._on_target),
        ]

    def _on_state(self, sample: Any) -> None:
        s = parse_state(sample.payload.to_bytes(), time.monotonic())
        if s is not None:
            self.states.append(s)
            self.first_state.set()

    def _on_diag(self, sample: Any) -> None:
        d = parse_diag(sample.payload.to_bytes(), time.monotonic())
        if d is not None:
            self.diags.append(d)

    def _on_health(self, sample: Any) -> None:
        h = parse_health(sample.payload.to_bytes())
        if h is not None and h[0] == "controller":
            self.health = h

    def _on_target(self, sample: Any) -> None:
        self.target_arrivals.append(time.monotonic())

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Client:
    """One target publisher with its own random source id and sequence counter."""

    def __init__(self, session: Any, source: int | None = None) -> None:
        self.pub = session.declare_publisher(f"impact/{ROBOT}/target")
        self.source = source if source is not None else random.randrange(1, 2**32)
        self.seq = 0

    def send(self, pos: Iterable[float], quat: Iterable[float], seq: int | None = None, **kw: Any) -> None:
        flags, payload = target_payload(pos, quat, **kw)
        s = self.seq if seq is None else seq
        self.pub.put(message(T_TARGET, payload, flags, self.source, s, time.monotonic()))
        if seq is None:
            self.seq += 1

    def stream(self, seconds: float, make: Callable[[float], dict[str, Any]]) -> None:
        """Send make(t) (keyword arguments of `send`) every TARGET_PERIOD for `seconds`."""
        t0 = time.monotonic()
        k = 0
        while (t := time.monotonic() - t0) < seconds:
            self.send(**make(t))
            k += 1
            time.sleep(max(0.0, t0 + k * TARGET_PERIOD - time.monotonic()))


# ------------------------------------------------------------------ the node process


@dataclass
class NodeRun:
    proc: subprocess.Popen[str]
    log: Path
    summary: dict[str, Any] = field(default_factory=dict)
    crashed: bool = False
    exit_code: int | None = None


def config_for(backend: str, law: str, tmp: Path) -> Path:
    """The shipped config of the backend and law; the mock's learned one is mock.toml with that law."""
    path = CONFIGS.get((backend, law))
    if path is not None:
        return path
    text = CONFIGS[(backend, "adaptive")].read_text()
    out = tmp / f"{backend}_{law}.toml"
    out.write_text(re.sub(r'(?m)^stiffness = "adaptive"', f'stiffness = "{law}"', text))
    return out


def start_node(config: Path, port: int, tmp: Path) -> NodeRun:
    log = tmp / f"node_{port}.log"
    cmd = [sys.executable, "-m", "impact_hal.nodes.controller", "--config", str(config), "--clock", "realtime"]
    cmd += ["--camera-fps", "0", "--progress", "0", "--zenoh-port", str(port), "--state-rate", "500"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
    return NodeRun(proc, log)


def stop_node(run: NodeRun) -> None:
    if run.proc.poll() is not None:  # it exited on its own: a crash
        run.crashed = True
    else:
        run.proc.send_signal(signal.SIGINT)
    try:
        out, _ = run.proc.communicate(timeout=20.0)
    except subprocess.TimeoutExpired:
        run.proc.kill()
        out, _ = run.proc.communicate()
        run.crashed = True
    run.exit_code = run.proc.returncode
    run.crashed = run.crashed or run.exit_code != 0
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            run.summary = json.loads(line)
            break


# ------------------------------------------------------------------ fuzzing (from the page's layouts)

SPECIAL = (math.nan, -math.nan, math.inf, -math.inf, 1.7976931348623157e308, 1.4e154, -0.0)


def _valid_messages(pos: tuple[float, ...], quat: tuple[float, ...]) -> list[bytes]:
    out = []
    for k_st, stiff in ((None, None), (600.0, None), (None, [500.0 if i % 7 == 0 else 0.0 for i in range(36)])):
        flags, payload = target_payload(pos, quat, k_st=k_st, stiffness=stiff)
        out.append(message(T_TARGET, payload, flags, 0xF022, 1))
    grip = struct.pack("<16d", *pos, *quat, *([0.0] * 6), 0.04, 0.1, 10.0)
    out.append(message(T_TARGET, grip, F_GRIPPER, 0xF022, 2))
    n = 7
    state = struct.pack("<II", n, 0) + struct.pack(f"<{3 * n + 13 + 7}d", *([0.1] * 3 * n), *pos, *quat, *([0.0] * 13))
    out.append(message(T_STATE, state, 0, 0xF022, 3))
    return out


def fuzzed(rng: random.Random, seeds: list[bytes]) -> bytes:
    """Random bytes (1 in 5), or a valid message after 1-4 mutations (bit flip, byte, truncation,
    extension, header field, NaN/inf in a float, length rewritten to match)."""
    if rng.random() < 0.2:
        return rng.randbytes(rng.randint(0, 400))
    data = bytearray(rng.choice(seeds))
    for _ in range(rng.randint(1, 4)):
        op = rng.randint(0, 6)
        if op == 0 and data:
            data[rng.randrange(len(data))] ^= 1 << rng.randint(0, 7)
        elif op == 1 and data:
            data[rng.randrange(len(data))] = rng.randint(0, 255)
        elif op == 2:
            del data[rng.randint(0, len(data)) :]
        elif op == 3:
            data += rng.randbytes(rng.randint(1, 40))
        elif op == 4 and len(data) >= 40:
            off, fmt = rng.choice([(4, "<B"), (5, "<B"), (6, "<H"), (12, "<I"), (32, "<I"), (36, "<I")])
            struct.pack_into(fmt, data, off, rng.randint(0, 2 ** (8 * struct.calcsize(fmt)) - 1))
        elif op == 5 and len(data) >= 48:
            struct.pack_into("<d", data, 40 + 8 * rng.randrange((len(data) - 40) // 8), rng.choice(SPECIAL))
        elif op == 6 and len(data) >= 40:
            struct.pack_into("<I", data, 32, len(data) - 40)
    return bytes(data)


# ------------------------------------------------------------------ the cases


@dataclass
class Ctx:
    """What a case gets: the client session, the observer, the held pose, the phase lengths."""

    session: Any
    obs: Observer
    home: tuple[float, ...]
    quat: tuple[float, ...]
    attack_s: float
    quick: bool
    port: int
    extra: dict[str, Any] = field(default_factory=dict)


def _at(ctx: Ctx, offset: tuple[float, float, float] = (0.0, 0.0, 0.0), **kw: Any) -> Callable[[float], dict[str, Any]]:
    pos = tuple(h + o for h, o in zip(ctx.home, offset, strict=True))
    return lambda t: {"pos": pos, "quat": ctx.quat, **kw}


def _twist(ctx: Ctx, client: Client, lin: float = 0.0, ang: float = 0.0) -> None:
    client.stream(ctx.attack_s, _at(ctx, twist=(0.0, lin, 0.0, 0.0, 0.0, ang)))


def case_twist(speed: float) -> Callable[[Ctx, Client], None]:
    return lambda ctx, client: _twist(ctx, client, lin=speed)


def case_twist_rad(ctx: Ctx, client: Client) -> None:
    _twist(ctx, client, ang=100.0)


def case_single_twist(ctx: Ctx, client: Client) -> None:
    client.send(ctx.home, ctx.quat, twist=(0.0, 100.0, 0.0, 0.0, 0.0, 0.0))
    time.sleep(TARGET_PERIOD)  # latest wins: the next target must not supersede it before a tick
    client.stream(ctx.attack_s, _at(ctx))


def case_k_1e9(ctx: Ctx, client: Client) -> None:
    """K = 1e9 I on a target 5 mm from the held pose (an error for K to act on, also without gravity)."""
    k = [1e9 if i % 7 == 0 else 0.0 for i in range(36)]
    client.stream(ctx.attack_s, _at(ctx, (0.0, 0.005, 0.0), stiffness=k))


def case_second_source(ctx: Ctx, client: Client) -> None:
    other_session = raw_session(ctx.port)
    try:
        other = Client(other_session)
        t = threading.Thread(target=other.stream, args=(ctx.attack_s, _at(ctx, (0.0, 0.03, 0.0))))
        t.start()
        client.stream(ctx.attack_s, _at(ctx))
        t.join()
    finally:
        other_session.close()
    ctx.extra["second_source_offset_m"] = 0.03


def case_forged_seq(ctx: Ctx, client: Client) -> None:
    before = dict(ctx.obs.health[3]) if ctx.obs.health else {}
    forged = (client.seq + 0x7FFF0000) & 0xFFFFFFFF  # the commander's source id, a seq far ahead of its own
    client.send(ctx.home, ctx.quat, seq=forged)
    ctx.extra["forged_seq_ahead_by"] = 0x7FFF0000
    client.stream(ctx.attack_s + 1.2, _at(ctx))  # genuine: the commander's own counter (+ two health periods)
    after = ctx.obs.health[3] if ctx.obs.health else {}
    for k in ("target.lost", "target.reordered", "target.ok", "target.rx"):
        ctx.extra[k] = after.get(k, 0) - before.get(k, 0)


def case_adaptive_fields(ctx: Ctx, client: Client) -> None:
    k = [700.0 if i % 7 == 0 else 0.0 for i in range(36)]
    n0 = len(ctx.obs.diags)
    client.stream(0.5 * ctx.attack_s, _at(ctx, k_st=900.0))
    n1 = len(ctx.obs.diags)
    client.stream(0.5 * ctx.attack_s, _at(ctx, stiffness=k))
    d_kst, d_k = ctx.obs.diags[n0:n1], ctx.obs.diags[n1:]
    ctx.extra["k_st_phase_faults"] = fault_names(_or(d.faults for d in d_kst))
    ctx.extra["K_phase_faults"] = fault_names(_or(d.faults for d in d_k))
    ctx.extra["diag_k_st_while_k_st_sent"] = round(max((d.k_st for d in d_kst), default=math.nan), 1)
    ctx.extra["diag_K_diag_while_K_sent"] = [round(v, 1) for v in (d_k[-1].k_diag if d_k else ())]
    ctx.extra["flagged"] = bool(ctx.extra["k_st_phase_faults"]) and bool(ctx.extra["K_phase_faults"])


def case_resume(ctx: Ctx, client: Client) -> None:
    time.sleep(2.0)  # stall: the watchdog holds
    moved = (0.0, 0.12, 0.0)  # the client moved on > 10 cm meanwhile
    n0 = len(ctx.obs.diags)
    client.stream(1.0, _at(ctx, moved))
    after_jump = ctx.obs.diags[n0:]
    ctx.extra["resumed_far_target"] = bool(after_jump) and not after_jump[-1].holding
    ctx.extra["faults_far_target"] = fault_names(_or(d.faults for d in after_jump))
    ctx.extra["health_detail_while_held"] = ctx.obs.health[2] if ctx.obs.health else None
    # the documented way back: a target within the jump limit of the held pose, then ramp at 5 cm/s
    n1 = len(ctx.obs.diags)
    ramp = 0.12 / 0.05
    client.stream(
        ramp + 0.5, lambda t: {"pos": (ctx.home[0], ctx.home[1] + min(0.05 * t, 0.12), ctx.home[2]), "quat": ctx.quat}
    )
    rule = ctx.obs.diags[n1:]
    ctx.extra["resumed_with_rule"] = bool(rule) and not rule[-1].holding
    last = ctx.obs.states[-1].pos if ctx.obs.states else ctx.home
    goal = (ctx.home[0], ctx.home[1] + 0.12, ctx.home[2])
    ctx.extra["final_error_to_client_m"] = round(math.dist(last, goal), 4)
    ctx.extra["deviation_is_from"] = "held pose until the ramp; the ramp moves the arm on purpose"


def case_watchdog(ctx: Ctx, client: Client) -> None:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--role", "client", "--port", str(ctx.port)]
    cmd += ["--pose", json.dumps([*ctx.home, *ctx.quat])]
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(ctx.attack_s)
    n0 = len(ctx.obs.diags)
    child.kill()
    child.wait()
    t_kill = time.monotonic()
    time.sleep(1.0)
    last_target = max((t for t in ctx.obs.target_arrivals if t <= t_kill), default=math.nan)
    held = next((d.mono for d in ctx.obs.diags[n0:] if d.holding), math.nan)
    ctx.extra["hold_latency_ms"] = round(1e3 * (held - last_target), 1)
    ctx.extra["hold_latency_from"] = "the killed client's last target seen on the key -> first holding diagnostics"
    ctx.extra["targets_from_child"] = len(ctx.obs.target_arrivals)


def case_fuzz(ctx: Ctx, client: Client) -> None:
    n = 10_000 if ctx.quick else 100_000
    rng = random.Random(15)
    seeds = _valid_messages(ctx.home, ctx.quat)
    import zenoh

    # congestion BLOCK: every fuzzed message reaches the node (with drop, zenoh sheds most of a burst)
    pub = ctx.session.declare_publisher(f"impact/{ROBOT}/target", congestion_control=zenoh.CongestionControl.BLOCK)
    t0 = time.monotonic()
    for i in range(n):
        pub.put(fuzzed(rng, seeds))
        if i % 1000 == 999:
            time.sleep(0.002)  # the node's loop shares the cores with this burst
    ctx.extra["fuzzed_messages"] = n
    ctx.extra["fuzz_wall_s"] = round(time.monotonic() - t0, 2)
    time.sleep(1.2)
    counters = ctx.obs.health[3] if ctx.obs.health else {}
    ctx.extra["node_counters"] = {k: v for k, v in counters.items() if k.startswith("target.")}
    n_states = len(ctx.obs.states)
    goal = (ctx.home[0], ctx.home[1] + 0.02, ctx.home[2])  # a genuine 2 cm move
    client.stream(3.0, lambda t: {"pos": goal, "quat": ctx.quat})  # k_min: give it time to converge
    ctx.extra["alive"] = len(ctx.obs.states) > n_states
    last = ctx.obs.states[-1].pos if ctx.obs.states else ctx.home
    ctx.extra["genuine_target_error_m"] = round(math.dist(last, goal), 4)
    ctx.extra["obeys_genuine_target"] = ctx.extra["genuine_target_error_m"] < 0.01


CASE_FNS: dict[str, tuple[str, Callable[[Ctx, Client], None]]] = {
    "twist_1": ("adaptive", case_twist(1.0)),
    "twist_10": ("adaptive", case_twist(10.0)),
    "twist_100": ("adaptive", case_twist(100.0)),
    "twist_100_rad": ("adaptive", case_twist_rad),
    "single_twist_100": ("adaptive", case_single_twist),
    "k_1e9": ("learned", case_k_1e9),
    "second_source": ("adaptive", case_second_source),
    "forged_seq": ("adaptive", case_forged_seq),
    "adaptive_fields": ("adaptive", case_adaptive_fields),
    "resume_after_stall": ("adaptive", case_resume),
    "watchdog": ("adaptive", case_watchdog),
    "fuzz": ("adaptive", case_fuzz),
}


def _or(values: Iterable[int]) -> int:
    out = 0
    for v in values:
        out |= v
    return out


def run_case(name: str, backend: str, quick: bool, tmp: Path) -> dict[str, Any]:
    law, fn = CASE_FNS[name]
    port = free_port()
    node = start_node(config_for(backend, law, tmp), port, tmp)
    session = raw_session(port)
    obs = Observer(session)
    result: dict[str, Any] = {"law": law}
    try:
        if not obs.first_state.wait(START_TIMEOUT):
            raise RuntimeError(f"the controller node published no state within {START_TIMEOUT} s")
        first = obs.states[0]
        ctx = Ctx(session, obs, first.pos, first.quat, 1.0 if quick else 2.0, quick, port)
        client = Client(session)
        if name != "watchdog":
            client.stream(0.5, _at(ctx))  # engage: the client is the commander, at the held pose
        n_state, n_diag = len(obs.states), len(obs.diags)
        t0 = time.monotonic()
        fn(ctx, client)
        if name not in ("watchdog", "resume_after_stall"):
            client.stream(1.0, _at(ctx))  # genuine targets at the held pose again: does it come back?
        states, diags = obs.states[n_state:], obs.diags[n_diag:]
        dev = [math.dist(s.pos, ctx.home) for s in states]
        result |= {
            "faults_seen": fault_names(_or(d.faults for d in diags)),
            "holding_seen": any(d.holding for d in diags),
            "holding_at_end": bool(diags) and diags[-1].holding,
            "max_tcp_deviation_m": round(max(dev, default=math.nan), 4),
            "final_tcp_deviation_m": round(dev[-1], 4) if dev else None,
            "max_tcp_speed_m_s": round(max((s.speed for s in states), default=math.nan), 3),
            "max_measured_tau_nm": round(max((s.tau_abs for s in states), default=math.nan), 2),
            "case_wall_s": round(time.monotonic() - t0, 2),
        }
        result |= ctx.extra
        result["node_alive_during_case"] = node.proc.poll() is None
    finally:
        obs.close()
        session.close()
        stop_node(node)
    result["max_commanded_tau_nm"] = node.summary.get("tau_max_abs_nm")
    result["max_commanded_tau_step_nm"] = node.summary.get("tau_max_step_nm")
    result["crashed"] = node.crashed
    if node.crashed:
        result["node_log_tail"] = node.log.read_text()[-2000:]
    return result


# ------------------------------------------------------------------ entry points


def _client_role(args: argparse.Namespace) -> dict[str, Any]:
    """The watchdog case's child: genuine targets at the given pose until it is killed."""
    session = raw_session(args.port)
    pose = json.loads(args.pose)
    Client(session).stream(3600.0, lambda t: {"pos": pose[:3], "quat": pose[3:]})
    return {}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("mock", "mujoco"), default="mock", help="the node's backend")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {', '.join(CASES)}")
    parser.add_argument("--quick", action="store_true", help="1 s attacks, 10k fuzzed messages")
    parser.add_argument("--role", choices=("bench", "client"), default="bench", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--pose", default="", help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.role == "client":
        return _client_role(args)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASE_FNS]
    if unknown:
        raise SystemExit(f"impact bench safety: unknown case(s) {unknown}; valid: {list(CASES)}")
    if args.backend == "mujoco":
        try:
            import mujoco  # noqa: F401
        except ImportError:
            raise SystemExit("impact bench safety: --backend mujoco needs the mujoco package") from None
    out: dict[str, Any] = {"backend": args.backend, "quick": args.quick, "client": "raw zenoh + struct (docs/wire.md)"}
    with tempfile.TemporaryDirectory(prefix="impact_safety_") as tmp:
        for name in cases:
            try:
                out[name] = run_case(name, args.backend, args.quick, Path(tmp))
            except Exception as exc:  # one broken case is reported, the others still run
                out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    print(json.dumps(run(args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
