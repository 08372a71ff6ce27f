"""Benchmark: cameras out of the control loop (camera nodes, render workers), with the
same-run references they are compared with.

    impact bench cameras --json [--seconds 60] [--record-seconds 20] [--skip-graph] [--skip-record]

- ``graph``: the MuJoCo wipe scene in real time, two 240x320 cameras at ``--fps`` (30), the
  scripted demo operator at 50 Hz, for ``--seconds`` of backend time, run with ``impact up
  --summary-json`` three times: the cameras drawn by a camera node from the controller's scene
  snapshots (``snapshot``; the node at its default background priority), the same with the
  camera node at normal priority (``snapshot_normal_priority``), and drawn in the controller
  process (``inline``, how it was). Per run: the controller's tick p50 / p99 / max, the target
  latency split (p50 / p99 of each leg; ``publish_to_received``: sent -> decoded by the
  controller's subscriber, ``publish_to_taken``: -> taken by the 1 kHz loop, which adds the wait
  for the next tick), frames sent, snapshots dropped by the camera node, the state loss. Beside them,
  in the same run, ``impact bench control``'s in-loop tick p99 (``bench/control.py``: the same
  controller with nothing else in its process), and the ratio.
- ``record``: ``impact record`` of one wipe episode (the whole episode, ~26 s of backend time, or
  ``--record-seconds``; two 240x320 cameras, 50 fps), with the cameras drawn in this process (``render_workers`` 0, the
  reference) and in 1 and 2 render worker processes; the real-time factor of each.

Every figure is measured here and now; nothing is typed in.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
WIPE = REPO / "configs" / "mujoco_wipe.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="backend seconds of each graph run (default 60)")
    parser.add_argument("--fps", type=float, default=30.0, help="frames per second per camera (default 30)")
    parser.add_argument(
        "--record-seconds", type=float, default=0.0, help="backend seconds recorded (default 0: the whole episode)"
    )
    parser.add_argument("--skip-graph", action="store_true", help="leave out the realtime graph runs")
    parser.add_argument("--skip-record", action="store_true", help="leave out the impact record runs")


MODES = {"snapshot": ("snapshot", None), "snapshot_normal_priority": ("snapshot", "normal"), "inline": ("inline", None)}


def _graph(mode: str, seconds: float, fps: float, priority: str | None = None) -> str:
    env = '{ MUJOCO_GL = "egl", PYOPENGL_PLATFORM = "egl" }'
    priority_args = f', "--priority", "{priority}"' if priority else ""
    camera = (
        f"""
[[node]]
name = "camera"
module = "impact_hal.nodes.camera"
args = ["--config", "{WIPE}"{priority_args}]
required = true
env = {env}
"""
        if mode == "snapshot"
        else ""
    )
    return f"""
[graph]
name = "bench_cameras_{mode}"
robot = "panda"
grace = 10.0
{camera}
[[node]]
name = "controller"
module = "impact_hal.nodes.controller"
args = ["--config", "{WIPE}", "--clock", "realtime", "--cameras", "{mode}", "--camera-fps", "{fps}",
        "--sim-seconds", "{seconds}"]
required = true
exit_graph_on_done = true
env = {env}

[[node]]
name = "teleop"
module = "impact_hal.nodes.teleop"
args = ["--config", "{WIPE}", "--operator", "demo", "--rate", "50"]
required = false
"""


def _run_graph(name: str, seconds: float, fps: float, tmp: Path) -> dict[str, Any]:
    mode, priority = MODES[name]
    graph = tmp / f"{name}.toml"
    graph.write_text(_graph(mode, seconds, fps, priority))
    out = tmp / f"{name}.json"
    from impact_hal.transport.session import free_port

    cmd = [sys.executable, "-m", "impact_hal.cli", "up", str(graph), "--zenoh-port", str(free_port()), "--no-status"]
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    t0 = time.perf_counter()
    proc = subprocess.run([*cmd, "--summary-json", str(out)], env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if not out.is_file():
        return {"error": f"impact up exited {proc.returncode} without a summary: {proc.stderr[-800:]}"}
    nodes = json.loads(out.read_text())["nodes"]
    ctrl = nodes.get("controller", {})
    lat = ctrl.get("latency", {})
    row: dict[str, Any] = {
        "exit": proc.returncode,
        "wall_s": round(wall, 1),
        "sim_s": ctrl.get("sim_s"),
        "tick_p50_us": ctrl.get("tick_p50_us"),
        "tick_p99_us": ctrl.get("tick_p99_us"),
        "tick_max_us": ctrl.get("tick_max_us"),
        "overruns": ctrl.get("overruns"),
        "transport_us": {k: {q: v.get(q) for q in ("p50_us", "p99_us", "n")} for k, v in lat.items()},
        "state_lost": ctrl.get("state", {}).get("lost"),
        "controller_camera": ctrl.get("camera"),
        "teleop_state_lost": nodes.get("teleop", {}).get("state", {}).get("lost"),
    }
    if "camera" in nodes:
        cam = nodes["camera"].get("camera", {})
        row["camera_node"] = {
            k: cam.get(k) for k in ("frames_sent", "snapshots", "snapshots_dropped", "frames_dropped", "render")
        }
    return row


def _bench_control(seconds: float) -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location("bench_control", REPO / "bench" / "control.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    res = module.run(parser.parse_args(["--seconds", str(seconds)]))
    return {k: res[k] for k in ("tick_p50_us", "tick_p99_us", "tick_max_us")}


def _run_record(workers: int, seconds: float, tmp: Path) -> dict[str, Any]:
    from impact_hal.config import load_config
    from impact_hal.recording import record

    summary = record(
        load_config(WIPE),
        "wipe",
        "adaptive",
        1,
        out=tmp / f"record_{workers}",
        max_seconds=seconds or None,
        progress=False,
        telemetry=False,
        render_workers=workers,
    )
    return {
        "render_workers": workers,
        "frames": summary.frames,
        "sim_s": summary.sim_seconds,
        "wall_s": summary.wall_seconds,
        "real_time_factor": summary.real_time_factor,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    out: dict[str, Any] = {"cpus": os.cpu_count(), "load_avg_start": [round(x, 2) for x in os.getloadavg()]}
    with tempfile.TemporaryDirectory(prefix="impact-bench-cameras-") as d:
        tmp = Path(d)
        if not args.skip_graph:
            graph = {name: _run_graph(name, args.seconds, args.fps, tmp) for name in MODES}
            ref = _bench_control(min(args.seconds, 10.0))
            out["graph"] = graph
            out["bench_control"] = ref
            p99 = graph["snapshot"].get("tick_p99_us")
            if p99 and ref["tick_p99_us"]:
                out["graph_tick_p99_over_bench_control"] = round(p99 / ref["tick_p99_us"], 2)
        if not args.skip_record:
            rows = [_run_record(w, args.record_seconds, tmp) for w in (0, 1, 2)]
            base = rows[0]["real_time_factor"]
            for r in rows:
                r["speedup"] = round(r["real_time_factor"] / base, 2) if base else None
            out["record"] = rows
    out["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    return out
