"""The stages of `impact reproduce`: record, train, k_st check, policy and scripted eval, report.

Every unit of work (one task and condition of one stage) writes into its own folder under the
run's ``DIR`` and, only once that output is complete, a completion marker
``DIR/.done/<unit>.json`` (its summary, written to a temp file and renamed, so a marker is
never half written). A re-run skips every unit with a marker. A unit without one is started
over: its folder is removed first (record, k_st, eval), except training, which continues from
its last checkpoint (checkpoints are themselves written to a temp folder and renamed, and a
resumed run continues exactly as an uninterrupted one, docs/training.md).

Layout: ``data/<task>/<cond>/`` (LeRobot dataset), ``train/<task>/<cond>/`` (checkpoints),
``kst/<task>/kst.json``, ``eval/<task>/policy_<cond>/`` and ``eval/<task>/scripted/`` (what
`impact eval` writes), ``logs/<unit>.log``, ``run.json``, and the report (`report.py`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from impact_hal.errors import ImpactError
from impact_hal.reproduce.presets import Preset
from impact_hal.reproduce.units import Unit, write_json_atomic

__all__ = ["STAGES", "Reproduction", "Unit", "write_json_atomic"]

# Prior seconds per unit of work on a 2-core CPU (measured for the cpu preset, docs/reproduce.md),
# only for the first ETA; once a unit of a stage has finished, its measured rate replaces them.
PRIOR_S = {"record": 30.0, "train": 0.7, "kst": 0.05, "policy_eval": 90.0, "scripted_eval": 8.0}


def _clean(v: Any) -> Any:
    """JSON-safe: non-finite floats become None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def _fresh(path: Path) -> Path:
    """`path` emptied: whatever an unfinished earlier attempt left there is removed."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def _fmt_s(s: float) -> str:
    s = max(0, round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Reproduction:
    """The plan and its execution for one preset, tasks and output folder."""

    def __init__(self, preset: Preset, tasks: tuple[str, ...], out: Path, *, console: TextIO | None = None) -> None:
        self.preset, self.tasks, self.out = preset, tasks, Path(out)
        self.console = sys.stderr if console is None else console

    # ------------------------------------------------------------------ layout
    def data_dir(self, task: str, cond: str) -> Path:
        return self.out / "data" / task / cond

    def train_dir(self, task: str, cond: str) -> Path:
        return self.out / "train" / task / cond

    def kst_dir(self, task: str) -> Path:
        return self.out / "kst" / task

    def policy_eval_dir(self, task: str, cond: str) -> Path:
        return self.out / "eval" / task / f"policy_{cond}"

    def scripted_eval_dir(self, task: str) -> Path:
        return self.out / "eval" / task / "scripted"

    def marker(self, unit: Unit) -> Path:
        return self.out / ".done" / f"{unit.slug}.json"

    def log_path(self, unit: Unit) -> Path:
        return self.out / "logs" / f"{unit.slug}.log"

    # ------------------------------------------------------------------ plan
    def plan(self) -> list[Unit]:
        """Every unit, in the order they run (each depends only on earlier ones)."""
        p = self.preset
        conds = p.run.conditions
        units: list[Unit] = []
        for task in self.tasks:
            units += [Unit("record", task, c, float(p.demos(task))) for c in conds]
        for task in self.tasks:
            units += [Unit("train", task, c, float(p.train.steps)) for c in conds]
            if "adaptive" in conds:
                held = max(1, round(p.demos(task) * p.train.val_fraction))
                frames = min(p.kst.max_frames, held * 1500 // p.kst.frame_stride)
                units.append(Unit("kst", task, "adaptive", float(frames)))
        for task in self.tasks:
            units += [Unit("policy_eval", task, c, float(p.eval.episodes) / p.eval.workers) for c in conds]
            if p.eval.scripted_episodes:
                units.append(Unit("scripted_eval", task, None, p.eval.scripted_episodes * len(conds) / p.eval.workers))
        return units

    def done(self, unit: Unit) -> dict[str, Any] | None:
        """The unit's summary when it has finished (its marker), else None."""
        m = self.marker(unit)
        return json.loads(m.read_text()) if m.is_file() else None

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        """Run every unit that has no marker, then the report; returns the report's results."""
        from impact_hal.reproduce.report import write_report

        units = self.plan()
        todo = [u for u in units if self.done(u) is None]
        self._say(
            f"reproduce {self.preset.name}: {len(units)} units, {len(units) - len(todo)} already done, "
            f"{len(todo)} to run; logs in {self.out / 'logs'}"
        )
        t0 = time.perf_counter()
        spent: dict[str, float] = {}
        worked: dict[str, float] = {}
        for i, unit in enumerate(todo, start=1):
            self._say(f"[{i}/{len(todo)}] {unit.name}: started (progress: tail -f {self.log_path(unit)})")
            u0 = time.perf_counter()
            summary = self._run_unit(unit)
            dt = time.perf_counter() - u0
            spent[unit.stage] = spent.get(unit.stage, 0.0) + dt
            worked[unit.stage] = worked.get(unit.stage, 0.0) + unit.work
            eta = sum(self._rate(u.stage, spent, worked) * u.work for u in todo[i:])
            self._say(
                f"[{i}/{len(todo)}] {unit.name}: done in {_fmt_s(dt)} ({summary.get('brief', '')}); "
                f"elapsed {_fmt_s(time.perf_counter() - t0)}, ETA {_fmt_s(eta)}"
            )
        results = write_report(self)
        self._say(
            f"reproduce {self.preset.name}: done in {_fmt_s(time.perf_counter() - t0)}; {self.out / 'results.md'}"
        )
        return results

    @staticmethod
    def _rate(stage: str, spent: dict[str, float], worked: dict[str, float]) -> float:
        if worked.get(stage):
            return spent[stage] / worked[stage]
        prior_done = sum(PRIOR_S[s] * w for s, w in worked.items())
        scale = sum(spent.values()) / prior_done if prior_done > 0 else 1.0
        return PRIOR_S[stage] * scale

    def _run_unit(self, unit: Unit) -> dict[str, Any]:
        log_path = self.log_path(unit)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a", buffering=1) as log, contextlib.redirect_stderr(log):
            print(f"--- {unit.name} started {time.strftime('%Y-%m-%d %H:%M:%S')}", file=log)
            t = time.perf_counter()
            summary = STAGES[unit.stage](self, unit, log)
            summary = _clean({**summary, "wall_seconds": time.perf_counter() - t, "unit": unit.name})
            print(f"--- {unit.name} finished in {summary['wall_seconds']:.1f} s", file=log)
        write_json_atomic(self.marker(unit), summary)
        return summary

    def _say(self, line: str) -> None:
        print(line, file=self.console, flush=True)


