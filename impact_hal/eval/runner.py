"""`impact eval`: seeded episodes per controller in worker processes, telemetry, metrics, report.

Each worker process (spawned, so no engine state is inherited) builds its simulator once and
reuses it for every episode it gets (`run_episode` resets it to the episode's seed). Episodes are
jobs (controller, seed), seeds S, S+1, ..., S+N-1 for every controller, so the same scene and
operator variation are compared across controllers. A worker writes the episode's 1 kHz
telemetry to ``DIR/telemetry/<controller>/episode_<seed:06d>.parquet`` and returns a small
summary; the metrics are computed in the parent FROM those files (`metrics.episode_metrics`).

With a policy (`EvalSpec.policy`) the episodes are policy rollouts: in-process by default
(`rollout.run_policy_episode`), or with `EvalSpec.graph` as the deployed graph, the worker
being the controller node and the policy node a process of its own per episode, over Zenoh
(`graph.run_graph_episode`; its output in ``DIR/logs/<controller>/episode_<seed:06d>.policy.log``).
Both give the same result (docs/eval.md).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from impact_hal.errors import ConfigError

__all__ = [
    "CONTROLLERS",
    "OPERATORS",
    "Condition",
    "EvalSpec",
    "aggregate",
    "check_out_dir",
    "default_config_path",
    "episode_log_path",
    "episode_telemetry_path",
    "eval_config",
    "parse_condition",
    "run_eval",
]

CONTROLLERS = ("low", "high", "adaptive")
OPERATORS = ("scripted",)
REPO_ROOT = Path(__file__).resolve().parent.parent.parent
# metrics that only mean something for some tasks; the others apply to every task
APPLIES: dict[str, tuple[str, ...]] = {"F_cross": ("plug",)}


@dataclass(frozen=True)
class Condition:
    """One evaluated controller: a stiffness law plus `[controller]` overrides, written on the
    command line as ``LAW`` or ``LAW:key=value,key=value`` (e.g. ``adaptive:x_err_norm=along_motion``
    for a variant of Algorithm 1; see docs/stiffness.md). `name` is that text, used as-is in the
    results and the telemetry folder."""

    name: str
    law: str
    overrides: tuple[tuple[str, Any], ...] = ()

    def controller_config(self, base: Any) -> Any:
        """`base` (a ControllerConfig) with this condition's overrides, validated as a config file is."""
        from impact_hal.config import ControllerConfig

        values = {**dataclasses.asdict(base), **dict(self.overrides), "stiffness": self.law}
        try:
            return ControllerConfig(**values)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"condition {self.name!r}: {exc}") from None


def _value(text: str) -> Any:
    """A value as a config file would write it (true, 0.5, "step"); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def parse_condition(text: str) -> Condition:
    """``LAW`` or ``LAW:key=value,...`` -> Condition; one-line ConfigError on bad input."""
    from impact_hal.config import ControllerConfig

    law, colon, rest = text.partition(":")
    if law not in CONTROLLERS:
        raise ConfigError(f"unknown controller {law!r} in {text!r}; valid: {list(CONTROLLERS)}")
    fields = {f.name for f in dataclasses.fields(ControllerConfig)} - {"stiffness"}
    overrides: list[tuple[str, Any]] = []
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ConfigError(f"condition {text!r}: expected key=value, got {item!r}")
        if key not in fields:
            raise ConfigError(f"condition {text!r}: unknown [controller] key {key!r}; valid: {sorted(fields)}")
        overrides.append((key, _value(val)))
    if colon and not overrides:
        raise ConfigError(f"condition {text!r}: nothing after ':'")
    return Condition(text, law, tuple(overrides))


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation run: what `impact eval` was asked for, checked (`check`)."""

    task: str
    controllers: tuple[str, ...]
    episodes: int
    seed: int
    workers: int
    out: Path
    config: Path | None = None  # None: configs/tasks/<task>.toml, else configs/mujoco_<task>.toml
    max_seconds: float | None = None
    operator: str = "scripted"
    policy: str | None = None
    graph: bool = False  # the policy as the policy node over Zenoh (graph.py), not in-process
    device: str = "cpu"  # where an in-process policy runs: cpu, auto (CUDA when present), cuda, cuda:N

    def check(self) -> None:
        """Raise `ConfigError` (one line) on bad input; writes nothing."""
        from impact_hal.tasks.registry import TASKS

        if self.task not in TASKS:
            raise ConfigError(f"unknown task {self.task!r}; known tasks: {sorted(TASKS)}")
        if not self.controllers:
            raise ConfigError(f"--controller needs at least one of {list(CONTROLLERS)}")
        from impact_hal.config import ControllerConfig

        for c in self.controllers:
            parse_condition(c).controller_config(ControllerConfig())
        if len(set(self.controllers)) != len(self.controllers):
            raise ConfigError(f"controller listed twice: {list(self.controllers)}")
        if self.graph and self.policy is None:
            raise ConfigError("--graph runs the policy as the policy node over Zenoh: give --policy CKPT")
        if not is_device(self.device):
            raise ConfigError(f"--device {self.device!r}; valid: {', '.join(DEVICES)}, cuda:N")
        if self.device != "cpu" and self.policy is None:
            raise ConfigError("--device places a policy: give --policy CKPT (the scripted operator needs no device)")
        if self.graph and self.device != "cpu":
            raise ConfigError("--device applies to the in-process policy; with --graph the policy node runs on the CPU")
        if self.graph and importlib.util.find_spec("zenoh") is None:
            raise ConfigError("--graph needs eclipse-zenoh: pip install 'impact_hal[transport]'")
        if self.policy is not None:
            from impact_hal.eval.rollout import POLICY_LAWS

            if not Path(self.policy).is_dir():
                raise ConfigError(f"--policy {self.policy}: not a checkpoint or training folder")
            resolve_checkpoint(self.policy)
            if len(self.controllers) != 1:
                raise ConfigError(
                    "--policy evaluates one policy on the controller it was trained with: give exactly one "
                    f"--controller (one of {sorted(POLICY_LAWS)}), got {list(self.controllers)}"
                )
        elif self.operator not in OPERATORS:
            raise ConfigError(f"unknown operator {self.operator!r}; valid: {list(OPERATORS)}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {self.seed}")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.max_seconds is not None and not (math.isfinite(self.max_seconds) and self.max_seconds > 0.0):
            raise ConfigError(f"--max-seconds must be > 0, got {self.max_seconds}")
        if self.config is not None and not Path(self.config).is_file():
            raise ConfigError(f"config file not found: {self.config}")
        check_out_dir(self.out)


