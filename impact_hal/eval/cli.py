"""`impact eval`: the parser (registered by `impact_hal.cli.build_parser`) and its handler.

Imports nothing heavy at module level: the runner, simulators and matplotlib load when the
command runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_eval_parser", "cmd_eval"]


def cmd_eval(args: argparse.Namespace) -> int:
    """Run seeded episodes per controller in worker processes and report the paper's metrics."""
    from impact_hal.console import native_stdout_to_stderr as _native_stdout_to_stderr
    from impact_hal.eval.runner import EvalSpec, run_eval, summary_json

    spec = EvalSpec(
        task=args.task,
        controllers=tuple(args.controller),
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        out=Path(args.out),
        config=Path(args.config) if args.config else None,
        max_seconds=args.max_seconds,
        operator=args.operator,
        policy=args.policy,
        graph=args.graph,
        device=args.device,
    )
    spec.check()  # bad input: one line (ConfigError), before anything is written
    with _native_stdout_to_stderr():
        res = run_eval(spec)
    if args.json:
        print(json.dumps(summary_json(res)))
    else:
        print((Path(args.out) / "results.md").read_text(), end="")
        print(f"wrote {res['files']['json']}, {res['files']['table']} and {len(res['files']['plots'])} plot(s)")
    errors = sum(c["errors"] for c in res["conditions"].values())
    return 1 if errors else 0


def add_eval_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `eval` subcommand to the `impact` parser's subparsers."""
    p = sub.add_parser(
        "eval", help="evaluate low / high / adaptive stiffness on a task (paper metrics)", description=cmd_eval.__doc__
    )
    p.add_argument("--task", required=True, help="task: wipe or plug")
    p.add_argument(
        "--controller",
        nargs="+",
        default=["low", "high", "adaptive"],
        metavar="LAW[:KEY=VALUE,...]",
        help="controllers (default: low high adaptive); LAW:key=value,... overrides [controller] keys, "
        "e.g. adaptive:direction_tangential=true (docs/stiffness.md)",
    )
    who = p.add_mutually_exclusive_group()
    who.add_argument("--operator", default="scripted", help="who teleoperates (default scripted)")
    who.add_argument(
        "--policy",
        default=None,
        metavar="CKPT",
        help="roll out this trained policy (checkpoint or training folder) instead of the operator, "
        "under its one --controller: adaptive runs the learned law on the policy's k_st, low/high their fixed K",
    )
    p.add_argument(
        "--graph",
        action="store_true",
        help="with --policy: run it as the policy node over Zenoh (its own process per episode, lockstep on "
        "loopback) instead of in-process; the same seed gives the same result (docs/eval.md)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="with --policy, in-process: where the policy runs, cpu (default), auto (CUDA when present), cuda, "
        "cuda:N; each worker loads it there",
    )
    p.add_argument("--episodes", type=int, default=25, help="episodes per controller (default 25, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (then seed + 1, ...)")
    p.add_argument("--workers", type=int, default=1, help="worker processes, each with its own simulator")
    p.add_argument("--out", required=True, help="output folder (telemetry/, results.json, results.md, plots)")
    p.add_argument("--config", default=None, help="TOML config (default configs/tasks/<task>.toml)")
    p.add_argument("--max-seconds", type=float, default=None, help="sim seconds per episode (default: the task's)")
    p.add_argument("--json", action="store_true", help="print one JSON object with the per-controller metrics")
    p.set_defaults(func=cmd_eval)
