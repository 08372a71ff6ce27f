"""Presets of `impact reproduce`: how big each stage of the paper's experiment is, as TOML files.

A preset (``configs/reproduce/<name>.toml``, or any TOML path) has five tables, every key
optional except where noted, validated here with no torch or simulator imported: a wrong key
is one `ConfigError` line that lists the valid ones.

- ``[run]``: the conditions (low, high, adaptive), the tasks when ``--tasks`` is not given;
- ``[record]``: demonstrations kept per task (the paper: 40 wiping, 80 plug), the camera size,
  the first seed, how many extra episodes may be run to make up for discarded ones;
- ``[train]``: optimiser steps, batch, the ACTConfig preset plus overrides, the held-out share
  of episodes (also the k_st correlation's held-out set), device ("auto": CUDA when present);
- ``[eval]``: policy rollouts per policy, the scripted operator's episodes under the same
  controllers, their first seed (apart from the demonstrations' seeds), worker processes, and
  a sim-time cap per task episode (the same for policy and operator);
- ``[kst]``: the open-loop k_st check on held-out adaptive episodes (every n-th frame).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from impact_hal.errors import ConfigError

__all__ = ["CONDITIONS", "PRESET_DIR", "Preset", "load_preset", "preset_names"]

PRESET_DIR = Path(__file__).resolve().parent.parent.parent / "configs" / "reproduce"
CONDITIONS = ("low", "high", "adaptive")


@dataclass(frozen=True)
class RunSection:
    """What is reproduced: the conditions and the default tasks."""

    conditions: tuple[str, ...] = CONDITIONS
    tasks: tuple[str, ...] = ("wipe", "plug")


@dataclass(frozen=True)
class RecordSection:
    """Demonstrations: `episodes[task]` kept per condition (the scripted operator's discarded or
    failed episodes are made up for, up to `extra_fraction` more runs), cameras at `camera_size`."""

    episodes: dict[str, int] = field(default_factory=lambda: {"wipe": 40, "plug": 80})
    camera_size: tuple[int, int] = (480, 640)
    seed: int = 0
    extra_fraction: float = 0.5
    max_seconds: float | None = None


@dataclass(frozen=True)
class TrainSection:
    """One policy per dataset: `act_preset` (ACTConfig.PRESETS) with `act` overrides on top."""

    steps: int = 300_000
    batch_size: int = 8
    act_preset: str = "paper"
    act: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    val_fraction: float = 0.1
    val_every: int = 1000
    save_every: int = 5000
    log_every: int = 50
    device: str = "auto"
    amp: bool = False
    num_threads: int = 0  # torch intra-op threads while training (0: torch's default)


@dataclass(frozen=True)
class EvalSection:
    """Rollouts: `episodes` per policy, `scripted_episodes` per controller for the operator."""

    episodes: int = 25
    scripted_episodes: int = 25
    seed: int = 1000
    workers: int = 2
    max_seconds: dict[str, float] = field(default_factory=dict)  # per task; absent: the task's own budget
    device: str = "cpu"  # where the rollouts' policy runs (impact eval --device): cpu, auto, cuda, cuda:N

    def episode_seconds(self, task: str) -> float | None:
        """The sim-time cap of one `task` episode (None: the task's own)."""
        v = self.max_seconds.get(task)
        return None if v is None else float(v)


@dataclass(frozen=True)
class KstSection:
    """Open-loop k_st prediction on the held-out adaptive episodes, every `frame_stride`-th frame."""

    frame_stride: int = 5
    max_frames: int = 2000


@dataclass(frozen=True)
class Preset:
    """A resolved preset: its name, the file it came from and its five sections."""

    name: str
    path: str
    run: RunSection = RunSection()
    record: RecordSection = RecordSection()
    train: TrainSection = TrainSection()
    eval: EvalSection = EvalSection()
    kst: KstSection = KstSection()

    def to_dict(self) -> dict[str, Any]:
        """The full resolved content (JSON-able: tuples become lists), as run.json records it."""

        def plain(v: Any) -> Any:
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return v

        return {
            "name": self.name,
            "path": self.path,
            **{s: plain(dataclasses.asdict(getattr(self, s))) for s in SECTIONS},
        }

    def demos(self, task: str) -> int:
        """Demonstrations to keep per condition of `task`."""
        return self.record.episodes[task]


SECTIONS: dict[str, type] = {
    "run": RunSection,
    "record": RecordSection,
    "train": TrainSection,
    "eval": EvalSection,
    "kst": KstSection,
}


def preset_names() -> list[str]:
    """The presets shipped in configs/reproduce/."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _check_type(where: str, value: Any, default: Any, name: str) -> Any:
    """`value` converted to the type of the field's `default` (tuple from a list, float from an int)."""
    bad = ConfigError(f"{where}.{name}: expected {type(default).__name__}, got {value!r}")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if isinstance(default, float) or default is None:
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}.{name}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where}.{name}: expected a list, got {value!r}")
        return tuple(value)
    if isinstance(default, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}.{name}: expected a table, got {value!r}")
        return dict(value)
    return value


