"""`impact up --summary-json`: every node's run summary in one file when the graph ends, however it
ends (a done node, SIGINT), and a summary path that cannot be written refused before anything runs."""

from __future__ import annotations

import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from test_nodes_util import MOCK, node_env

from impact_hal.nodes import common

# A small real graph: the controller on the mock backend (realtime, cameras at 5 fps), the demo
# operator commanding it, a bare transport node (no summary of its own) and optionally a monitor.
CONTROLLER = """
[[node]]
name = "controller"
module = "impact_hal.nodes.controller"
args = ["--config", "{mock}", "--camera-fps", "5", "--sim-seconds", "{sim}", "--progress", "0"]
exit_graph_on_done = true
"""
TELEOP = """
[[node]]
name = "teleop"
module = "impact_hal.nodes.teleop"
args = ["--config", "{mock}", "--operator", "demo", "--rate", "50"]
"""
BARE = """
[[node]]
name = "bare"
module = "impact_hal.transport"
args = ["--name", "bare"]
required = false
"""
MONITOR = """
[[node]]
name = "monitor"
module = "impact_hal.nodes.monitor"
args = ["--config", "{mock}", "--save", "{rrd}"]
required = false
"""


def _graph(tmp_path: Path, sim: float, monitor: bool) -> Path:
    body = CONTROLLER + TELEOP + BARE + (MONITOR if monitor else "")
    body = body.format(mock=MOCK, sim=sim, rrd=tmp_path / "run.rrd")
    path = tmp_path / "graph.toml"
    path.write_text('[graph]\nname = "summary_t"\nrobot = "panda"\ngrace = 20.0\n' + body)
    return path


