"""Teleop benchmark: the WebXR page's page-to-target latency and its camera panel's frame rate.

``impact bench teleop [--seconds 20] [--backend mock|mujoco] [--rate 72] [--shim-fps 72] [--json]``

The real graph on loopback, each part its own process: the controller node (realtime, the
``mock`` backend by default: the latency under test is the teleop path's, not the physics'; its
wrist camera 240x320 at 30 fps), ``impact teleop vr`` (the teleop node at `--rate` Hz, wall-paced,
and the page feed), and the page in Debian's chromium (playwright) with the scripted WebXR
runtime of the tests (`impact_hal.teleop.webxr.shim_script`) playing a controller at
`--shim-fps` frames per second, clutch held, camera panel shown. This process listens to
``target``.

**Page-to-target latency.** The shim sweeps the trigger through 100 values, one per XR frame
(`sweepTrigger`), so each pose message's gripper command (``width = 0.08 (1 - trigger)``, 0.8 mm
apart, above the mapper's deadband) names the message a target was computed from. The page logs
each message's send time (``performance.timeOrigin + performance.now()``, the system's realtime
clock); this process stamps each target's arrival with ``time.time()``. A message's latency is
its first target's arrival minus its send time: JSON encode and the WebSocket send in chromium,
TLS, the server's validation, the wait for the teleop node's next step (a uniform phase of one
step period: ``step_wait_floor_*``), the clutch mapping, encoding and Zenoh to a subscriber.
Messages that no target came from (read-over by a step that had a newer one) are counted, not
timed. Goal: p99 <= 20 ms.

**The same without the browser** (``client_to_target_*``, `--client-seconds`): a Python
WebSocket client in the page's place sends the same stream (at 0.985 times the rate, so its phase
against the node's steps sweeps instead of locking); what is left is the server, the step wait and
the transport, so the difference to ``page_to_target_*`` is the browser's share.

**Camera fps.** Frames the page decoded and drew, per second of the run (``camera_fps``), the
frame size the page saw, and server send -> drawn latency. Goal: >= 15 fps at 240x320.

The 1-minute load average at the start and the end is in the result: other processes on the
same cores set the tail (a browser, two Python nodes and a controller share them).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from impact_hal.errors import ImpactError

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = Path(os.environ.get("IMPACT_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--use-gl=angle", "--enable-unsafe-swiftshader", "--no-sandbox"]
SWEEP = 100  # trigger values: a message's gripper command names it within SWEEP messages
MAX_WIDTH = 0.08  # ClutchConfig.max_width
CLIENT_RATE_FACTOR = 0.985
CONFIG = """
robot = "panda"
[backend]
name = "{backend}"
scene = "empty"
seed = 0
[cameras.wrist]
height = 240
width = 320
fps = 30.0
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=20.0, help="s of streaming measured (default 20)")
    parser.add_argument("--backend", choices=("mock", "mujoco"), default="mock", help="controller backend")
    parser.add_argument("--rate", type=float, default=72.0, help="teleop node rate, Hz (default 72)")
    parser.add_argument("--shim-fps", type=float, default=72.0, help="XR frames per second of the page (72)")
    parser.add_argument(
        "--client-seconds",
        type=float,
        default=10.0,
        help="then a Python WebSocket client in the browser's place for this long (0: none; default 10)",
    )


def _pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 2) if values else float("nan")


def _until(fn: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.05)
    raise ImpactError(f"bench teleop: timed out after {timeout:.0f} s waiting for {what}")