# ---------------------------------------------------------------------- the stages


def _record(r: Reproduction, unit: Unit, log: TextIO) -> dict[str, Any]:
    """Scripted demonstrations under the unit's controller, with the preset's cameras, until the
    preset's count is kept (discarded or failed episodes are made up for, within a budget)."""
    from impact_hal.config import load_config
    from impact_hal.eval.runner import default_config_path
    from impact_hal.recording import record
    from impact_hal.types import CameraSpec

    p = r.preset.record
    task, cond = unit.task, str(unit.condition)
    h, w = p.camera_size
    cfg = load_config(default_config_path(task))
    cfg = dataclasses.replace(cfg, cameras=(CameraSpec("wrist", h, w), CameraSpec("back", h, w)))
    out = r.data_dir(task, cond)
    target = r.preset.demos(task)
    budget = target + math.ceil(target * p.extra_fraction)
    kept = ran = 0
    seed = p.seed
    rounds: list[dict[str, Any]] = []
    while kept < target and ran < budget:
        n = min(target - kept, budget - ran)
        if kept == 0:  # nothing kept yet (or a killed attempt's leftovers): start the dataset afresh
            _fresh(out)
        s = record(cfg, task, cond, n, out=out, seed0=seed, max_seconds=p.max_seconds, resume=kept > 0, telemetry=False)
        rounds.append({"seed0": seed, "episodes": n, "kept": s.kept, "sim_seconds": s.sim_seconds})
        kept, ran, seed = kept + s.kept, ran + n, seed + n
        print(f"record {task}/{cond}: kept {kept}/{target} after {ran} episode(s)", file=log, flush=True)
    if kept == 0:
        raise ImpactError(f"record {task}/{cond}: the scripted operator kept no demonstration in {ran} episode(s)")
    return {
        "brief": f"kept {kept}/{target} of {ran} episodes",
        "kept": kept,
        "target": target,
        "episodes_run": ran,
        "seeds": [p.seed, p.seed + ran - 1],
        "operator_success_rate": kept / ran,
        "rounds": rounds,
        "camera_size": [h, w],
    }