def _up(path: Path, summary: Path | str, port: int) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "impact_hal.cli", "up", str(path), "--zenoh-port", str(port)]
    cmd += ["--summary-json", str(summary), "--no-status"]
    return subprocess.Popen(cmd, env=node_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_controller(c: dict[str, Any]) -> None:
    """The controller's tick timing, latency split and camera counters."""
    assert c["exit"] == 0 and c["returncode"] == 0 and c["ticks"] > 0
    p50, p99, top = c["tick_p50_us"], c["tick_p99_us"], c["tick_max_us"]
    assert all(_number(x) for x in (p50, p99, top)), (p50, p99, top)
    assert 0.0 < p50 <= p99 <= top
    lat = c["latency"]
    assert set(lat) == set(common.TargetLatency.SPLITS)
    for split in lat.values():
        assert split["n"] > 0, lat  # the demo operator's targets reached the loop
        assert split["p50_us"] <= split["p99_us"] <= split["max_us"], lat
    # received -> taken is a wait for the next tick (realtime, 1 ms period): short, and never negative
    assert 0.0 <= lat["received_to_taken"]["p50_us"] < 50_000.0, lat
    assert lat["publish_to_torque"]["n"] == lat["publish_to_received"]["n"]
    cam = c["camera"]
    assert cam["errors"] == 0 and cam["frames_sent"] > 0, cam
    assert c["state"]["sent"] > 0 and c["transport"]["target"]["accepted"] > 0


def _check_subscriber(s: dict[str, Any]) -> None:
    lost = s["state"]["lost"]
    assert isinstance(lost, int) and not isinstance(lost, bool) and lost >= 0
    assert s["state"]["received"] > 0 and s["exit"] == 0


def test_a_graph_that_ends_by_itself_writes_every_nodes_summary(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    rerun = pytest.importorskip("rerun")  # the monitor node draws with rerun (optional [viz] dependency)
    assert rerun is not None
    from impact_hal.transport.session import free_port

    out = tmp_path / "deep" / "summary.json"  # its folder is created
    proc = _up(_graph(tmp_path, 3.0, monitor=True), out, free_port())
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-4000:]
    data = json.loads(out.read_text())
    assert set(data) == {"graph", "nodes", "exit"} and data["exit"] == 0
    assert data["graph"]["name"] == "summary_t" and data["graph"]["reason"] == "controller is done"
    assert list(data["nodes"]) == ["controller", "teleop", "bare", "monitor"]
    nodes = data["nodes"]
    _check_controller(nodes["controller"])
    assert nodes["controller"]["sim_s"] == pytest.approx(3.0, abs=0.01)
    for name in ("teleop", "monitor"):
        _check_subscriber(nodes[name])
    assert nodes["monitor"]["camera"]["frames_received"] > 0 and nodes["monitor"]["drawn"]["state"] > 0
    assert nodes["teleop"]["transport"]["target"]["sent"] > 0
    # the bare transport node has no run_node: reported missing, with why and its status
    assert "without writing one" in nodes["bare"]["missing"] and nodes["bare"]["returncode"] == 0
    assert f"summary written to {out}" in err
    assert not list(tmp_path.glob("deep/.*.tmp"))  # written atomically


def test_a_graph_stopped_by_sigint_still_writes_the_summary(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.transport.session import free_port

    out = tmp_path / "summary.json"
    proc = _up(_graph(tmp_path, 0.0, monitor=False), out, free_port())  # sim 0: runs until stopped
    try:
        assert proc.stderr is not None
        lines: list[str] = []
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:  # until the demo operator's targets move the arm
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "teleop" in line and "START" in line.upper():
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)  # what Ctrl-C sends
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = "".join(lines) + err
    assert proc.returncode == 0, text[-4000:]
    data = json.loads(out.read_text())
    assert data["exit"] == 0 and data["graph"]["reason"] == "SIGINT received"
    assert set(data["nodes"]) == {"controller", "teleop", "bare"}
    _check_controller(data["nodes"]["controller"])
    _check_subscriber(data["nodes"]["teleop"])


def test_a_failing_node_is_in_the_summary_with_its_exit(tmp_path: Path) -> None:
    """A required node that dies (here: a bad option, exit 2 at its start) ends the graph with 1;
    the summary still lists every node, the failed one with its error."""
    pytest.importorskip("zenoh")
    from dataclasses import replace

    from impact_hal.nodes.graph import Graph, load_graph
    from impact_hal.transport.session import free_port

    bad = '[[node]]\nname = "teleop"\nmodule = "impact_hal.nodes.teleop"\n'
    bad += 'args = ["--config", "{m}", "--operator", "x"]\n'
    path = tmp_path / "graph.toml"
    path.write_text('[graph]\nname = "f"\ngrace = 10.0\n' + BARE + bad.format(m=MOCK))
    spec = load_graph(path)
    spec = replace(spec, transport=replace(spec.transport, port=free_port()))
    out = tmp_path / "s.json"
    status = io.StringIO()
    assert Graph(spec, status=status, env=node_env(), health=False, summary=out).run() == 1
    data = json.loads(out.read_text())
    assert data["exit"] == 1 and "required node teleop exited with status 2" in data["graph"]["reason"]
    teleop = data["nodes"]["teleop"]
    assert teleop["exit"] == 2 and teleop["returncode"] == 2 and "operator" in teleop["error"]
    assert "missing" in data["nodes"]["bare"]


@pytest.mark.parametrize("where", ["a_dir", "under_a_file", "dev_null_dir"])
def test_a_summary_path_that_cannot_be_written_is_one_error_before_anything_starts(tmp_path: Path, where: str) -> None:
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("x")
    bad = {
        "a_dir": tmp_path / "a_dir",
        "under_a_file": tmp_path / "a_file" / "s.json",
        "dev_null_dir": Path(os.devnull) / "s.json",
    }[where]
    marker = tmp_path / "started"
    node = f'[[node]]\nname = "n"\ncommand = ["{{python}}", "-c", "open({str(marker)!r}, \'w\')"]\n'
    path = tmp_path / "graph.toml"
    path.write_text('[graph]\nname = "bad"\n' + node)
    cmd = [sys.executable, "-m", "impact_hal.cli", "up", str(path), "--summary-json", str(bad), "--no-status"]
    proc = subprocess.run(cmd, env=node_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("impact: error: --summary-json "), proc.stderr
    assert "Traceback" not in proc.stderr
    assert not marker.exists()  # no node ran


def test_a_node_refuses_a_bad_summary_path_and_writes_a_good_one(tmp_path: Path) -> None:
    """`--summary` on any node: checked before the node is built; written by `run_node` with the
    common part and the node's own `summary()`."""

    class _Node:
        name, uptime = "probe", 1.25

        def run(self) -> int:
            return 0

        def summary(self) -> dict[str, Any]:
            return {"mine": [1, 2], "nan": float("nan")}

    parser = common.node_parser("probe", None)
    assert common.run_node(parser, ["--summary", str(tmp_path)], lambda a, c: _Node()) == 2
    out = tmp_path / "n.json"
    assert common.run_node(common.node_parser("probe", None), ["--summary", str(out)], lambda a, c: _Node()) == 0
    data = json.loads(out.read_text())
    assert data == {"node": "probe", "exit": 0, "uptime_s": 1.25, "mine": [1, 2], "nan": None}
