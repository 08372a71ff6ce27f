"""The unit of work of `impact reproduce` and its atomic JSON writes: shared by the stages and
the report (which reads the units' completion markers), so neither imports the other."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["Unit", "write_json_atomic"]


@dataclass(frozen=True)
class Unit:
    """One unit of work: a stage for one task (and condition); `work` counts its episodes,
    steps or frames, for the ETA."""

    stage: str
    task: str
    condition: str | None
    work: float

    @property
    def name(self) -> str:
        return "/".join(x for x in (self.stage, self.task, self.condition) if x)

    @property
    def slug(self) -> str:
        return self.name.replace("/", "_")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write `obj` as JSON to `path` through a temp file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, default=str, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
