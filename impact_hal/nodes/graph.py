"""``impact up <graph.toml>``: start a graph of node processes, show their health, stop them together.

A graph file::

    [graph]
    name = "wipe_demo"
    robot = "panda"          # whose impact/<robot>/health the status table shows
    grace = 10.0             # s between SIGINT and SIGKILL when stopping

    [graph.transport]        # optional, as a config's [transport]; `--zenoh-port` overrides
    port = 7450

    [[node]]
    name = "controller"      # = the node's --name (the health table matches on it)
    module = "impact_hal.nodes.controller"      # or: command = ["{python}", "script.py"]
    args = ["--config", "{graph_dir}/../mujoco_wipe.toml", "--clock", "lockstep"]
    required = true          # the graph stops (and fails) when it exits
    exit_graph_on_done = false   # true: its exit with status 0 ends the graph successfully
    env = { MUJOCO_GL = "egl" }

In ``args`` and ``command``, ``{python}`` is this interpreter and ``{graph_dir}`` the graph file's
directory; other paths are relative to the working directory. Nodes start in file order, each
in its own process group (a terminal's Ctrl-C reaches only `impact up`, which stops them in
reverse order: SIGINT, then SIGKILL after `grace`), with the transport settings in their
environment (``IMPACT_ZENOH_*``, which override their configs' ``[transport]``). Their output
is prefixed with the node name on stderr; a compact status table (process state + the node's
newest `Health`) is printed on stderr when something changes.

Exit status: 0 when stopped by SIGINT / SIGTERM or when an ``exit_graph_on_done`` node exits 0
(and everything then stopped cleanly); 1 when a required node dies, or a node had to be killed
or failed while stopping, or the summary could not be written; 2 for a bad graph file or a
summary path that cannot be written.

``--summary-json FILE``: each node is given its own summary file in a temporary folder
(``$IMPACT_SUMMARY_FILE``, which `nodes.common.run_node` writes at the node's exit); once every
node has stopped (bounded: SIGKILL after `grace`), however the graph ended, `impact up` writes
one JSON object ``{"graph": {...}, "nodes": {name: summary or {"missing": why}}, "exit": N}``
(docs/processes.md, "Run summaries").
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import IO, Any

from impact_hal.config import read_toml
from impact_hal.console import run_command
from impact_hal.errors import ConfigError
from impact_hal.nodes.common import ENV_SUMMARY, check_summary_path, write_summary
from impact_hal.transport.keys import validate_name
from impact_hal.transport.session import ENV_CONNECT, ENV_LISTEN, ENV_MODE, ENV_PORT, ENV_SECURITY, TransportConfig

__all__ = ["Graph", "GraphSpec", "NodeSpec", "load_graph", "run_up"]

POLL_S = 0.05
STATUS_MIN_S = 1.0  # at most one table per second
HEALTH_STALE_S = 3.0
_NODE_KEYS = {"name", "module", "command", "args", "required", "exit_graph_on_done", "env"}
_GRAPH_KEYS = {"name", "robot", "grace", "transport"}
_CLEAN = {0, -signal.SIGINT, -signal.SIGTERM, 128 + signal.SIGINT, 128 + signal.SIGTERM}


@dataclass(frozen=True)
class NodeSpec:
    """One process of a graph."""

    name: str
    argv: tuple[str, ...]
    required: bool = True
    exit_graph_on_done: bool = False
    env: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class GraphSpec:
    """A parsed graph file."""

    name: str
    nodes: tuple[NodeSpec, ...]
    robot: str = "panda"
    grace: float = 10.0
    transport: TransportConfig = field(default_factory=TransportConfig)
    source: Path | None = None


def _subst(value: Any, where: str, graph_dir: Path) -> str:
    if not isinstance(value, (str, int, float)) or isinstance(value, bool):
        raise ConfigError(f"{where}: expected strings, got {value!r}")
    try:
        return str(value).format(python=sys.executable, graph_dir=str(graph_dir))
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"{where}: bad placeholder in {value!r} ({exc}); use {{python}} or {{graph_dir}}") from None


def _node(table: Any, i: int, graph_dir: Path) -> NodeSpec:
    where = f"[[node]] #{i + 1}"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table")
    unknown = sorted(set(table) - _NODE_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(_NODE_KEYS)}")
    name = table.get("name")
    try:
        validate_name(name, "node name")
    except Exception as exc:
        raise ConfigError(f"{where}: {exc}") from None
    where = f"node {name!r}"
    if ("module" in table) == ("command" in table):
        raise ConfigError(f"{where}: give exactly one of `module` (python -m) or `command` (argv list)")
    args = table.get("args", [])
    if not isinstance(args, list):
        raise ConfigError(f"{where}: args must be a list of strings")
    rest = [_subst(a, f"{where} args", graph_dir) for a in args]
    if "module" in table:
        if not isinstance(table["module"], str) or not table["module"]:
            raise ConfigError(f"{where}: module must be a dotted module name")
        argv = [sys.executable, "-m", table["module"], *rest]
    else:
        cmd = table["command"]
        if not isinstance(cmd, list) or not cmd:
            raise ConfigError(f"{where}: command must be a non-empty list of strings")
        argv = [_subst(c, f"{where} command", graph_dir) for c in cmd] + rest
    flags = {}
    for key, default in (("required", True), ("exit_graph_on_done", False)):
        v = table.get(key, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{where}: {key} must be true or false, got {v!r}")
        flags[key] = v
    env = table.get("env", {})
    if not isinstance(env, Mapping) or not all(isinstance(k, str) and isinstance(v, str) for k, v in env.items()):
        raise ConfigError(f"{where}: env must be a table of strings")
    return NodeSpec(str(name), tuple(argv), flags["required"], flags["exit_graph_on_done"], dict(env))


def parse_graph(data: Mapping[str, Any], source: Path | None = None) -> GraphSpec:
    """Validate a parsed graph document."""
    where = str(source) if source else "graph"
    unknown = sorted(set(data) - {"graph", "node"})
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {unknown}; a graph has [graph] and [[node]] tables")
    head = data.get("graph", {})
    if not isinstance(head, Mapping):
        raise ConfigError(f"{where}: [graph] must be a table")
    bad = sorted(set(head) - _GRAPH_KEYS)
    if bad:
        raise ConfigError(f"{where}: unknown key(s) {bad} in [graph]; valid keys: {sorted(_GRAPH_KEYS)}")
    nodes_raw = data.get("node", [])
    if not isinstance(nodes_raw, list) or not nodes_raw:
        raise ConfigError(f"{where}: a graph needs at least one [[node]]")
    graph_dir = (source.parent if source else Path.cwd()).resolve()
    nodes = tuple(_node(t, i, graph_dir) for i, t in enumerate(nodes_raw))
    names = [n.name for n in nodes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{where}: duplicate node name(s) {dup}")
    grace = head.get("grace", 10.0)
    if isinstance(grace, bool) or not isinstance(grace, (int, float)) or grace < 0:
        raise ConfigError(f"{where}: [graph] grace must be a number of seconds >= 0")
    robot = head.get("robot", "panda")
    try:
        validate_name(robot, "robot name")
    except Exception as exc:
        raise ConfigError(f"{where}: [graph] {exc}") from None
    transport = TransportConfig.from_mapping(head.get("transport", {}), f"{where} [graph.transport]")
    name = str(head.get("name", source.stem if source else "graph"))
    return GraphSpec(name, nodes, robot, float(grace), transport, source)


def load_graph(path: str | Path) -> GraphSpec:
    """Read and validate a graph TOML file."""
    return parse_graph(*read_toml(path, "graph"))


def transport_env(cfg: TransportConfig) -> dict[str, str]:
    """The ``IMPACT_ZENOH_*`` variables that give a child process these transport settings."""
    env = {ENV_MODE: cfg.mode, ENV_PORT: str(cfg.port)}
    if cfg.connect:
        env[ENV_CONNECT] = ",".join(cfg.connect)
    if cfg.listen:
        env[ENV_LISTEN] = ",".join(cfg.listen)
    if cfg.secured:  # TLS, auth and the commanders' access control travel too, or a node would run open
        env[ENV_SECURITY] = json.dumps(cfg.security_table())
    return env


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: SIGTERM the child if `impact up` itself dies (even by SIGKILL)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class _Proc:
    spec: NodeSpec
    popen: subprocess.Popen[bytes]
    started: float
    rc: int | None = None
    handled: bool = False
    killed: bool = False


class Graph:
    """Runs a `GraphSpec` (see the module docstring); `run()` returns the exit status."""

    def __init__(
        self,
        spec: GraphSpec,
        *,
        status: IO[str] | None = None,
        health: bool = True,
        env: Mapping[str, str] | None = None,
        summary: Path | None = None,
    ) -> None:
        self.spec = spec
        self.summary_path = summary  # --summary-json: where `run` writes every node's summary
        self._summary_dir: Path | None = None
        self.out = status if status is not None else sys.stderr
        self._env = dict(os.environ if env is None else env)
        self._procs: list[_Proc] = []
        self._stop = threading.Event()
        self._reason = ""
        self._code = 0
        self._health: dict[str, tuple[Any, float]] = {}
        self._last_table = ""
        self._last_table_t = 0.0
        self._write_lock = threading.Lock()
        self._want_health = health
        self._monitor: Any = None
        self._pumps: list[threading.Thread] = []

    # ------------------------------------------------------------------ output

    def _write(self, text: str) -> None:
        with self._write_lock:
            self.out.write(text)
            self.out.flush()

    def _pump(self, name: str, stream: IO[bytes]) -> None:
        width = max(len(n.name) for n in self.spec.nodes)
        for raw in iter(stream.readline, b""):
            self._write(f"{name:>{width}} | {raw.decode('utf-8', errors='replace').rstrip()}\n")
        stream.close()

    def _rows(self) -> list[tuple[str, str, str, str, str, str]]:
        """(node, pid, process, health, uptime, detail) per node."""
        now = time.monotonic()
        rows = []
        for p in self._procs:
            proc = "running" if p.rc is None else ("killed" if p.killed else f"exit {p.rc}")
            status, uptime, detail = "-", "", ""
            entry = self._health.get(p.spec.name)
            if entry is not None:
                h, seen = entry
                status = h.status.name.lower() if now - seen < HEALTH_STALE_S or p.rc is not None else "stale"
                uptime, detail = f"{h.uptime:.1f}s", h.detail[:72]
            rows.append((p.spec.name, str(p.popen.pid), proc, status, uptime, detail))
        return rows

    def table(self) -> str:
        """The status table: a header and one line per node."""
        tag = f"[{self.spec.name}]"
        lines = [f"{tag} {'node':<14} {'pid':>7} {'process':<9} {'health':<9} {'uptime':>8}  detail"]
        for name, pid, proc, status, uptime, detail in self._rows():
            lines.append(f"{tag} {name:<14} {pid:>7} {proc:<9} {status:<9} {uptime:>8}  {detail}".rstrip())
        return "\n".join(lines) + "\n"

    def _maybe_table(self, force: bool = False) -> None:
        """Print the table when a node's process, health or detail changed (at most once a second)."""
        key = repr([(r[0], r[2], r[3], r[5]) for r in self._rows()])
        now = time.monotonic()
        if force or (key != self._last_table and now - self._last_table_t >= STATUS_MIN_S):
            self._last_table, self._last_table_t = key, now
            self._write(self.table())

    # ------------------------------------------------------------------ health

    def _start_health(self) -> None:
        if not self._want_health:
            return
        try:
            from impact_hal.transport import keys
            from impact_hal.transport.messages import Health
            from impact_hal.transport.node import Node

            node = Node(f"up-{os.getpid()}", self.spec.robot, transport=self.spec.transport, health_period=None)
        except Exception as exc:  # zenoh missing or the session cannot open: run without the table
            self._write(f"[{self.spec.name}] health unavailable: {exc}\n")
            return

        def on_health(h: Any) -> None:
            self._health[h.node] = (h, time.monotonic())

        node.subscribe(keys.health(self.spec.robot), Health, on_health)
        self._monitor = node

    # ------------------------------------------------------------------ processes

    def _spawn(self, spec: NodeSpec) -> _Proc:
        env = {**self._env, **transport_env(self.spec.transport), "PYTHONUNBUFFERED": "1", **spec.env}
        env.pop(ENV_SUMMARY, None)  # one inherited path would have every node write the same file
        if self._summary_dir is not None:
            env[ENV_SUMMARY] = str(self._summary_dir / f"{spec.name}.json")
        popen = subprocess.Popen(
            list(spec.argv),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            # Its own process group (signals go to the node and its children, not to us), but in
            # our session: Linux groups the CPU share by session (autogroup), and only within one
            # group does a --priority background node (the renderer) yield to the controller.
            process_group=0,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
        assert popen.stdout is not None
        pump = threading.Thread(target=self._pump, args=(spec.name, popen.stdout), daemon=True)
        pump.start()
        self._pumps.append(pump)
        return _Proc(spec, popen, time.monotonic())

    def _signal(self, p: _Proc, sig: int) -> None:
        if p.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.popen.pid, sig)

    def _finish(self, reason: str, code: int) -> None:
        if not self._stop.is_set():
            self._reason, self._code = reason, code
            self._stop.set()

    def _check_children(self) -> None:
        for p in self._procs:
            if p.handled or p.popen.poll() is None:
                continue
            p.rc, p.handled = p.popen.returncode, True
            if p.spec.exit_graph_on_done and p.rc == 0:
                self._finish(f"{p.spec.name} is done", 0)
            elif p.spec.required:
                self._finish(f"required node {p.spec.name} exited with status {p.rc}", 1)
            else:
                self._write(f"[{self.spec.name}] optional node {p.spec.name} exited with status {p.rc}\n")

    def _stop_all(self) -> bool:
        """SIGINT everything (reverse start order), SIGKILL after the grace; True if all stopped cleanly."""
        alive = [p for p in self._procs if p.popen.poll() is None]
        for p in reversed(alive):
            self._signal(p, signal.SIGINT)
        deadline = time.monotonic() + self.spec.grace
        for p in alive:
            try:
                p.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.killed = True
                self._signal(p, signal.SIGKILL)
                p.popen.wait()
        clean = True
        for p in alive:
            p.rc, p.handled = p.popen.returncode, True
            if p.killed or p.rc not in _CLEAN:
                clean = False
                self._write(f"[{self.spec.name}] {p.spec.name} did not stop cleanly (status {p.rc})\n")
        return clean

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self._stop.is_set():  # a second Ctrl-C: no more grace
            for p in self._procs:
                self._signal(p, signal.SIGKILL)
            return
        self._finish(f"{signal.Signals(signum).name} received", 0)

    def run(self) -> int:
        """Start the nodes, supervise them, stop them, write the summary; the exit status (module docstring)."""
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, self._on_signal)
        code = 1
        t0 = time.monotonic()
        try:
            if self.summary_path is not None:
                self._summary_dir = Path(tempfile.mkdtemp(prefix=f"impact-up-{self.spec.name}-"))
            code = self._supervise()
        finally:
            for p in self._procs:  # whatever happens, leave no process behind
                if p.popen.poll() is None:
                    self._signal(p, signal.SIGKILL)
                    p.popen.wait()
            if self._monitor is not None:
                self._monitor.close()
            if self.summary_path is not None and not self._write_summary(code, time.monotonic() - t0):
                code = max(code, 1)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        self._write(f"[{self.spec.name}] exit status {code}\n")
        return code

    def _supervise(self) -> int:
        """Start the nodes, watch them until the graph stops, stop them; the exit status."""
        self._start_health()
        for spec in self.spec.nodes:
            if self._stop.is_set():
                break
            try:
                self._procs.append(self._spawn(spec))
            except OSError as exc:
                self._finish(f"cannot start node {spec.name} ({' '.join(spec.argv)}): {exc}", 1)
        self._write(f"[{self.spec.name}] started {len(self._procs)} node(s); Ctrl-C stops them\n")
        while not self._stop.wait(POLL_S):
            self._check_children()
            self._maybe_table()
        self._write(f"[{self.spec.name}] stopping: {self._reason}\n")
        clean = self._stop_all()
        for pump in self._pumps:  # the nodes' last lines before the final table
            pump.join(timeout=1.0)
        code = self._code if clean else max(self._code, 1)
        self._maybe_table(force=True)
        return code

    # ------------------------------------------------------------------ summary

    def _node_summary(self, spec: NodeSpec) -> dict[str, Any]:
        """What `spec`'s node wrote at its exit, with its process status, or why there is none."""
        proc = next((p for p in self._procs if p.spec is spec), None)
        if proc is None:
            return {"missing": "not started (the graph stopped before it, or it could not start)"}
        rc = proc.popen.returncode
        path = self._summary_dir / f"{spec.name}.json" if self._summary_dir is not None else None
        if path is not None and path.is_file():
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                return {"missing": f"unreadable summary ({exc})", "returncode": rc}
            if isinstance(data, dict):
                return {**data, "returncode": rc}
            return {"missing": "its summary is not a JSON object", "returncode": rc}
        if proc.killed:
            why = f"killed (SIGKILL) after the {self.spec.grace:g} s grace, before it wrote one"
        elif rc not in _CLEAN:
            why = f"exited with status {rc} without writing one"
        else:
            why = f"exited with status {rc} without writing one (not a node that runs `nodes.common.run_node`)"
        return {"missing": why, "returncode": rc}

    def _write_summary(self, code: int, wall: float) -> bool:
        """Collect the nodes' summaries into `summary_path` (module docstring); False if that failed."""
        assert self.summary_path is not None
        src = self.spec.source
        data = {
            "graph": {
                "name": self.spec.name,
                "file": None if src is None else str(src),
                "robot": self.spec.robot,
                "reason": self._reason or "the graph runner failed",
                "wall_s": round(wall, 3),
            },
            "nodes": {spec.name: self._node_summary(spec) for spec in self.spec.nodes},
            "exit": code,
        }
        try:
            write_summary(self.summary_path, data)
        except OSError as exc:
            self._write(f"[{self.spec.name}] cannot write the summary to {self.summary_path}: {exc}\n")
            return False
        finally:
            if self._summary_dir is not None:
                shutil.rmtree(self._summary_dir, ignore_errors=True)
        self._write(f"[{self.spec.name}] summary written to {self.summary_path}\n")
        return True