def check_out_dir(out: Path) -> None:
    """`out` must be a directory that exists and is writable, or that can be created."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"--out {p} exists and is not a directory")
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"--out {p}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {p}: {probe} is not writable")
    try:  # permission bits do not stop root; a read-only mount or sysfs does: try for real
        os.rmdir(tempfile.mkdtemp(prefix=".impact-eval-probe-", dir=probe))
    except OSError as exc:
        raise ConfigError(f"--out {p}: cannot create anything in {probe} ({exc.strerror})") from None


def resolve_checkpoint(policy: str | Path) -> Path:
    """The checkpoint folder `policy` names (itself, or a training folder's latest), absolute:
    every worker and policy node of a run loads this one, even if training writes a newer one."""
    from impact_hal.learning.checkpoint import find_checkpoint

    try:
        return find_checkpoint(policy).resolve()
    except FileNotFoundError as exc:
        raise ConfigError(f"--policy {exc}") from None


def default_config_path(task: str) -> Path:
    """configs/tasks/<task>.toml when it exists, else configs/mujoco_<task>.toml."""
    p = REPO_ROOT / "configs" / "tasks" / f"{task}.toml"
    return p if p.is_file() else REPO_ROOT / "configs" / f"mujoco_{task}.toml"


def eval_config(task: str, path: Path | None) -> Any:
    """The ImpactConfig episodes run under: the file, its scene set to the task's, no cameras
    (the scripted operator reads no images; rendering would only slow the run down)."""
    from impact_hal.config import load_config
    from impact_hal.tasks.registry import get_task

    cfg = load_config(path or default_config_path(task))
    scene = get_task(task).scene
    if cfg.backend.options.get("scene") != scene:
        cfg = cfg.with_backend(cfg.backend.name, scene=scene)
    return dataclasses.replace(cfg, cameras=())


def episode_telemetry_path(out: Path, controller: str, seed: int) -> Path:
    return Path(out) / "telemetry" / controller / f"episode_{int(seed):06d}.parquet"


def episode_log_path(out: Path, controller: str, seed: int) -> Path:
    """Where a graph episode's policy node writes its output."""
    return Path(out) / "logs" / controller / f"episode_{int(seed):06d}.policy.log"


# -------------------------------------------------------------------- worker side

_WORKER: dict[str, Any] = {}


DEVICES = ("cpu", "auto", "cuda")


def is_device(device: str) -> bool:
    """Whether `device` names a place for a policy: cpu, auto, cuda or cuda:N."""
    return device in DEVICES or (device.startswith("cuda:") and device[5:].isdigit())


def _worker_init(
    cfg: Any,
    task: str,
    policy: str | None = None,
    graph: bool = False,
    cfg_path: str | None = None,
    out: str | None = None,
    device: str = "cpu",
) -> None:
    """Build and connect this worker's simulator once (with the cameras a policy needs, at its
    image size, when one is given; in-process, a policy is loaded once per worker on `device`
    (``auto``: CUDA when present), one CPU thread; with `graph` each episode's policy node loads
    it). Native libraries print to fd 1: send it to stderr, so the parent's stdout carries only
    its own output (one JSON object)."""
    os.dup2(2, 1)
    from impact_hal.config import create_robot

    run: Callable[..., Any] | None = None
    if policy is not None:
        from impact_hal.learning.checkpoint import CONFIG_FILE
        from impact_hal.learning.config import ACTConfig
        from impact_hal.types import CameraSpec

        act = ACTConfig.from_dict(json.loads((Path(policy) / CONFIG_FILE).read_text()))
        if graph:
            from impact_hal.eval.graph import run_graph_episode

            run = functools.partial(
                run_graph_episode, checkpoint=policy, config_path=cfg_path, cameras=tuple(act.camera_names)
            )
        else:
            import torch

            from impact_hal.eval.rollout import run_policy_episode
            from impact_hal.learning.policy import ImpACTPolicy

            torch.set_num_threads(1)  # one worker per core
            k = {"k_min": cfg.controller.k_min, "k_max": cfg.controller.k_max}
            where = None if device == "auto" else device
            run = functools.partial(run_policy_episode, policy=ImpACTPolicy.load(policy, device=where, **k))
        h, w = act.image_size
        cfg = dataclasses.replace(cfg, cameras=tuple(CameraSpec(n, h, w) for n in act.camera_names))
    robot = create_robot(cfg)
    robot.connect()
    _WORKER.update(robot=robot, cfg=cfg, task=task, run=run, graph=graph, out=out)


def _run_job(job: tuple[str, int, float | None, str]) -> dict[str, Any]:
    """One episode in this worker; its telemetry goes to the job's path."""
    controller, seed, max_seconds, path = job
    from impact_hal.eval.telemetry import TelemetryRecorder, scene_metadata
    from impact_hal.tasks.episode import run_episode

    robot, cfg, task = _WORKER["robot"], _WORKER["cfg"], _WORKER["task"]
    rec = TelemetryRecorder(robot.task_state)
    t0 = time.time()
    try:
        condition = parse_condition(controller)
        rec.start(task=task, controller=controller, seed=seed, scene=scene_metadata(robot.scene))
        run: Callable[..., Any] = _WORKER.get("run") or run_episode  # a policy drives, or the scripted operator
        if _WORKER.get("graph"):
            log_path = episode_log_path(Path(_WORKER["out"]), controller, seed)
            log_path.parent.mkdir(parents=True, exist_ok=True)
            run = functools.partial(run, config=cfg, log_path=log_path)
        res = run(
            robot,
            condition.law,
            task,
            seed,
            max_seconds,
            safety=cfg.safety,
            controller_config=condition.controller_config(cfg.controller),
            on_tick=rec.on_tick,
        )
        rec.meta["scene"] = scene_metadata(robot.scene)  # after the reset: the seed's scene
        summary = {k: v for k, v in res.summary().items() if not isinstance(v, float) or math.isfinite(v)}
        rec.write(path, success=res.success, outcome=res.outcome, dt=robot.control_period, episode=summary)
        out = {"controller": controller, "seed": seed, "path": path, "error": None, **summary}
    except Exception as exc:  # reported per episode, the run goes on
        out = {"controller": controller, "seed": seed, "path": None, "error": f"{type(exc).__name__}: {exc}"}
    out["t_start"], out["t_end"] = t0, time.time()
    return out


# -------------------------------------------------------------------- parent side


def _fmt_s(s: float) -> str:
    s = max(0, round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _progress_line(done: int, total: int, r: dict[str, Any], t0: float) -> str:
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else math.nan
    if r["error"]:
        what = f"error: {r['error']}"
    else:
        rtf = r["duration"] / r["wall_time"] if r.get("wall_time") else math.nan
        what = f"{r['outcome']}, {'success' if r['success'] else 'failure'}, {r['duration']:.1f} s sim at {rtf:.1f}x"
    return (
        f"eval {done}/{total}: {r['controller']} seed {r['seed']}: {what}; "
        f"elapsed {_fmt_s(el)}, ETA {_fmt_s(eta) if math.isfinite(eta) else '?'}"
    )


def _episode_metrics(path: str) -> dict[str, Any]:
    from impact_hal.eval.metrics import episode_metrics
    from impact_hal.eval.telemetry import read_telemetry

    cols, meta = read_telemetry(path)
    sock = meta.get("scene", {}).get("socket_xy") if meta.get("task") == "plug" else None
    m = episode_metrics(cols, float(meta["dt"]), bool(meta["success"]), socket_xy=sock)
    return m.as_dict()


def _stats(values: Sequence[float | None]) -> dict[str, Any]:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "std": None, "n": 0}
    mean = sum(v) / len(v)
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / len(v))
    return {"mean": mean, "std": std, "n": len(v)}


