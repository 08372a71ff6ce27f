"""`impact eval`: one short episode end to end, the JSON shape, the table, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from impact_hal.eval.metrics import METRIC_NAMES
from impact_hal.eval.report import representative_episode
from impact_hal.eval.runner import aggregate

KEYS = {"success_rate", *METRIC_NAMES}


def _impact(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        [sys.executable, "-m", "impact_hal.cli", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def test_one_short_episode_writes_telemetry_results_and_json(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    pq = pytest.importorskip("pyarrow.parquet")
    from impact_hal.eval.telemetry import COLUMNS, SCHEMA_VERSION

    out = tmp_path / "run"
    r = _impact(
        "eval", "--task", "plug", "--controller", "low", "adaptive", "--episodes", "1", "--seed", "4",
        "--workers", "1", "--max-seconds", "2", "--out", str(out), "--json",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)  # exactly one JSON object on stdout
    assert set(doc) == {"task", "operator", "episodes", "conditions"}
    assert (doc["task"], doc["operator"], doc["episodes"]) == ("plug", "scripted", 1)
    assert set(doc["conditions"]) == {"low", "adaptive"}
    for cond in doc["conditions"].values():
        assert set(cond) == KEYS
        assert cond["success_rate"] == 0.0  # 2 s cannot finish the task
    assert "ETA" in r.stderr and "low seed 4" in r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["conditions"]["low"]["episodes"] == 1
    ep = res["per_episode"]["adaptive"][0]
    assert ep["error"] is None and ep["metrics"]["t_c"] == pytest.approx(2.0)
    table = (out / "results.md").read_text()
    assert "| metric | low | adaptive |" in table and "F_cross" in table
    for c in ("low", "adaptive"):
        path = out / "telemetry" / c / "episode_000004.parquet"
        t = pq.read_table(path)
        assert t.column_names == list(COLUMNS)
        assert t.num_rows == 2000
        meta = json.loads(t.schema.metadata[b"impact_telemetry"])
        assert meta["schema_version"] == SCHEMA_VERSION and meta["controller"] == c


def _episode(success: bool, **metrics: Any) -> dict[str, Any]:
    m = dict.fromkeys(METRIC_NAMES)
    m.update(success=success, **metrics)
    return {"metrics": m, "error": None}


def test_aggregate_uses_successful_episodes_and_nulls_what_does_not_apply() -> None:
    eps = [_episode(True, F_mean=10.0, F_cross=1.0), _episode(True, F_mean=20.0), _episode(False, F_mean=90.0)]
    wipe = aggregate("wipe", eps)
    assert wipe["success_rate"] == pytest.approx(2 / 3)
    assert wipe["successful"]["F_mean"] == {"mean": 15.0, "std": 5.0, "n": 2}
    assert wipe["all"]["F_mean"]["mean"] == pytest.approx(40.0)
    assert wipe["successful"]["F_cross"]["mean"] is None  # not a wiping metric
    assert aggregate("plug", eps)["successful"]["F_cross"] == {"mean": 1.0, "std": 0.0, "n": 1}


def test_representative_episode_is_the_median_f_mean_success() -> None:
    eps = [_episode(True, F_mean=v) for v in (5.0, 30.0, 10.0, 20.0)] + [_episode(False, F_mean=15.0)]
    rep = representative_episode(eps)
    assert rep is not None and rep["metrics"]["F_mean"] == 10.0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--task", "juggle"], "unknown task"),
        (["--task", "wipe", "--controller", "low", "medium"], "unknown controller"),
        (["--task", "wipe", "--episodes", "0"], "--episodes"),
        (["--task", "wipe", "--workers", "0"], "--workers"),
        (["--task", "wipe", "--seed", "-1"], "--seed"),
        (["--task", "wipe", "--max-seconds", "0"], "--max-seconds"),
        (["--task", "wipe", "--policy", "ckpt.pt"], "not a checkpoint or training folder"),
        (["--task", "wipe", "--policy", "/"], "no checkpoint here"),
        (["--task", "wipe", "--graph"], "--graph runs the policy as the policy node"),
        (["--task", "wipe", "--config", "/nonexistent/x.toml"], "config file not found"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "out"
    r = _impact("eval", *args, "--out", str(out), timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == "" and not out.exists()


def test_out_that_is_a_file_or_not_writable(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = _impact("eval", "--task", "wipe", "--out", str(f), timeout=60)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "not a directory" in r.stderr
    assert f.read_text() == "x"
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
    else:  # root writes through permission bits; sysfs refuses everyone a new folder
        locked = Path("/sys")
        try:
            (locked / f"impact_eval_{os.getpid()}").mkdir()
        except OSError:
            pass
        else:
            (locked / f"impact_eval_{os.getpid()}").rmdir()
            pytest.skip("no place this user cannot write to")
    try:
        r = _impact("eval", "--task", "wipe", "--out", str(locked / f"impact_eval_{os.getpid()}"), timeout=60)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "not writable" in r.stderr or "cannot create" in r.stderr
        assert not (locked / f"impact_eval_{os.getpid()}").exists()
    finally:
        if locked != Path("/sys"):
            locked.chmod(0o700)


def test_a_condition_is_a_law_with_controller_overrides() -> None:
    from impact_hal.config import ControllerConfig
    from impact_hal.errors import ConfigError
    from impact_hal.eval.runner import parse_condition

    plain = parse_condition("high")
    assert (plain.law, plain.overrides) == ("high", ())
    assert plain.controller_config(ControllerConfig()).stiffness == "high"
    c = parse_condition("adaptive:x_err_norm=along_motion,direction_tangential=true,direction_window=0.5")
    cfg = c.controller_config(ControllerConfig(k_max=900.0))
    assert (cfg.stiffness, cfg.x_err_norm, cfg.direction_tangential, cfg.direction_window, cfg.k_max) == (
        "adaptive",
        "along_motion",
        True,
        0.5,
        900.0,
    )
    for bad, why in (
        ("medium", "unknown controller"),
        ("adaptive:nosuch=1", r"unknown \[controller\] key"),
        ("adaptive:x_err_norm", "expected key=value"),
        ("adaptive:", "nothing after"),
    ):
        with pytest.raises(ConfigError, match=why):
            parse_condition(bad)
    with pytest.raises(ConfigError, match="x_err_norm must be one of"):
        parse_condition("adaptive:x_err_norm=sideways").controller_config(ControllerConfig())


def test_a_policy_rolls_out_under_the_learned_law(tmp_path: Path) -> None:
    """--policy: a (tiny, barely trained) Imp-ACT drives the MuJoCo wipe through the cameras it was
    trained on; under adaptive its k_st reaches the controller's learned law, within [k_min, k_max]."""
    pytest.importorskip("mujoco")
    pytest.importorskip("torch")
    import torch
    from test_learning_util import TINY

    from impact_hal.eval.telemetry import read_telemetry
    from impact_hal.learning.data import SyntheticSource
    from impact_hal.learning.train import train

    ck = tmp_path / "policy"
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(
            SyntheticSource(n_episodes=2, episode_length=16, image_size=(48, 64)), ck, 4, 4, config=TINY, progress=False
        )
    finally:
        torch.set_num_threads(before)
    out = tmp_path / "run"
    r = _impact(
        "eval", "--task", "wipe", "--controller", "adaptive", "--policy", str(ck), "--episodes", "1",
        "--workers", "1", "--max-seconds", "0.5", "--out", str(out), "--json",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["operator"] == f"policy {ck}" and set(doc["conditions"]) == {"adaptive"}
    ep = json.loads((out / "results.json").read_text())["per_episode"]["adaptive"][0]
    assert ep["error"] is None and ep["outcome"] == "timeout" and ep["law"] == "learned" and ep["polls"] == 25
    cols, _ = read_telemetry(out / "telemetry" / "adaptive" / "episode_000000.parquet")
    assert cols["t"].size == 500
    assert ((cols["k_st"] >= 200.0 - 1e-6) & (cols["k_st"] <= 1000.0 + 1e-6)).all()
    # one policy, one controller: two controllers with --policy is refused before anything runs
    bad = _impact(
        "eval", "--task", "wipe", "--controller", "low", "high", "--policy", str(ck), "--out", str(tmp_path / "x")
    )
    assert bad.returncode == 2 and "exactly one" in bad.stderr and not (tmp_path / "x").exists()


def test_eval_device_is_checked_before_anything_runs(tmp_path: Path) -> None:
    """--device places an in-process policy; anything else is one line, before a worker starts."""
    from impact_hal.errors import ConfigError
    from impact_hal.eval.runner import EvalSpec, is_device

    assert all(is_device(d) for d in ("cpu", "auto", "cuda", "cuda:1"))
    assert not any(is_device(d) for d in ("tpu", "cuda:", "cuda:x", "CPU", ""))
    base = {"task": "wipe", "controllers": ("adaptive",), "episodes": 1, "seed": 0, "workers": 1, "out": tmp_path}
    for extra, why in (
        ({"device": "tpu"}, "--device 'tpu'; valid: cpu, auto, cuda, cuda:N"),
        ({"device": "cuda"}, "--device places a policy: give --policy"),
    ):
        with pytest.raises(ConfigError, match=why):
            EvalSpec(**base, **extra).check()
    EvalSpec(**base, device="cpu").check()