def run_up(
    path: str | Path,
    *,
    port: int | None = None,
    grace: float | None = None,
    health: bool = True,
    summary_json: str | Path | None = None,
) -> int:
    """`impact up`: load the graph, apply command-line overrides, check the summary path, run it."""
    spec = load_graph(path)
    cfg = spec.transport.with_env()
    if port is not None:
        cfg = replace(cfg, port=port)
    spec = replace(spec, transport=cfg, grace=spec.grace if grace is None else grace)
    summary = None if summary_json is None else check_summary_path(summary_json, "--summary-json")
    return Graph(spec, health=health, summary=summary).run()


def cmd_up(args: argparse.Namespace) -> int:
    """Start a graph of node processes (configs/graph/*.toml), show their health, stop them on Ctrl-C."""
    return run_up(
        args.graph, port=args.zenoh_port, grace=args.grace, health=not args.no_status, summary_json=args.summary_json
    )


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `impact up` (also those of ``python -m impact_hal.nodes.graph``)."""
    parser.add_argument("graph", help="graph TOML file")
    parser.add_argument("--zenoh-port", type=int, default=None, help="loopback rendezvous port for the whole graph")
    parser.add_argument("--grace", type=float, default=None, help="s between SIGINT and SIGKILL when stopping")
    parser.add_argument("--no-status", action="store_true", help="no health table (no zenoh session in impact up)")
    parser.add_argument(
        "--summary-json",
        default=None,
        metavar="FILE",
        help="when the graph ends, write every node's run summary (tick timing, latency, losses) to FILE",
    )


def main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - `impact up` is the entry point
    """``python -m impact_hal.nodes.graph GRAPH``: the same as `impact up GRAPH`."""
    parser = argparse.ArgumentParser(prog="impact up", description=cmd_up.__doc__)
    add_up_arguments(parser)
    args = parser.parse_args(argv)
    return run_command(lambda: cmd_up(args), "up")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
