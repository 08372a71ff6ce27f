"""The report of `impact reproduce`: DIR/results.json, DIR/results.md and DIR/plots/*.png.

Built only from the units' completion markers (their summaries), so it can be rewritten at any
time. The paper's numbers are quoted from its text (Sec. V and Fig. 5, the same figures as
`impact_hal.eval.report.PAPER`): reference columns, never computed here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from impact_hal.reproduce.stages import Reproduction

__all__ = ["SUCCESS_GAP", "write_report"]

SUCCESS_GAP = 0.20  # the target: a policy's success within 20 points of its operator's
METRICS = ("F_mean", "F_max", "P_vibr", "F_cross", "t_c", "k_st_contact_mean", "k_st_max")
UNITS = {"F_mean": "N", "F_max": "N", "P_vibr": "N^2", "F_cross": "N", "t_c": "s", "k_st_contact_mean": "N/m"}
UNITS["k_st_max"] = "N/m"
CITATION = "paper Sec. V / Fig. 5 (policy rollouts, 25 per policy, metrics over successful episodes)"


def _cell(stat: dict[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    m, s = stat["mean"], stat.get("std")
    digits = 3 if abs(m) < 10 else 4
    return f"{m:.{digits}g} +- {s:.2g}" if s else f"{m:.{digits}g}"


def _rate(a: dict[str, Any] | None) -> str:
    if not a:
        return "-"
    return f"{a['successes']}/{a['episodes']} ({100 * a['success_rate']:.0f} %)"


def _gather(r: Reproduction) -> dict[str, Any]:
    """Per task: record, train, k_st and eval summaries from the markers (None where not done)."""
    from impact_hal.eval.report import PAPER
    from impact_hal.reproduce.units import Unit

    def done(stage: str, task: str, cond: str | None) -> dict[str, Any] | None:
        return r.done(Unit(stage, task, cond, 0.0))

    tasks: dict[str, Any] = {}
    for task in r.tasks:
        scripted = done("scripted_eval", task, None)
        per: dict[str, Any] = {}
        for c in r.preset.run.conditions:
            pol = done("policy_eval", task, c)
            per[c] = {
                "record": done("record", task, c),
                "train": done("train", task, c),
                "policy": pol["conditions"][c] if pol else None,
                "scripted": scripted["conditions"][c] if scripted else None,
            }
            pa, sa = per[c]["policy"], per[c]["scripted"]
            gap = None
            if pa and sa and pa["success_rate"] is not None and sa["success_rate"] is not None:
                gap = pa["success_rate"] - sa["success_rate"]
            per[c]["success_gap"] = gap
            per[c]["within_target"] = None if gap is None else abs(gap) <= SUCCESS_GAP
        tasks[task] = {
            "conditions": per,
            "kst": done("kst", task, "adaptive"),
            "paper": PAPER.get(task, {}),
        }
    return tasks


def _task_md(task: str, t: dict[str, Any], conds: tuple[str, ...]) -> list[str]:
    paper = t["paper"]
    per = t["conditions"]
    head = [
        "metric",
        *(f"policy {c}" for c in conds),
        *(f"operator {c}" for c in conds),
        *(f"paper {c}" for c in conds),
    ]
    lines = [f"## {task}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    row = ["success"] + [_rate(per[c]["policy"]) for c in conds] + [_rate(per[c]["scripted"]) for c in conds]
    row += [f"{100 * paper['success_rate'][c]:.0f} %" if c in paper.get("success_rate", {}) else "" for c in conds]
    lines.append("| " + " | ".join(row) + " |")
    for name in METRICS:
        if task != "plug" and name == "F_cross":
            continue
        cells = [f"{name} [{UNITS[name]}]"]
        cells += [_cell((per[c]["policy"] or {}).get("successful", {}).get(name)) for c in conds]
        cells += [_cell((per[c]["scripted"] or {}).get("successful", {}).get(name)) for c in conds]
        cells += [f"{paper[name][c]:g}" if c in paper.get(name, {}) else "" for c in conds]
        lines.append("| " + " | ".join(cells) + " |")
    for phase, label in (
        ("k_st_contact", "k_st in contact, all episodes"),
        ("k_st_free", "k_st in free motion, all episodes"),
    ):
        cells = [f"{label} [N/m]"]
        cells += [_cell(((per[c]["policy"] or {}).get("kst_phases") or {}).get(phase)) for c in conds]
        cells += [_cell(((per[c]["scripted"] or {}).get("kst_phases") or {}).get(phase)) for c in conds]
        ref = {"k_st_contact": "adaptive: 377", "k_st_free": "adaptive: 317"}[phase]  # Sec. V-A, one episode
        cells += ["" for _ in conds[:-1]] + [ref]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f'Metrics: mean +- std over successful episodes ("-": none succeeded or no value); the paper\'s columns '
        f"are quoted from the {CITATION}; its k_st in contact / free motion (377 / 317 N/m) is one wiping "
        "episode (Sec. V-A).",
        "",
        "Policy success beside its scripted operator's under the same controller (target: within "
        f"{100 * SUCCESS_GAP:.0f} points):",
        "",
        "| condition | demos kept / run | policy | operator | policy - operator | within target |",
        "|---|---|---|---|---|---|",
    ]
    for c in conds:
        rec = per[c]["record"]
        gap = per[c]["success_gap"]
        demos = f"{rec['kept']} / {rec['episodes_run']}" if rec else "-"
        lines.append(
            f"| {c} | {demos} | {_rate(per[c]['policy'])} | "
            f"{_rate(per[c]['scripted'])} | {'-' if gap is None else f'{100 * gap:+.0f} points'} | "
            f"{'-' if per[c]['within_target'] is None else ('yes' if per[c]['within_target'] else 'no')} |"
        )
    k = t["kst"]
    lines += [""]
    if k is None:
        lines.append("k_st on held-out adaptive episodes: not computed yet.")
    elif k.get("pearson_r") is None:
        lines.append(f"k_st on held-out adaptive episodes: no correlation ({k.get('why')}).")
    else:
        lines.append(
            f"k_st on held-out adaptive episodes {k['held_out_episodes']} (open loop, every {k['frame_stride']}th "
            f"frame, {k['frames']} frames): Pearson r = {k['pearson_r']:.3f} (target >= 0.7), RMSE "
            f"{k['rmse']:.1f} N/m; predicted mean {k['pred_mean']:.0f} N/m against demonstrated "
            f"{k['demo_mean']:.0f} +- {k['demo_std']:.0f} N/m; inference {k['inference_ms_median']:.1f} ms per "
            f"query (median, p95 {k['inference_ms_p95']:.1f} ms, 1 thread; target <= 40 ms)."
        )
    lines.append("")
    return lines


def _plots(r: Reproduction, tasks: dict[str, Any]) -> list[str]:
    try:
        import matplotlib
    except ImportError:
        return []
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = r.out / "plots"
    out.mkdir(parents=True, exist_ok=True)
    conds = r.preset.run.conditions
    files: list[str] = []
    for task, t in tasks.items():
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        x = range(len(conds))
        for ax, name in zip(axes, ("success_rate", "F_mean", "F_max"), strict=True):
            for j, (who, label) in enumerate((("policy", "policy"), ("scripted", "operator"), ("paper", "paper"))):
                vals = []
                for c in conds:
                    if who == "paper":
                        v = t["paper"].get(name, {}).get(c)
                    else:
                        a = t["conditions"][c][who]
                        v = (
                            None
                            if a is None
                            else (a["success_rate"] if name == "success_rate" else a["successful"][name]["mean"])
                        )
                    vals.append(math.nan if v is None else v)
                ax.bar([i + 0.27 * (j - 1) for i in x], vals, width=0.27, label=label)
            ax.set_xticks(list(x), conds)
            ax.set_title(f"{task}: {name}")
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{task}_metrics.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(str(path))
        kst_file = r.kst_dir(task) / "kst.json"
        if t["kst"] and t["kst"].get("frames") and kst_file.is_file():
            import json

            k = json.loads(kst_file.read_text())
            fig, ax = plt.subplots(figsize=(4.5, 4))
            ax.scatter(k["demonstrated"], k["predicted"], s=6, alpha=0.5)
            lo, hi = min(k["demonstrated"] + k["predicted"]), max(k["demonstrated"] + k["predicted"])
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            ax.set_xlabel("demonstrated k_st [N/m]")
            ax.set_ylabel("predicted k_st [N/m]")
            r_txt = "n/a" if k["pearson_r"] is None else f"{k['pearson_r']:.2f}"
            ax.set_title(f"{task}: held-out adaptive, r = {r_txt}")
            fig.tight_layout()
            path = out / f"{task}_kst.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            files.append(str(path))
    return files


def write_report(r: Reproduction) -> dict[str, Any]:
    """Write DIR/results.json, DIR/results.md and DIR/plots/; returns the results dict."""
    import json

    from impact_hal.reproduce.units import write_json_atomic

    tasks = _gather(r)
    plots = _plots(r, tasks)
    conds = r.preset.run.conditions
    run_json = r.out / "run.json"
    run = json.loads(run_json.read_text()) if run_json.is_file() else {}
    lines = [
        f"# impact reproduce: preset {r.preset.name}",
        "",
        f"Command: `{run.get('command', '')}`; commit `{run.get('git', {}).get('commit', '?')}`"
        f"{' (dirty)' if run.get('git', {}).get('dirty') else ''}; details in run.json.",
        "",
        f"Each policy was trained on its own controller's demonstrations ({r.preset.record.episodes} kept per "
        f"condition, cameras {r.preset.record.camera_size[0]}x{r.preset.record.camera_size[1]}, "
        f"{r.preset.train.steps} steps) and rolled out {r.preset.eval.episodes} times (seeds from "
        f"{r.preset.eval.seed}); the scripted operator ran {r.preset.eval.scripted_episodes} episodes per "
        "controller on the same seeds.",
        "",
    ]
    for task, t in tasks.items():
        lines += _task_md(task, t, conds)
    lines += [f"![{Path(p).stem}](plots/{Path(p).name})" for p in plots]
    results = {"preset": r.preset.to_dict(), "tasks": tasks, "plots": plots, "run": run}
    (r.out / "results.md").write_text("\n".join(lines) + "\n")
    write_json_atomic(r.out / "results.json", results)
    return results
