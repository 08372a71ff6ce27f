"""`impact reproduce`: presets (validation, the paper's numbers), CLI errors, and the smoke preset
end to end with resumption (a re-run skips finished units; a unit whose marker is gone reruns
alone, and what its killed attempt left is removed)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from impact_hal.errors import ConfigError
from impact_hal.reproduce.presets import load_preset, preset_names
from impact_hal.reproduce.stages import Reproduction

CLI = (sys.executable, "-m", "impact_hal.cli")


def _preset(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


# ---------------------------------------------------------------------- presets


def test_shipped_presets_load_and_paper_matches_the_paper() -> None:
    assert {"paper", "cpu", "smoke"} <= set(preset_names())
    paper = load_preset("paper")
    assert paper.record.episodes == {"wipe": 40, "plug": 80}  # Sec. IV
    assert paper.record.camera_size == (480, 640)  # Sec. III-D
    assert paper.train.steps == 300_000 and paper.train.act_preset == "paper"  # System Parameters
    assert paper.eval.episodes == 25 and paper.train.device == "auto" and paper.eval.device == "auto"
    cpu = load_preset("cpu")
    assert cpu.run.tasks == ("wipe", "plug") and cpu.run.conditions == ("low", "high", "adaptive")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[bogus]\n", "valid tables: ['eval', 'kst', 'record', 'run', 'train']"),
        ("[train]\nstepz = 3\n", "valid keys: ['act', 'act_preset', 'amp', 'batch_size'"),
        ("[train]\nsteps = -1\n", "[train].steps: must be >= 0"),
        ("[train]\nsteps = 'many'\n", "expected int"),
        ("[train]\nact = { dim_modle = 8 }\n", "valid keys"),
        ("[train]\nact_preset = 'huge'\n", "valid: ['cpu_fast', 'paper']"),
        ("[record]\nepisodes = { wipe = 0 }\n", "[record].episodes.wipe: expected an int >= 1"),
        ("[record]\nepisodes = { mop = 3 }\n", "unknown task 'mop'"),
        ("[record]\ncamera_size = [16, 9000]\n", "[record].camera_size"),
        ("[run]\nconditions = ['low', 'medium']\n", "valid: distinct ones of ['low', 'high', 'adaptive']"),
        ("[eval]\nmax_seconds = { wipe = -1 }\n", "[eval].max_seconds.wipe"),
        ("[train]\nval_fraction = 0.0\n", "[train].val_fraction"),
        ("[eval]\ndevice = 'tpu'\n", "[eval].device: 'tpu'; valid: auto, cpu, cuda, cuda:N"),
        ("[train]\ndevice = 'cuda:x'\n", "[train].device: 'cuda:x'"),
        ("[train\n", "cannot read it"),
    ],
)
def test_bad_presets_are_one_line_errors(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_preset(_preset(tmp_path, text))
    assert needle in str(exc.value)
    assert "\n" not in str(exc.value)


def test_unknown_preset_name_lists_the_presets() -> None:
    with pytest.raises(ConfigError, match=r"unknown preset 'nope'; valid: \[.*'cpu'.*'paper'.*'smoke'"):
        load_preset("nope")


# ---------------------------------------------------------------------- CLI errors


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([*CLI, "reproduce", *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--preset", "nope", "--out", "{tmp}/o"), "unknown preset 'nope'"),
        (("--preset", "smoke", "--tasks", "mop", "--out", "{tmp}/o"), "unknown task 'mop'"),
        (("--preset", "smoke", "--out", "/proc/impact-reproduce"), "--out /proc/impact-reproduce"),
    ],
)
def test_cli_errors_are_one_line(tmp_path: Path, args: tuple[str, ...], needle: str) -> None:
    res = _cli(*(a.format(tmp=tmp_path) for a in args))
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists()


def test_cli_refuses_a_folder_of_another_preset(tmp_path: Path) -> None:
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "run.json").write_text(json.dumps({"preset": {"name": "cpu"}}))
    res = _cli("--preset", "smoke", "--out", str(tmp_path / "o"))
    assert res.returncode != 0 and "another preset (cpu)" in res.stderr and "Traceback" not in res.stderr


# ---------------------------------------------------------------------- resumption, fast


def test_rerun_skips_finished_units_and_restarts_a_killed_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The runner with stand-in stages (no simulator): markers only after a unit completes, a
    re-run runs nothing, a unit that raised has no marker and is the only one run again."""
    from impact_hal.reproduce import stages

    calls: list[str] = []
    fail = {"train/wipe/high"}

    def fake(r: Reproduction, unit: stages.Unit, log: object) -> dict[str, object]:
        calls.append(unit.name)
        if unit.name in fail:
            raise RuntimeError("killed")
        return {"brief": "ok"}

    monkeypatch.setattr(stages, "STAGES", dict.fromkeys(stages.STAGES, fake))
    monkeypatch.setattr("impact_hal.reproduce.report.write_report", lambda r: {"tasks": {}})
    r = Reproduction(load_preset("smoke"), ("wipe",), tmp_path / "o", console=io.StringIO())
    units = [u.name for u in r.plan()]
    with pytest.raises(RuntimeError):
        r.run()
    assert calls == units[: units.index("train/wipe/high") + 1]
    assert r.done(stages.Unit("train", "wipe", "high", 0.0)) is None
    assert r.done(stages.Unit("train", "wipe", "low", 0.0)) == {"brief": "ok", "unit": "train/wipe/low", **_wall(r)}
    fail.clear()
    calls.clear()
    r.run()
    assert calls == units[units.index("train/wipe/high") :]
    calls.clear()
    r.run()
    assert calls == []