def _section(name: str, cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: [{name}] must be a table, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} in [{name}]; valid keys: {sorted(fields)}")
    defaults = cls()
    values = {k: _check_type(f"{where} [{name}]", v, getattr(defaults, k), k) for k, v in data.items()}
    return cls(**values)


def _validate(p: Preset) -> None:
    """Ranges and names: one line per problem, naming the key."""
    from impact_hal.learning.config import PRESETS, ACTConfig
    from impact_hal.tasks.registry import TASKS

    w = f"preset {p.name!r}"
    bad_c = [c for c in p.run.conditions if c not in CONDITIONS]
    if not p.run.conditions or bad_c or len(set(p.run.conditions)) != len(p.run.conditions):
        raise ConfigError(f"{w} [run].conditions: {list(p.run.conditions)}; valid: distinct ones of {list(CONDITIONS)}")
    for t in p.run.tasks:
        if t not in TASKS:
            raise ConfigError(f"{w} [run].tasks: unknown task {t!r}; known tasks: {sorted(TASKS)}")
    for t, n in p.record.episodes.items():
        if t not in TASKS:
            raise ConfigError(f"{w} [record].episodes: unknown task {t!r}; known tasks: {sorted(TASKS)}")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{w} [record].episodes.{t}: expected an int >= 1, got {n!r}")
    h_w = p.record.camera_size
    if len(h_w) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) and 32 <= x <= 4096 for x in h_w):
        raise ConfigError(f"{w} [record].camera_size: expected [height, width] in 32..4096, got {list(h_w)}")
    if p.record.seed < 0 or p.eval.seed < 0 or p.train.seed < 0:
        raise ConfigError(f"{w}: seeds must be >= 0")
    if not 0.0 <= p.record.extra_fraction <= 10.0:
        raise ConfigError(f"{w} [record].extra_fraction: must be in [0, 10], got {p.record.extra_fraction}")
    if p.record.max_seconds is not None and not p.record.max_seconds > 0.0:
        raise ConfigError(f"{w} [record].max_seconds: must be > 0, got {p.record.max_seconds}")
    for t, v in p.eval.max_seconds.items():
        if t not in TASKS:
            raise ConfigError(f"{w} [eval].max_seconds: unknown task {t!r}; known tasks: {sorted(TASKS)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0.0:
            raise ConfigError(f"{w} [eval].max_seconds.{t}: expected a number > 0, got {v!r}")
    for key in ("steps", "batch_size", "val_every", "save_every", "log_every"):
        low = 0 if key == "steps" else 1
        if getattr(p.train, key) < low:
            raise ConfigError(f"{w} [train].{key}: must be >= {low}, got {getattr(p.train, key)}")
    if p.train.act_preset not in PRESETS:
        raise ConfigError(f"{w} [train].act_preset: {p.train.act_preset!r} unknown; valid: {sorted(PRESETS)}")
    if not 0.0 < p.train.val_fraction < 1.0:
        raise ConfigError(
            f"{w} [train].val_fraction: must be in (0, 1) (held-out episodes), got {p.train.val_fraction}"
        )
    from impact_hal.eval.runner import is_device

    for section, device in (("train", p.train.device), ("eval", p.eval.device)):
        if not is_device(device):
            raise ConfigError(f"{w} [{section}].device: {device!r}; valid: auto, cpu, cuda, cuda:N")
    if p.train.num_threads < 0:
        raise ConfigError(f"{w} [train].num_threads: must be >= 0, got {p.train.num_threads}")
    try:  # the model config must construct (unknown ACTConfig keys list the valid ones)
        ACTConfig.from_dict({**PRESETS[p.train.act_preset], **p.train.act, "image_size": list(h_w)})
    except ConfigError as exc:
        raise ConfigError(f"{w} [train].act: {exc}") from None
    for key in ("episodes", "scripted_episodes", "workers"):
        low = 0 if key == "scripted_episodes" else 1
        if getattr(p.eval, key) < low:
            raise ConfigError(f"{w} [eval].{key}: must be >= {low}, got {getattr(p.eval, key)}")
    if p.kst.frame_stride < 1 or p.kst.max_frames < 1:
        raise ConfigError(f"{w} [kst]: frame_stride and max_frames must be >= 1")


def load_preset(name_or_path: str | Path) -> Preset:
    """The preset named `name_or_path` (configs/reproduce/<name>.toml) or at that TOML path;
    a missing preset, bad TOML, a wrong key or value is one `ConfigError` line."""
    text = str(name_or_path)
    path = Path(text)
    if not (text.endswith(".toml") or path.is_file()):
        path = PRESET_DIR / f"{text}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown preset {text!r}; valid: {preset_names()} or a path to a .toml file")
    elif not path.is_file():
        raise ConfigError(f"preset file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"preset {path}: cannot read it ({exc})") from None
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"preset {path}: unknown table(s) {unknown}; valid tables: {sorted(SECTIONS)}")
    where = f"preset {path.name}"
    sections = {name: _section(name, cls, data.get(name, {}), where) for name, cls in SECTIONS.items()}
    preset = Preset(name=path.stem, path=str(path), **sections)
    _validate(preset)
    return preset
