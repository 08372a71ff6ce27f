"""`--priority`: a background node (the renderer) takes only the CPU time others leave."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from impact_hal.errors import ConfigError
from impact_hal.nodes.common import node_parser, set_priority

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")

PROBE = """
import os, threading
from impact_hal.nodes.common import set_priority
print(set_priority({priority!r}, "probe"))
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(threading.get_native_id())))
t.start(); t.join()
print(os.sched_getscheduler(0) == os.SCHED_IDLE, seen[0] == os.SCHED_IDLE)
"""


def _probe(priority: str) -> list[str]:
    code = PROBE.format(priority=priority)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    return out.stdout.split()


def test_background_is_sched_idle_and_threads_started_later_inherit_it() -> None:
    assert _probe("background") == ["SCHED_IDLE", "True", "True"]


def test_normal_changes_nothing() -> None:
    assert _probe("normal") == ["False", "False"]


def test_a_bad_priority_is_refused_before_anything_changes() -> None:
    before = os.sched_getscheduler(0)
    with pytest.raises(ConfigError, match=r"--priority must be one of \['normal', 'background'\]"):
        set_priority("realtime")
    assert os.sched_getscheduler(0) == before


def test_every_node_takes_priority_and_the_camera_node_chooses_its_own() -> None:
    from impact_hal.nodes import camera, controller

    assert node_parser("x", None).parse_args([]).priority == "normal"
    assert controller.build_parser().parse_args(["--config", "c.toml"]).priority == "normal"
    assert camera.build_parser().parse_args([]).priority is None  # background when it renders
    assert camera.build_parser().parse_args(["--priority", "normal"]).priority == "normal"
    with pytest.raises(SystemExit) as exc:
        node_parser("x", None).parse_args(["--priority", "high"])
    assert exc.value.code == 2
