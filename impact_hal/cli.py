"""The `impact` command: one entry point, one subcommand per job, `--help` everywhere."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

from impact_hal import __version__
from impact_hal.console import EXIT_INTERRUPTED, run_command
from impact_hal.console import native_stdout_to_stderr as _native_stdout_to_stderr
from impact_hal.errors import ImpactError

Handler = Callable[[argparse.Namespace], int]


REPO_ROOT = Path(__file__).resolve().parent.parent
BENCH_DIR = REPO_ROOT / "bench"


def _config_with_overrides(args: argparse.Namespace) -> Any:
    from impact_hal.config import ImpactConfig, load_config

    cfg = load_config(args.config) if getattr(args, "config", None) else ImpactConfig()
    options: dict[str, Any] = {}
    if getattr(args, "scene", None):
        options["scene"] = args.scene
    if getattr(args, "backend", None):
        cfg = cfg.with_backend(args.backend, **options)
    elif options:
        cfg = cfg.with_backend(cfg.backend.name, **options)
    return cfg


def cmd_check(args: argparse.Namespace) -> int:
    """Run the conformance suite on a backend."""
    from impact_hal.config import create_robot
    from impact_hal.testing.conformance import run_conformance

    cfg = _config_with_overrides(args)
    with _native_stdout_to_stderr():
        robot = create_robot(cfg)
        physics = False if args.no_physics else None
        report = run_conformance(robot, physics=physics, only=args.only)
    print(report.to_json() if args.json else report.table())
    return 0 if report.passed else 1


def cmd_info(args: argparse.Namespace) -> int:
    """Print the version, the registered backends and where the Panda model comes from."""
    from impact_hal.config import BUILTIN_BACKENDS, available_backends
    from impact_hal.model import find_panda_description

    info: dict[str, Any] = {"version": __version__, "python": sys.version.split()[0], "backends": {}}
    for name in available_backends():
        target = BUILTIN_BACKENDS.get(name, "entry point")
        module = target.partition(":")[0]
        importable = importlib.util.find_spec(module) is not None if ":" in target else True
        needs = {"mujoco": "mujoco", "pybullet": "pybullet", "fci": "pylibfranka"}.get(name)
        dep_ok = needs is None or importlib.util.find_spec(needs) is not None
        info["backends"][name] = {"target": target, "available": bool(importable and dep_ok)}
    try:
        info["panda_description"] = str(find_panda_description())
    except ImpactError as exc:
        info["panda_description"] = f"missing: {exc}"
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"impact_hal {info['version']} (python {info['python']})")
        print(f"panda model: {info['panda_description']}")
        for name, b in info["backends"].items():
            print(f"  {name:<9} {'ok' if b['available'] else 'not installed':<14} {b['target']}")
    return 0


def _load_bench(name: str) -> ModuleType:
    path = BENCH_DIR / f"{name}.py"
    if not path.is_file():
        found = (
            sorted(p.stem for p in BENCH_DIR.glob("*.py") if not p.stem.startswith("_")) if BENCH_DIR.is_dir() else []
        )
        raise ImpactError(f"unknown benchmark {name!r}; available: {found} (benchmarks live in {BENCH_DIR})")
    spec = importlib.util.spec_from_file_location(f"impact_bench_{name}", path)
    if spec is None or spec.loader is None:
        raise ImpactError(f"cannot load benchmark {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # as an import would: dataclasses resolve their module's annotations there
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(spec.name, None)
        raise
    return module


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark from bench/ and print its JSON result."""
    module = _load_bench(args.name)
    parser = argparse.ArgumentParser(prog=f"impact bench {args.name}")
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    if hasattr(module, "add_arguments"):
        module.add_arguments(parser)
    bench_args = parser.parse_args(args.rest)
    with _native_stdout_to_stderr():
        result = module.run(bench_args)
    print(json.dumps(result, indent=None if bench_args.json else 2))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Run the main demo: the MuJoCo wipe scene under the adaptive controller, saved to .rrd."""
    from impact_hal import demo

    return demo.main(args)


def cmd_record(args: argparse.Namespace) -> int:
    """Record scripted demonstrations in lockstep simulation to a LeRobot v3.0 dataset."""
    from impact_hal.recording import RecordInterruptedError, record

    cfg = _config_with_overrides(args)
    try:
        with _native_stdout_to_stderr():
            summary = record(
                cfg,
                args.task,
                args.controller,
                args.episodes,
                operator=args.operator,
                out=args.out,
                seed0=args.seed,
                max_seconds=args.max_seconds,
                resume=args.resume,
                telemetry=not args.no_telemetry,
                render_workers=args.render_workers,
            )
    except RecordInterruptedError as exc:
        print(f"impact: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(summary.to_json())
    return 0 if summary.kept else 1


def cmd_train(args: argparse.Namespace) -> int:
    """Train an Imp-ACT policy on a LeRobot v3.0 dataset (checkpoints, validation, resume)."""
    from impact_hal.learning.options import check_dataset

    check_dataset(args.dataset)  # before torch is imported: a wrong folder fails in a blink
    from impact_hal.learning.train import main_train

    return main_train(args)


def _add_train_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from impact_hal.learning.options import add_train_arguments

    p = sub.add_parser("train", help="train an Imp-ACT policy on a dataset", description=cmd_train.__doc__)
    add_train_arguments(p)
    p.set_defaults(func=cmd_train)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="impact", description="impact_hal: adaptive impedance for contact-rich tasks")
    parser.add_argument("--version", action="version", version=f"impact_hal {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("check", help="run the backend conformance suite", description=cmd_check.__doc__)
    p.add_argument("--backend", help="backend name (mock, mujoco, pybullet, fci, or an entry point)")
    p.add_argument("--scene", help="scene for simulated backends: empty, wipe, plug")
    p.add_argument("--config", help="TOML config file (default: built-in defaults)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--no-physics", action="store_true", help="skip checks that need physics (real-robot adapters)")
    p.add_argument("--only", nargs="+", help="run only these checks")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("info", help="show version, backends and model paths", description=cmd_info.__doc__)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("bench", help="run a benchmark from bench/ (prints JSON)", description=cmd_bench.__doc__)
    p.add_argument("name", help="benchmark name, e.g. control")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="benchmark options (see impact bench NAME --help)")
    p.set_defaults(func=cmd_bench)

    _add_train_parser(sub)
    from impact_hal.eval.cli import add_eval_parser  # light: the command imports lazily

    add_eval_parser(sub)
    from impact_hal.reproduce.cli import add_reproduce_parser  # light: the command imports lazily

    add_reproduce_parser(sub)
    from impact_hal.monitor.view import add_view_parser  # light: rerun is imported when the command runs

    add_view_parser(sub)
    from impact_hal.nodes.teleop_vr import add_teleop_parser  # light: the node starts when the command runs

    add_teleop_parser(sub)

    p = sub.add_parser("demo", help="run the main demo", description=cmd_demo.__doc__)
    p.add_argument("--config", default=str(REPO_ROOT / "configs" / "mujoco_wipe.toml"), help="TOML config")
    p.add_argument("--seconds", type=float, default=0.0, help="sim seconds to run (0: the whole task)")
    p.add_argument("--out", default="out/demo.rrd", help="rerun recording to write")
    p.set_defaults(func=cmd_demo)

    from impact_hal.nodes.graph import add_up_arguments, cmd_up

    p = sub.add_parser("up", help="start a graph of nodes (configs/graph/*.toml)", description=cmd_up.__doc__)
    add_up_arguments(p)
    p.set_defaults(func=cmd_up)
    p = sub.add_parser(
        "record", help="record scripted demonstrations to a LeRobot dataset", description=cmd_record.__doc__
    )
    p.add_argument("--config", default=str(REPO_ROOT / "configs" / "mujoco_wipe.toml"), help="TOML config")
    p.add_argument("--backend", help="backend name instead of the config's (mock, mujoco, pybullet, or an entry point)")
    p.add_argument("--task", default="wipe", help="task: wipe or plug")
    p.add_argument("--controller", default="adaptive", choices=("low", "high", "adaptive"), help="stiffness law")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (seeds --seed, --seed + 1, ...)")
    p.add_argument("--operator", default="scripted", choices=("scripted",), help="who teleoperates")
    p.add_argument("--out", required=True, help="dataset folder (new or empty; an existing dataset with --resume)")
    p.add_argument("--resume", action="store_true", help="append to the dataset in --out (same fps and features)")
    p.add_argument(
        "--no-telemetry", action="store_true", help="do not write the 1 kHz telemetry (out/telemetry/*.parquet)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--max-seconds", type=float, default=None, help="sim seconds per episode (default: the task's)")
    p.add_argument(
        "--render-workers",
        type=int,
        default=2,
        help="processes that draw the cameras while the physics steps on, the cameras dealt out over them "
        "(default 2; 0: draw in this process)",
    )
    p.set_defaults(func=cmd_record)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command: bad input and a user's Ctrl-C end in one line on stderr, never a traceback."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_command(lambda: args.func(args), args.command)


if __name__ == "__main__":
    sys.exit(main())