def _wall(r: Reproduction) -> dict[str, float]:
    from impact_hal.reproduce.stages import Unit

    d = r.done(Unit("train", "wipe", "low", 0.0))
    assert d is not None and d["wall_seconds"] >= 0.0
    return {"wall_seconds": d["wall_seconds"]}


# ---------------------------------------------------------------------- smoke end to end
# The real pipeline (MuJoCo, cameras, torch): ~3-4 min on a quiet 2-core machine, so slow.


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    out = tmp_path_factory.mktemp("reproduce") / "smoke"
    res = _cli("--preset", "smoke", "--tasks", "wipe", "--out", str(out), timeout=1800)
    return out, res


def _markers(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / ".done").glob("*.json")}


@pytest.mark.slow
def test_smoke_preset_end_to_end(smoke_run: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    out, res = smoke_run
    assert res.returncode == 0, res.stderr[-3000:]
    r = Reproduction(load_preset("smoke"), ("wipe",), out)
    units = r.plan()
    assert {u.stage for u in units} == {"record", "train", "kst", "policy_eval", "scripted_eval"}
    assert all(r.done(u) is not None for u in units), "every unit has its completion marker"
    assert "ETA" in res.stderr and (out / "logs" / "train_wipe_adaptive.log").is_file()
    run = json.loads((out / "run.json").read_text())
    assert run["preset"]["name"] == "smoke" and run["preset"]["train"]["steps"] == 10
    assert run["git"]["commit"] and isinstance(run["git"]["dirty"], bool)
    assert {"python", "torch", "mujoco"} <= set(run["versions"]) and run["machine"]["cpus"]
    assert run["seeds"]["eval_seeds"] == [1000, 1000] and run["command"].startswith("impact reproduce --preset smoke")
    results = json.loads((out / "results.json").read_text())
    wipe = results["tasks"]["wipe"]
    for c in ("low", "high", "adaptive"):
        per = wipe["conditions"][c]
        assert per["record"]["kept"] == 1 and per["train"]["step"] == 10
        assert per["policy"]["episodes"] == 1 and per["scripted"]["episodes"] == 1
        assert per["policy"]["kst_phases"]["k_st_free"]["n"] == 1
    # the low policy runs its fixed K (200 N/m); every applied k_st lies within [k_min, k_max]
    assert wipe["conditions"]["low"]["policy"]["kst_phases"]["k_st_free"]["mean"] == pytest.approx(200.0)
    for c in ("high", "adaptive"):
        assert 200.0 <= wipe["conditions"][c]["policy"]["kst_phases"]["k_st_free"]["mean"] <= 1000.0
    assert (
        wipe["conditions"]["high"]["scripted"]["successful"]["k_st_max"]["n"] == 0
    )  # no success in 2 s: no "successful" stats
    assert wipe["conditions"]["high"]["scripted"]["kst_phases"]["k_st_free"]["mean"] > 200.0  # the operator's K 1000
    assert wipe["kst"]["pearson_r"] is None and "no held-out" in wipe["kst"]["why"]
    assert wipe["paper"]["success_rate"]["low"] == 0.96  # quoted, shown beside ours
    md = (out / "results.md").read_text()
    assert "paper adaptive" in md and "operator low" in md and "policy high" in md
    assert (out / "plots" / "wipe_metrics.png").is_file()


@pytest.mark.slow
def test_smoke_rerun_skips_done_units_and_reruns_a_killed_one(
    smoke_run: tuple[Path, subprocess.CompletedProcess[str]],
) -> None:
    out, first = smoke_run
    assert first.returncode == 0, first.stderr[-3000:]
    before = _markers(out)
    again = _cli("--preset", "smoke", "--tasks", "wipe", "--out", str(out), timeout=600)
    assert again.returncode == 0 and "0 to run" in again.stderr
    assert _markers(out) == before
    # a killed policy eval: no marker, a half-written folder
    killed = "policy_eval_wipe_low.json"
    (out / ".done" / killed).unlink()
    stray = out / "eval" / "wipe" / "policy_low" / "half-written.parquet"
    stray.write_bytes(b"\0" * 10)
    third = _cli("--preset", "smoke", "--tasks", "wipe", "--out", str(out), timeout=600)
    assert third.returncode == 0, third.stderr[-3000:]
    assert "1 to run" in third.stderr and "policy_eval/wipe/low: started" in third.stderr
    after = _markers(out)
    assert set(after) == set(before)
    assert {k for k in after if after[k] != before[k]} == {killed}
    assert not stray.exists()
    run = json.loads((out / "run.json").read_text())
    assert len(run["resumed"]) == 2
