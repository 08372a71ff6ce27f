"""`impact reproduce`: the parser (registered by `impact_hal.cli.build_parser`) and its handler.

Imports nothing heavy at module level: torch, the simulators and matplotlib load when it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from impact_hal.errors import ConfigError
from impact_hal.reproduce.presets import Preset

__all__ = ["add_reproduce_parser", "cmd_reproduce", "run_metadata"]

REPO_ROOT = Path(__file__).resolve().parent.parent.parent


def _git() -> dict[str, Any]:
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=REPO_ROOT, capture_output=True, text=True, timeout=20).stdout.strip()

    try:
        return {"commit": git("rev-parse", "HEAD") or None, "dirty": bool(git("status", "--porcelain"))}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _versions() -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, Any] = {"python": sys.version.split()[0]}
    for pkg in ("impact_hal", "torch", "mujoco", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        "node": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }
    try:
        import torch

        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        info["cuda"] = None
    return info


def _seeds(preset: Preset, tasks: tuple[str, ...]) -> dict[str, Any]:
    """Every seed the run uses (the record stage adds the seeds it actually ran to its marker)."""
    r, e = preset.record, preset.eval
    return {
        "record_first_seed": r.seed,
        "record_seed_budget": {
            t: [r.seed, r.seed + preset.demos(t) + int(preset.demos(t) * r.extra_fraction + 0.999) - 1] for t in tasks
        },
        "train_seed": preset.train.seed,
        "held_out_split_seed": preset.train.seed,
        "eval_seeds": [e.seed, e.seed + e.episodes - 1],
        "scripted_eval_seeds": [e.seed, e.seed + e.scripted_episodes - 1] if e.scripted_episodes else [],
    }


def run_metadata(preset: Preset, tasks: tuple[str, ...], argv: list[str]) -> dict[str, Any]:
    """What DIR/run.json records: command, git commit and dirty flag, the resolved preset, seeds,
    versions and the machine."""
    return {
        "command": shlex.join(["impact", *argv]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git": _git(),
        "preset": preset.to_dict(),
        "tasks": list(tasks),
        "seeds": _seeds(preset, tasks),
        "versions": _versions(),
        "machine": _machine(),
    }


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Record demonstrations per task and condition, train one policy per dataset, roll each out
    and report beside the paper's table; resumable (a re-run skips what is done)."""
    from impact_hal.console import native_stdout_to_stderr
    from impact_hal.eval.runner import check_out_dir
    from impact_hal.reproduce.presets import load_preset
    from impact_hal.reproduce.stages import Reproduction, write_json_atomic
    from impact_hal.tasks.registry import TASKS

    preset = load_preset(args.preset)
    tasks = tuple(args.tasks) if args.tasks else preset.run.tasks
    for t in tasks:
        if t not in TASKS:
            raise ConfigError(f"--tasks: unknown task {t!r}; known tasks: {sorted(TASKS)}")
        if t not in preset.record.episodes:
            raise ConfigError(f"preset {preset.name!r}: [record].episodes has no count for task {t!r}")
    if len(set(tasks)) != len(tasks):
        raise ConfigError(f"--tasks: task listed twice: {list(tasks)}")
    out = Path(args.out)
    check_out_dir(out)
    argv = ["reproduce", "--preset", str(args.preset), "--tasks", *tasks, "--out", str(out)]
    meta = run_metadata(preset, tasks, argv)
    run_json = out / "run.json"
    if run_json.is_file():  # resuming: the same preset, or the markers would mean something else
        before = json.loads(run_json.read_text())
        if before.get("preset", {}) | {"path": None} != meta["preset"] | {"path": None}:
            raise ConfigError(
                f"--out {out}: holds a run of another preset ({before['preset'].get('name')}); use a new folder"
            )
        meta = {**before, "tasks": sorted(set(before.get("tasks", [])) | set(tasks))}
        meta["resumed"] = [
            *before.get("resumed", []),
            {"at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "git": _git()},
        ]
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_json, meta)
    with native_stdout_to_stderr():
        results = Reproduction(preset, tasks, out).run()
    if args.json:
        print(json.dumps({"out": str(out), "results": str(out / "results.json"), "tasks": list(results["tasks"])}))
    else:
        print((out / "results.md").read_text(), end="")
    return 0


def add_reproduce_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `reproduce` subcommand to the `impact` parser's subparsers."""
    p = sub.add_parser(
        "reproduce",
        help="the paper's experiment end to end: demonstrations, policies, rollouts, table",
        description=cmd_reproduce.__doc__,
    )
    p.add_argument("--preset", required=True, help="paper, cpu, smoke (configs/reproduce/) or a TOML path")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks (default: the preset's, wipe plug)")
    p.add_argument("--out", required=True, help="run folder (resumes the run already there)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=cmd_reproduce)