def _train(r: Reproduction, unit: Unit, log: TextIO) -> dict[str, Any]:
    """One policy on the unit's dataset, the code `impact train` runs; resumes its own checkpoints."""
    import torch

    from impact_hal.learning.config import PRESETS
    from impact_hal.learning.train import train

    p = r.preset.train
    overrides = {**PRESETS[p.act_preset], "image_size": tuple(r.preset.record.camera_size), **p.act}
    threads = torch.get_num_threads()
    if p.num_threads:
        torch.set_num_threads(p.num_threads)
    try:
        res = train(
            r.data_dir(unit.task, str(unit.condition)),
            r.train_dir(unit.task, str(unit.condition)),
            p.steps,
            p.batch_size,
            config=overrides,
            seed=p.seed,
            val_fraction=p.val_fraction,
            val_every=p.val_every,
            save_every=p.save_every,
            log_every=p.log_every,
            keep_last=2,
            device=None if p.device == "auto" else p.device,
            amp=p.amp,
            resume=True,
            progress=True,
        )
    finally:
        torch.set_num_threads(threads)
    return {
        "brief": f"step {res.step}, loss {res.train_metrics.get('loss', float('nan')):.3g}",
        "step": res.step,
        "checkpoint": str(res.checkpoint),
        "train_metrics": res.train_metrics,
        "val_metrics": res.val_metrics,
        "seed": p.seed,
    }


def _kst(r: Reproduction, unit: Unit, log: TextIO) -> dict[str, Any]:
    """Open-loop k_st on the adaptive policy's held-out episodes (its own validation split): the
    first action of each predicted chunk, clamped to [k_min, k_max] as the controller would apply
    it, against the demonstrated k_st of that frame; Pearson r, RMSE, and ms per query (1 thread,
    as in an eval worker)."""
    import numpy as np
    import torch

    from impact_hal.config import load_config
    from impact_hal.eval.runner import default_config_path
    from impact_hal.learning.checkpoint import load_checkpoint
    from impact_hal.learning.config import ACTION_KST
    from impact_hal.learning.lerobot_source import LeRobotDatasetSource
    from impact_hal.learning.policy import ImpACTPolicy

    task = unit.task
    ctrl = load_config(default_config_path(task)).controller
    ck = load_checkpoint(r.train_dir(task, "adaptive"), with_training_state=True)
    held = [int(e) for e in (ck.training_state or {}).get("val_episodes", [])]
    out = _fresh(r.kst_dir(task))
    base = {"held_out_episodes": held, "checkpoint": str(ck.path)}
    if not held:
        result = {**base, "pearson_r": None, "frames": 0, "why": "no held-out episode (fewer than 2 demonstrations)"}
        write_json_atomic(out / "kst.json", result)
        return {"brief": "no held-out episode", **result}
    policy = ImpACTPolicy(ck.model, ck.normalizer, "cpu", k_min=ctrl.k_min, k_max=ctrl.k_max)
    source = LeRobotDatasetSource(r.data_dir(task, "adaptive"), camera_names=policy.config.camera_names)
    stride, budget = r.preset.kst.frame_stride, r.preset.kst.max_frames
    per_ep = max(1, budget // len(held))
    pred: list[float] = []
    demo: list[float] = []
    ms: list[float] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for ep in held:
            state, action = source.low_dim(ep)
            for f in list(range(0, len(state), stride))[:per_ep]:
                images = source.images(ep, f)
                t = time.perf_counter()
                chunk = policy.predict_chunk(images, state[f])
                ms.append((time.perf_counter() - t) * 1e3)
                pred.append(float(np.clip(chunk[0, ACTION_KST], ctrl.k_min, ctrl.k_max)))
                demo.append(float(action[f, ACTION_KST]))
            print(f"kst {task}: episode {ep}: {len(pred)} frames so far", file=log, flush=True)
    finally:
        torch.set_num_threads(threads)
    p_arr, d_arr = np.asarray(pred), np.asarray(demo)
    r_val = float(np.corrcoef(p_arr, d_arr)[0, 1]) if p_arr.std() > 0 and d_arr.std() > 0 else None
    result = {
        **base,
        "frames": len(pred),
        "frame_stride": stride,
        "pearson_r": r_val,
        "why": None if r_val is not None else "constant predicted or demonstrated k_st",
        "rmse": float(np.sqrt(np.mean((p_arr - d_arr) ** 2))),
        "pred_mean": float(p_arr.mean()),
        "demo_mean": float(d_arr.mean()),
        "demo_std": float(d_arr.std()),
        "pred_std": float(p_arr.std()),
        "inference_ms_median": float(np.median(ms)),
        "inference_ms_p95": float(np.percentile(ms, 95)),
        "predicted": pred,
        "demonstrated": demo,
    }
    write_json_atomic(out / "kst.json", result)
    brief = f"r = {r_val:.2f}" if r_val is not None else "r undefined"
    return {
        "brief": f"{brief} on {len(pred)} held-out frames",
        **{k: v for k, v in result.items() if k not in ("predicted", "demonstrated")},
    }


def _kst_phases(paths: list[str]) -> dict[str, Any]:
    """Mean k_st the controller applied in contact and in free motion, per episode telemetry file
    (contact as the metrics decide it, from |F_ext|), then averaged over the episodes."""
    import numpy as np

    from impact_hal.eval.metrics import contact_stretches, stretch_mask
    from impact_hal.eval.telemetry import read_telemetry

    contact: list[float] = []
    free: list[float] = []
    for path in paths:
        cols, meta = read_telemetry(path)
        f = np.stack([cols[k] for k in ("fx", "fy", "fz")], axis=1)
        inside = stretch_mask(len(f), contact_stretches(np.linalg.norm(f, axis=1), float(meta["dt"])))
        k = np.asarray(cols["k_st"], dtype=np.float64)
        if inside.any():
            contact.append(float(k[inside].mean()))
        if (~inside).any():
            free.append(float(k[~inside].mean()))

    def stat(v: list[float]) -> dict[str, Any]:
        return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v)) if v else None, "n": len(v)}

    return {"k_st_contact": stat(contact), "k_st_free": stat(free)}


