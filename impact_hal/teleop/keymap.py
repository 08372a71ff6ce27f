"""What the person-facing teleop devices share: their key bindings as data, and gripper continuity.

`KeyBinding` rows are what the terminal UI and the teleop node's ``--help`` show, so the keys
are documented where a person looks, not only in `docs/teleop.md`. Each device builds its rows
from its own config (`keyboard.key_bindings`, `spacemouse.button_bindings`).

`GripperContinuity` is the one call a node makes so that a restarted teleop never moves a held
gripper: it starts the device's gripper command from the gripper's measured width.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["GripperContinuity", "KeyBinding", "format_bindings", "trigger_for_width"]


@dataclass(frozen=True, slots=True)
class KeyBinding:
    """One row of a key map: the keys as a person reads them, and what they do."""

    keys: str
    action: str


def format_bindings(title: str, bindings: Iterable[KeyBinding]) -> str:
    """A titled two-column table of `bindings` (plain text, for ``--help`` and logs)."""
    rows = list(bindings)
    width = max((len(b.keys) for b in rows), default=0)
    return "\n".join([title, *(f"  {b.keys:<{width}}  {b.action}" for b in rows)])


def trigger_for_width(width: float, max_width: float) -> float:
    """The trigger in [0, 1] whose `ClutchMapper` width (``max_width (1 - trigger)``) is `width`."""
    if not max_width > 0.0:
        raise ValueError(f"max_width must be > 0, got {max_width}")
    if not math.isfinite(width):
        raise ValueError(f"gripper width must be finite, got {width}")
    return min(max(1.0 - width / max_width, 0.0), 1.0)


@runtime_checkable
class GripperContinuity(Protocol):
    """A device whose gripper command can start from a measured width (a restart keeps a grasp)."""

    def start_gripper_at(self, width: float, max_width: float) -> None:
        """Set the gripper command so that it maps to `width` (m) with the mapper's `max_width`."""
        ...