def aggregate(task: str, episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-controller statistics: success rate over all episodes; every other metric mean +- std
    (population std) over the successful episodes, as the paper does, and over all episodes too."""
    from impact_hal.eval.metrics import METRIC_NAMES

    n = len(episodes)
    ok = [e for e in episodes if e.get("metrics") and e["metrics"]["success"]]
    out: dict[str, Any] = {
        "episodes": n,
        "successes": len(ok),
        "errors": sum(1 for e in episodes if e.get("error")),
        "success_rate": len(ok) / n if n else None,
        "successful": {},
        "all": {},
    }
    every = [e for e in episodes if e.get("metrics")]
    for name in METRIC_NAMES:
        applies = task in APPLIES.get(name, (task,))
        out["successful"][name] = _stats([e["metrics"][name] for e in ok]) if applies else _stats([])
        out["all"][name] = _stats([e["metrics"][name] for e in every]) if applies else _stats([])
    return out


def run_eval(
    spec: EvalSpec,
    *,
    log: TextIO | None = None,
    report: bool = True,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run `spec` (checked first); write telemetry, results.json, results.md and plots under
    `spec.out`; return the results dict. Progress lines go to `log` (default stderr)."""
    spec.check()
    log = sys.stderr if log is None else log
    cfg_path = Path(spec.config) if spec.config is not None else default_config_path(spec.task)
    cfg = eval_config(spec.task, cfg_path)
    out = Path(spec.out)
    jobs = [
        (c, spec.seed + i, spec.max_seconds, str(episode_telemetry_path(out, c, spec.seed + i)))
        for i in range(spec.episodes)
        for c in spec.controllers
    ]
    out.mkdir(parents=True, exist_ok=True)
    workers = min(spec.workers, len(jobs))
    print(
        f"eval {spec.task}: {len(jobs)} episodes ({', '.join(spec.controllers)} x {spec.episodes}) "
        f"on {workers} worker(s), config {cfg_path}",
        file=log,
        flush=True,
    )
    results: dict[tuple[str, int], dict[str, Any]] = {}
    t0 = time.perf_counter()
    ctx = mp.get_context("spawn")
    policy = str(resolve_checkpoint(spec.policy)) if spec.policy is not None else None
    init = (cfg, spec.task, policy, spec.graph, str(cfg_path.resolve()), str(out.resolve()), spec.device)
    with ctx.Pool(workers, initializer=_worker_init, initargs=init) as pool:
        for done, r in enumerate(pool.imap_unordered(_run_job, jobs), start=1):
            if r["path"] is not None:
                r["metrics"] = _episode_metrics(r["path"])
            results[(r["controller"], r["seed"])] = r
            print(_progress_line(done, len(jobs), r, t0), file=log, flush=True)
            if on_episode is not None:
                on_episode(r)
    wall = time.perf_counter() - t0
    by_ctrl = {c: [results[(c, spec.seed + i)] for i in range(spec.episodes)] for c in spec.controllers}
    res: dict[str, Any] = {
        "task": spec.task,
        "operator": spec.operator if spec.policy is None else f"policy {spec.policy}",
        "checkpoint": policy,
        "policy_transport": None if spec.policy is None else "zenoh" if spec.graph else "in-process",
        "episodes": spec.episodes,
        "seed": spec.seed,
        "workers": workers,
        "config": str(cfg_path),
        "max_seconds": spec.max_seconds,
        "wall_seconds": wall,
        "sim_seconds": sum(r.get("duration", 0.0) for r in results.values()),
        "conditions": {c: aggregate(spec.task, eps) for c, eps in by_ctrl.items()},
        "per_episode": {c: eps for c, eps in by_ctrl.items()},
    }
    if report:
        from impact_hal.eval.report import write_report

        res["files"] = write_report(res, out)
    return res


def summary_json(res: dict[str, Any]) -> dict[str, Any]:
    """The `--json` object: task, operator, episodes and, per condition, the success rate and each
    metric's mean over successful episodes (null where it does not apply or has no value)."""
    from impact_hal.eval.metrics import METRIC_NAMES

    conds: dict[str, Any] = {}
    for c, agg in res["conditions"].items():
        conds[c] = {"success_rate": agg["success_rate"]}
        for name in METRIC_NAMES:
            conds[c][name] = agg["successful"][name]["mean"]
    return {"task": res["task"], "operator": res["operator"], "episodes": res["episodes"], "conditions": conds}