def match_latencies(sent: list[list[float]], arrivals: list[tuple[float, float]]) -> tuple[list[float], int]:
    """Latency (ms) of each pose message a target came from, and how many messages none came from.

    `sent`: [send time (s), trigger] per message, in order; `arrivals`: (arrival time (s), gripper
    width) per target, in order. A target names its message by the trigger value (`SWEEP`
    values); its message is the newest one with that value sent before it arrived."""
    latencies: list[float] = []
    used: set[int] = set()
    last_by_value: dict[int, int] = {}
    i = 0
    for arrival, width in arrivals:
        while i < len(sent) and sent[i][0] <= arrival:
            last_by_value[round(sent[i][1] * SWEEP)] = i
            i += 1
        k = round(SWEEP * (1.0 - width / MAX_WIDTH)) % SWEEP
        j = last_by_value.get(k)
        if j is None or j in used:
            continue  # a repeat of a message already timed, or a target from before the sweep
        used.add(j)
        latencies.append(1e3 * (arrival - sent[j][0]))
    return latencies, max(len(sent) - len(used), 0)


def _python_client(port: int, args: argparse.Namespace) -> tuple[list[list[float]], float, float]:
    """The same stream from a Python client over TLS (no browser): [send time, trigger] per message."""
    import json
    import ssl

    from websockets.sync.client import connect

    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    sent: list[list[float]] = []
    # 1.5 % slower than the page's rate: against the node's step clock the phase then sweeps a whole
    # period about once a second, as a headset's free-running clock does (equal rates would lock it)
    period = 1.0 / (CLIENT_RATE_FACTOR * args.shim_fps)
    with connect(f"wss://127.0.0.1:{port}/ws/pose?token=bench", ssl=ctx, compression=None) as ws:
        base = {"position": [0.2, 1.1, -0.3], "orientation": [0.0, 0.0, 0.0, 1.0], "clutch": True}
        for _ in range(int(0.5 * args.shim_fps)):  # engage first
            ws.send(json.dumps(base | {"stamp": time.time(), "trigger": 0.0, "retain": False, "discard": False}))
            time.sleep(period)
        t_start = time.time()
        deadline, k = time.monotonic(), 0
        while time.time() - t_start < args.client_seconds:
            trigger = (k % SWEEP) / SWEEP
            now = time.time()
            ws.send(json.dumps(base | {"stamp": now, "trigger": trigger, "retain": False, "discard": False}))
            sent.append([now, trigger])
            k += 1
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))
        t_end = time.time()
        time.sleep(0.2)  # the last targets
    return sent, t_start, t_end + 0.2


