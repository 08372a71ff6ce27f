"""`impact_hal.recording`: scripted episodes in lockstep MuJoCo -> a LeRobot dataset that reads back."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pytest

pytest.importorskip("mujoco")

from impact_hal.config import load_config
from impact_hal.control import CartesianImpedanceController
from impact_hal.dataset import LeRobotDatasetReader
from impact_hal.dataset.features import ACTION, ACTION_NAMES, STATE, camera_key
from impact_hal.errors import ConfigError
from impact_hal.recording import record
from impact_hal.tasks import TASKS, TaskSpec
from impact_hal.types import CameraSpec, TeleopSample

REPO = Path(__file__).resolve().parent.parent
WIPE = REPO / "configs" / "mujoco_wipe.toml"
K_MIN, K_MAX = 200.0, 1000.0
POLLS = 30  # samples per episode before the end button
PAUSE = range(12, 16)  # polls with the clutch released (recording pauses)


@dataclass
class _Ending:
    """Wraps the scripted wipe operator: releases the clutch for `PAUSE`, then presses `end`."""

    inner: Any
    end: str
    n: int = 0
    reclutches: int = 0

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def read(self) -> TeleopSample | None:
        s = self.inner.read()
        if s is None:
            return None
        self.n += 1
        if self.n in PAUSE:
            return replace(s, clutch=False)
        if self.n > POLLS:
            return replace(s, **{self.end: True})
        return s


def _registry(ends: list[str]) -> Any:
    base = TASKS["wipe"]
    it = iter(ends)

    def operator(robot: Any, scene: Any, rng: Any, clutch: Any) -> _Ending:
        return _Ending(base.operator(robot, scene, rng, clutch), next(it))

    return MappingProxyType({"wipe": TaskSpec("wipe", operator, lambda robot, scene: True, 2.0)})


def _config() -> Any:
    cfg = load_config(WIPE)
    # a low error threshold makes the self-tuning law move k_st within a short episode
    ctrl = replace(cfg.controller, k_min=K_MIN, k_max=K_MAX, x_err_th=0.001, alpha=20000.0)
    return replace(cfg, cameras=(CameraSpec("wrist", 48, 64), CameraSpec("back", 48, 64)), controller=ctrl)


def test_record_keeps_retained_episodes_with_the_applied_k_st(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    applied: list[tuple[float, float]] = []  # (stamp, k_st) after every control tick
    compute = CartesianImpedanceController.compute

    def spy(self: CartesianImpedanceController, state: Any, *a: Any) -> Any:
        tau = compute(self, state, *a)
        applied.append((state.stamp, self.diagnostics().k_st))
        return tau

    monkeypatch.setattr(CartesianImpedanceController, "compute", spy)
    out = tmp_path / "ds"
    summary = record(
        _config(),
        "wipe",
        "adaptive",
        3,
        out=out,
        seed0=0,
        progress=False,
        registry=_registry(["retain", "discard", "retain"]),
    )
    assert (summary.episodes, summary.kept, summary.discarded) == (3, 2, 1)
    assert summary.dropped_frames == 0
    json.loads(summary.to_json())

    kept = [r for r in summary.results if r["kept"]]
    with LeRobotDatasetReader(out) as ds:
        assert ds.num_episodes == 2  # the discarded episode left no trace
        assert ds.num_frames == summary.frames == sum(r["frames"] for r in summary.results)
        kst_all = []
        for ep in range(2):
            rows = ds.episode(ep)
            n = len(rows["timestamp"])
            assert n == kept[ep]["recorded_polls"] >= 10  # one frame per poll with the clutch engaged
            assert rows[STATE].shape == (n, 18) and rows[ACTION].shape == (n, 11)
            assert np.allclose(np.diff(rows["timestamp"]), 1 / 50, atol=1e-4)  # the pause is cut out
            k = rows[ACTION][:, ACTION_NAMES.index("k_st")]
            assert np.all((k >= K_MIN - 1e-3) & (k <= K_MAX + 1e-3))
            kst_all.append(k)
            img = ds.video_frame(ep, camera_key("wrist"), n - 1)
            assert img.shape == (48, 64, 3)
        assert not (out / "meta" / "episodes" / "chunk-000" / "file-001.parquet").exists()
    k_rec = np.concatenate(kst_all)
    assert k_rec.max() > K_MIN  # the law moved (config.controller is honoured), so the comparison below means something
    # every recorded k_st is one the controller applied at a poll tick (float32 in the dataset)
    values = np.array([k for _, k in applied], dtype=np.float32)
    assert all(np.any(values == v) for v in k_rec)
    assert not any(p.name.startswith("tmp") or p.name.startswith(".") for p in out.iterdir() if p.is_dir())
    # 1 kHz telemetry beside the dataset, one file per kept episode (the discarded one left none)
    from impact_hal.eval.telemetry import read_telemetry

    files = sorted((out / "telemetry").glob("*.parquet"))
    assert [f.name for f in files] == ["episode_000000.parquet", "episode_000001.parquet"]
    for ep, f in enumerate(files):
        cols, meta = read_telemetry(f)
        assert (meta["episode_index"], meta["seed"], meta["controller"]) == (ep, [0, 2][ep], "adaptive")
        assert np.allclose(np.diff(cols["t"]), 1e-3, atol=1e-9)  # every control tick
        assert cols["t"].size >= 20 * kept[ep]["recorded_polls"]  # 1 kHz against 50 Hz frames
        assert np.all((cols["k_st"] >= K_MIN - 1e-3) & (cols["k_st"] <= K_MAX + 1e-3))


def test_record_shows_progress_inside_an_episode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import impact_hal.recording as recording

    monkeypatch.setattr(recording, "PROGRESS_EVERY_S", 0.0)  # every poll, not twice a second
    record(_config(), "wipe", "adaptive", 1, out=tmp_path / "ds", registry=_registry(["retain"]))
    err = capsys.readouterr().err
    shown = re.findall(r"episode 1 \(seed 0\): (\d+\.\d)/2 s sim, (\d+) frames", err)
    assert len(shown) >= 10, err[-2000:]
    sims, frames = [float(t) for t, _ in shown], [int(n) for _, n in shown]
    assert sims == sorted(sims) and sims[-1] > sims[0]  # sim seconds advance within the episode
    assert frames == sorted(frames) and frames[-1] >= 10  # and so do the frames kept
    assert "kept 1, discarded 0" in err


def test_record_checks_its_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="controller"):
        record(_config(), "wipe", "learned", 1, out=tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="operator"):
        record(_config(), "wipe", "low", 1, operator="vr", out=tmp_path / "b", progress=False)
    for episodes in (0, -3):
        with pytest.raises(ConfigError, match="at least 1 episode"):
            record(_config(), "wipe", "low", episodes, out=tmp_path / "c", progress=False)
    with pytest.raises(ConfigError, match="max-seconds"):
        record(_config(), "wipe", "low", 1, out=tmp_path / "d", max_seconds=0.0, progress=False)
    assert not any((tmp_path / d).exists() for d in "abcd")  # nothing written


def test_cli_record_parses() -> None:
    from impact_hal.cli import build_parser

    args = build_parser().parse_args(
        ["record", "--config", str(WIPE), "--task", "wipe", "--controller", "high", "--episodes", "2", "--out", "x"]
    )
    assert (args.controller, args.episodes, args.operator, args.task) == ("high", 2, "scripted", "wipe")


def test_render_workers_record_the_same_frames_as_in_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Drawing the cameras in worker processes (one frame in flight while the physics steps on)
    changes nothing in the dataset: every frame's state, action, time and pixels are the same."""
    from impact_hal.dataset import LeRobotWriter

    seen: dict[int, list[tuple[Any, ...]]] = {0: [], 1: []}
    add_frame = LeRobotWriter.add_frame
    run = {"workers": 0}

    def spy(self: LeRobotWriter, frame: dict[str, Any], *a: Any, **k: Any) -> Any:
        seen[run["workers"]].append(
            (
                float(frame["timestamp"]),
                frame[STATE].tobytes(),
                frame[ACTION].tobytes(),
                *(np.asarray(frame[camera_key(c)]).tobytes() for c in ("wrist", "back")),
            )
        )
        return add_frame(self, frame, *a, **k)

    monkeypatch.setattr(LeRobotWriter, "add_frame", spy)
    for workers in (0, 1):
        run["workers"] = workers
        summary = record(
            _config(),
            "wipe",
            "adaptive",
            1,
            out=tmp_path / f"w{workers}",
            max_seconds=3.0,
            progress=False,
            telemetry=False,
            render_workers=workers,
            registry=_registry(["retain"]),
        )
        assert summary.kept == 1
    assert len(seen[0]) >= 10
    assert seen[0] == seen[1]
    with pytest.raises(ConfigError, match="--render-workers"):
        record(_config(), "wipe", "low", 1, out=tmp_path / "x", render_workers=-1, progress=False)
