"""`impact up`: graph files, starting and stopping a graph, failing when a required node dies."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_nodes_util import REPO, node_env, wait_for

from impact_hal.errors import ConfigError
from impact_hal.nodes.graph import load_graph, parse_graph

BARE = 'module = "impact_hal.transport"\nargs = ["--robot", "graphbot", "--name", "{name}"]'


def _write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "graph.toml"
    path.write_text('[graph]\nname = "t"\nrobot = "graphbot"\ngrace = 5.0\n\n' + body)
    return path


def _bare(name: str, extra: str = "") -> str:
    return f'[[node]]\nname = "{name}"\n{BARE.format(name=name)}\n{extra}\n'


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _up(path: Path, port: int) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "impact_hal.cli", "up", str(path), "--zenoh-port", str(port)]
    return subprocess.Popen(cmd, env=node_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _pids(text: str, names: list[str]) -> dict[str, int]:
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[1] in names and parts[2].isdigit():
            out[parts[1]] = int(parts[2])
    return out


# ---------------------------------------------------------------------------- graph files


def test_the_demo_graph_parses_and_its_paths_exist() -> None:
    spec = load_graph(REPO / "configs" / "graph" / "wipe_demo.toml")
    names = [n.name for n in spec.nodes]
    assert names == ["camera", "controller", "teleop", "monitor"]
    by = {n.name: n for n in spec.nodes}
    assert by["teleop"].exit_graph_on_done and by["controller"].required and not by["monitor"].required
    ctrl = by["controller"].argv
    assert ctrl[:3] == (sys.executable, "-m", "impact_hal.nodes.controller")
    assert Path(ctrl[ctrl.index("--config") + 1]).is_file()
    assert ctrl[ctrl.index("--clock") + 1] == "lockstep"
    # the controller renders nothing: the camera node draws its snapshots, from the same config
    assert ctrl[ctrl.index("--cameras") + 1] == "snapshot" and by["camera"].required
    cam = by["camera"].argv
    assert cam[:3] == (sys.executable, "-m", "impact_hal.nodes.camera")
    assert Path(cam[cam.index("--config") + 1]).resolve() == Path(ctrl[ctrl.index("--config") + 1]).resolve()
    period = float(ctrl[ctrl.index("--period") + 1])
    tele = by["teleop"].argv
    assert float(tele[tele.index("--rate") + 1]) == pytest.approx(1.0 / period)  # one target per period


def test_the_deploy_graph_runs_the_policy_beside_a_learned_law_controller() -> None:
    from dataclasses import replace

    from impact_hal.config import load_config
    from impact_hal.nodes.policy import DEFAULT_CONFIG
    from impact_hal.nodes.policy import build_parser as policy_parser

    spec = load_graph(REPO / "configs" / "graph" / "deploy_policy.toml")
    by = {n.name: n for n in spec.nodes}
    assert set(by) == {"camera", "controller", "policy", "monitor"}
    ctrl, pol = by["controller"].argv, by["policy"].argv
    assert ctrl[:3] == (sys.executable, "-m", "impact_hal.nodes.controller")
    assert pol[:3] == (sys.executable, "-m", "impact_hal.nodes.policy")
    cfg_path = Path(ctrl[ctrl.index("--config") + 1])
    assert load_config(cfg_path).controller.stiffness == "learned"  # the law that applies the policy's k_st
    assert Path(pol[pol.index("--config") + 1]).resolve() == cfg_path.resolve()  # same robot, same k range
    args = policy_parser().parse_args(list(pol[3:]))  # the policy node accepts what the graph passes
    assert args.checkpoint and args.lockstep
    assert ctrl[ctrl.index("--clock") + 1] == "lockstep"
    assert args.rate == pytest.approx(1.0 / float(ctrl[ctrl.index("--period") + 1]))  # one target per period
    assert by["controller"].exit_graph_on_done and float(ctrl[ctrl.index("--sim-seconds") + 1]) > 0.0
    assert by["policy"].required and not by["monitor"].required

    # `python -m impact_hal.nodes.policy --checkpoint DIR` (the README line) needs no --config
    assert Path(policy_parser().parse_args(["--checkpoint", "run"]).config) == DEFAULT_CONFIG
    assert DEFAULT_CONFIG.resolve() == cfg_path.resolve()
    # the learned config is the wipe demo's in everything but the stiffness law
    learned, wipe = load_config(cfg_path), load_config(REPO / "configs" / "mujoco_wipe.toml")
    as_wipe = replace(learned, controller=replace(learned.controller, stiffness="adaptive"), source=None)
    assert as_wipe == replace(wipe, source=None)


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({"graph": {}}, "at least one"),
        ({"node": [{"name": "a"}]}, "exactly one of"),
        ({"node": [{"name": "a", "module": "m", "command": ["x"]}]}, "exactly one of"),
        ({"node": [{"name": "a/b", "module": "m"}]}, "key chunk"),
        ({"node": [{"name": "a", "module": "m"}, {"name": "a", "module": "m"}]}, "duplicate"),
        ({"node": [{"name": "a", "module": "m", "required": "yes"}]}, "true or false"),
        ({"node": [{"name": "a", "module": "m", "colour": 1}]}, "unknown key"),
        ({"node": [{"name": "a", "module": "m", "args": ["{nope}"]}]}, "placeholder"),
        ({"graph": {"grace": -1}, "node": [{"name": "a", "module": "m"}]}, "grace"),
        ({"graph": {"transport": {"port": "x"}}, "node": [{"name": "a", "module": "m"}]}, "port"),
        ({"nodes": []}, "unknown section"),
    ],
)
def test_bad_graph_files_are_refused(doc: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_graph(doc)


def test_bad_graph_exits_2(tmp_path: Path) -> None:
    from impact_hal.cli import main

    assert main(["up", str(tmp_path / "missing.toml")]) == 2


# ---------------------------------------------------------------------------- running graphs


def test_up_starts_and_stops_a_graph(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.transport.session import free_port

    path = _write(tmp_path, _bare("alpha") + _bare("beta", "required = false"))
    proc = _up(path, free_port())
    lines: list[str] = []
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 30.0
        healthy: set[str] = set()
        while time.monotonic() < deadline and healthy != {"alpha", "beta"}:  # the status table shows both ok
            line = proc.stderr.readline()
            lines.append(line)
            parts = line.split()
            if len(parts) >= 5 and parts[1] in ("alpha", "beta") and parts[3] == "running" and parts[4] == "ok":
                healthy.add(parts[1])
        assert healthy == {"alpha", "beta"}, "".join(lines)
        pids = _pids("".join(lines), ["alpha", "beta"])
        assert all(_alive(p) for p in pids.values())
        proc.send_signal(signal.SIGINT)  # what Ctrl-C sends
        _, err = proc.communicate(timeout=20.0)
        assert proc.returncode == 0, "".join(lines) + err
        assert "exit status 0" in err
        assert not any(_alive(p) for p in pids.values())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_up_fails_and_stops_everything_when_a_required_node_dies(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from impact_hal.nodes.graph import Graph

    dying = '[[node]]\nname = "dies"\ncommand = ["{python}", "-c", "import sys, time; time.sleep(1.5); sys.exit(3)"]\n'
    path = _write(tmp_path, _bare("alpha") + dying)
    spec = load_graph(path)
    from dataclasses import replace

    from impact_hal.transport.session import free_port

    spec = replace(spec, transport=replace(spec.transport, port=free_port()))
    out = io.StringIO()
    t = time.monotonic()
    code = Graph(spec, status=out, env=node_env()).run()
    assert code == 1, out.getvalue()
    assert "required node dies exited with status 3" in out.getvalue()
    assert time.monotonic() - t < 15.0
    pid = _pids(out.getvalue(), ["alpha"])["alpha"]
    assert wait_for(lambda: not _alive(pid), 2.0)  # the other node was stopped


def test_up_exits_0_when_the_done_node_finishes(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    from dataclasses import replace

    from impact_hal.nodes.graph import Graph
    from impact_hal.transport.session import free_port

    done = (
        '[[node]]\nname = "task"\ncommand = ["{python}", "-c", "import time; time.sleep(1.0)"]\n'
        "exit_graph_on_done = true\n"
    )
    spec = load_graph(_write(tmp_path, _bare("alpha") + done))
    spec = replace(spec, transport=replace(spec.transport, port=free_port()))
    out = io.StringIO()
    assert Graph(spec, status=out, env=node_env()).run() == 0, out.getvalue()
    assert "task is done" in out.getvalue()


def test_up_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    from impact_hal.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["up", "--help"])
    assert exc.value.code == 0
    assert "usage: impact up" in capsys.readouterr().out


def test_graph_transport_security_reaches_every_node(tmp_path: Path) -> None:
    """`[graph.transport]` security keys are handed to the children, never silently dropped."""
    from impact_hal.nodes.graph import transport_env
    from impact_hal.transport.session import ENV_SECURITY, TransportConfig

    users = tmp_path / "users.txt"
    users.write_text("teleop:s3cret-Pass\n")
    users.chmod(0o600)
    pw = tmp_path / "teleop.pw"
    pw.write_text("s3cret-Pass\n")
    pw.chmod(0o600)
    auth = {"user": "teleop", "password_file": str(pw), "dictionary_file": str(users)}
    spec = parse_graph(
        {"graph": {"transport": {"auth": auth, "commanders": ["user:teleop"]}}, "node": [{"name": "a", "module": "m"}]}
    )
    env = transport_env(spec.transport)
    assert ENV_SECURITY in env and "s3cret-Pass" not in env[ENV_SECURITY]  # the file's path, never the password
    assert TransportConfig().with_env(env) == spec.transport
    assert ENV_SECURITY not in transport_env(parse_graph({"node": [{"name": "a", "module": "m"}]}).transport)


def test_nodes_run_in_the_graphs_session_each_in_its_own_process_group(tmp_path: Path) -> None:
    """Linux shares CPU time between sessions (autogroup) before priorities: a background node
    only yields to the controller when both are in one session, so `impact up` keeps its nodes
    in its own session; each node still gets its own process group (signals reach it alone)."""
    pytest.importorskip("zenoh")
    from dataclasses import replace

    from impact_hal.nodes.graph import Graph
    from impact_hal.transport.session import free_port

    out_file = tmp_path / "ids.txt"
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os\n"
        "ids = (os.getpid(), os.getpgid(0), os.getsid(0))\n"
        f"open({str(out_file)!r}, 'w').write(' '.join(map(str, ids)))\n"
    )
    node = f'[[node]]\nname = "probe"\ncommand = ["{{python}}", "{probe}"]\nexit_graph_on_done = true\n'
    spec = load_graph(_write(tmp_path, node))
    spec = replace(spec, transport=replace(spec.transport, port=free_port()))
    out = io.StringIO()
    assert Graph(spec, status=out, env=node_env()).run() == 0, out.getvalue()
    pid, pgid, sid = (int(x) for x in out_file.read_text().split())
    assert pgid == pid  # its own group
    assert sid == os.getsid(0)  # our session