def run(args: argparse.Namespace) -> dict[str, Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise ImpactError("bench teleop needs playwright (pip install playwright) and chromium") from None
    if not CHROMIUM.is_file():
        raise ImpactError(f"bench teleop needs chromium: no {CHROMIUM} (apt install chromium, or set IMPACT_CHROMIUM)")
    if shutil.which("openssl") is None:
        raise ImpactError("bench teleop: the page's certificate is made with openssl, which is not installed")
    from impact_hal.teleop.webxr import shim_script
    from impact_hal.transport import keys
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port
    from impact_hal.types import ImpedanceTarget

    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="impact-bench-teleop-") as tmp_name:
        tmp = Path(tmp_name)
        cfg = tmp / "bench.toml"
        cfg.write_text(CONFIG.format(backend=args.backend))
        zport, wport = free_port(), free_port()
        env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", XDG_CONFIG_HOME=str(tmp / "xdg"))
        common = ["--config", str(cfg), "--zenoh-port", str(zport), "--log-level", "WARNING"]
        logs = [(tmp / f"{n}.log").open("w") for n in ("controller", "teleop")]
        teleop_flags = ["--token", "bench", "--screen", "off", "--rate", str(args.rate), "--episode", "0"]
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "impact_hal.nodes.controller", *common, "--progress", "0"],
                stdout=logs[0],
                stderr=subprocess.STDOUT,
                env=env,
                cwd=REPO,
            ),
            subprocess.Popen(
                [sys.executable, "-m", "impact_hal.cli", "teleop", "vr", *common, "--port", str(wport), *teleop_flags],
                stdout=logs[1],
                stderr=subprocess.STDOUT,
                env=env,
                cwd=REPO,
            ),
        ]
        arrivals: list[tuple[float, float]] = []
        node = Node("bench-teleop", "panda", transport=TransportConfig(port=zport), health_period=None)

        def on_target(t: ImpedanceTarget) -> None:
            if t.gripper is not None:
                arrivals.append((time.time(), t.gripper.width))

        node.subscribe(keys.target("panda"), ImpedanceTarget, on_target)
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True)
                ctx.add_init_script(f"window.__xrShimOptions = {{fps: {args.shim_fps}}};")
                ctx.add_init_script(shim_script())
                page = ctx.new_page()
                logs[1].flush()
                _until(lambda: "open https://" in (tmp / "teleop.log").read_text(), 60.0, "impact teleop vr")
                page.goto(f"https://127.0.0.1:{wport}/?token=bench")
                page.wait_for_function("window.__impact && __impact.feeds > 2 && __impact.frames > 2", timeout=60000)
                page.click("#enter-ar")
                page.wait_for_function("__impact.poseOpen", timeout=20000)
                page.evaluate("__xrShim.set({squeeze: true})")
                _until(lambda: arrivals, 20.0, "the first target")
                time.sleep(1.0)  # engaged, the episode started
                page.evaluate(f"__xrShim.sweepTrigger({SWEEP})")
                time.sleep(0.5)
                t_start, frames0, sent0 = (
                    time.time(),
                    page.evaluate("__impact.frames"),
                    page.evaluate("__impact.sentCount"),
                )
                first = len(arrivals)
                time.sleep(args.seconds)
                t_end, frames1 = time.time(), page.evaluate("__impact.frames")
                sent_count = page.evaluate("__impact.sentCount") - sent0
                sent = page.evaluate(f"__impact.sent.filter(s => s[0] >= {t_start})")
                frame_size = page.evaluate("__impact.frameSize")
                frame_latency = page.evaluate("__impact.frameLatencyMs")
                skipped = page.evaluate("__impact.skipped")
                browser.close()
            client = _python_client(wport, args) if args.client_seconds > 0 else None
        finally:
            node.close()
            for proc in procs:
                proc.terminate()
            for proc in procs:
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
            for f in logs:
                f.close()
    window = [a for a in arrivals[first:] if a[0] <= t_end]
    extra: dict[str, Any] = {}
    if client is not None:
        c_sent, c_start, c_end = client
        c_lat, _ = match_latencies(c_sent, [a for a in arrivals if c_start <= a[0] <= c_end])
        extra = {
            "client_to_target_p50_ms": _pct(c_lat, 50),
            "client_to_target_p99_ms": _pct(c_lat, 99),
            "client_to_target_max_ms": round(max(c_lat), 2) if c_lat else float("nan"),
            "client_to_target_n": len(c_lat),
        }
    latencies, unmatched = match_latencies(sent, window)
    seconds = t_end - t_start
    period_ms = 1e3 / args.rate
    return {
        "backend": args.backend,
        "seconds": round(seconds, 2),
        "rate_hz": args.rate,
        "shim_fps": args.shim_fps,
        "pose_messages_per_s": round(sent_count / seconds, 1),
        "pose_frames_not_sent": skipped,
        "targets_per_s": round(len(window) / seconds, 1),
        "page_to_target_p50_ms": _pct(latencies, 50),
        "page_to_target_p99_ms": _pct(latencies, 99),
        "page_to_target_max_ms": round(max(latencies), 2) if latencies else float("nan"),
        "page_to_target_n": len(latencies),
        "messages_without_own_target": unmatched,
        "step_wait_floor_p50_ms": round(0.5 * period_ms, 2),
        "step_wait_floor_p99_ms": round(0.99 * period_ms, 2),
        "page_to_target_p99_goal_ms": 20.0,
        "camera_fps": round((frames1 - frames0) / seconds, 1),
        "camera_fps_goal": 15.0,
        "camera_frame_size": frame_size,
        "camera_send_to_drawn_p50_ms": _pct(frame_latency, 50),
        "camera_send_to_drawn_p99_ms": _pct(frame_latency, 99),
        **extra,
        "load_avg_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    import json

    parser = argparse.ArgumentParser(prog="bench/teleop.py", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    print(json.dumps(run(parser.parse_args(argv)), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