def _eval_summary(res: dict[str, Any]) -> dict[str, Any]:
    conds = {c: {k: v for k, v in a.items()} for c, a in res["conditions"].items()}
    per_ep = res["per_episode"]
    for c, eps in per_ep.items():
        paths = [e["path"] for e in eps if e.get("path")]
        conds[c]["kst_phases"] = _kst_phases(paths)
        walls = [e["t_end"] - e["t_start"] for e in eps if "t_end" in e]
        conds[c]["episode_wall_seconds_mean"] = sum(walls) / len(walls) if walls else None
    return {
        "wall_seconds_eval": res["wall_seconds"],
        "sim_seconds": res["sim_seconds"],
        "episodes": res["episodes"],
        "seed": res["seed"],
        "workers": res["workers"],
        "conditions": conds,
    }


def _policy_eval(r: Reproduction, unit: Unit, log: TextIO) -> dict[str, Any]:
    """`impact eval --policy` of the unit's policy under its own condition: adaptive runs the
    `learned` law on the predicted k_st, low / high their fixed K."""
    from impact_hal.eval.runner import EvalSpec, run_eval
    from impact_hal.learning.checkpoint import find_checkpoint

    e = r.preset.eval
    task, cond = unit.task, str(unit.condition)
    checkpoint = find_checkpoint(r.train_dir(task, cond))  # the trained policy's final checkpoint
    spec = EvalSpec(
        task=task,
        controllers=(cond,),
        episodes=e.episodes,
        seed=e.seed,
        workers=e.workers,
        out=_fresh(r.policy_eval_dir(task, cond)),
        max_seconds=e.episode_seconds(unit.task),
        policy=str(checkpoint),
        device=e.device,
    )
    summary = _eval_summary(run_eval(spec, log=log))
    a = summary["conditions"][cond]
    return {"brief": f"success {a['successes']}/{a['episodes']}", "checkpoint": str(checkpoint), **summary}


def _scripted_eval(r: Reproduction, unit: Unit, log: TextIO) -> dict[str, Any]:
    """The scripted operator under each condition's controller, on the policies' eval seeds."""
    from impact_hal.eval.runner import EvalSpec, run_eval

    e = r.preset.eval
    spec = EvalSpec(
        task=unit.task,
        controllers=tuple(r.preset.run.conditions),
        episodes=e.scripted_episodes,
        seed=e.seed,
        workers=e.workers,
        out=_fresh(r.scripted_eval_dir(unit.task)),
        max_seconds=e.episode_seconds(unit.task),
    )
    summary = _eval_summary(run_eval(spec, log=log))
    brief = ", ".join(f"{c} {a['successes']}/{a['episodes']}" for c, a in summary["conditions"].items())
    return {"brief": f"success {brief}", **summary}


STAGES: dict[str, Callable[[Reproduction, Unit, TextIO], dict[str, Any]]] = {
    "record": _record,
    "train": _train,
    "kst": _kst,
    "policy_eval": _policy_eval,
    "scripted_eval": _scripted_eval,
}
