"""`impact eval --policy --graph`: the policy node over Zenoh gives the in-process rollout's result.

A tiny Imp-ACT, trained for a few steps on synthetic episodes about the MuJoCo Panda's home TCP
(so that its targets pass the controller's jump and workspace checks and drive the arm), rolls
out one 1 s wipe episode in-process and as the graph (controller node in the eval worker, the
policy node in its own process), same seed. The wire carries float64 and raw rgb8 and the
graph's controller sends each boundary's frames with its state, so everything the policy reads
is bit-identical: the metrics and every telemetry column must be exactly equal.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("torch")
pytest.importorskip("zenoh")
pytest.importorskip("pyarrow")

from test_learning_util import TINY

from impact_hal import geometry
from impact_hal.errors import ConfigError
from impact_hal.eval.runner import EvalSpec, episode_log_path, episode_telemetry_path, run_eval
from impact_hal.learning.data import SyntheticSource

HOME = np.array([0.3069, 0.0, 0.4869])  # the Panda's TCP at q_home (rotation pi about x), as in MuJoCo
SEED = 3
SECONDS = 1.0


class NearHome(SyntheticSource):
    """Synthetic episodes on a 2 cm loop about the home TCP (every pose dimension varies: a
    constant one has no spread to normalise by)."""

    @staticmethod
    def _pose(p: float) -> np.ndarray:
        pos = HOME + np.array([0.02 * math.cos(p), 0.02 * math.sin(p), 0.01 * math.sin(2.0 * p)])
        r = geometry.rpy_to_matrix(math.pi + 0.05 * math.sin(p), 0.05 * math.cos(p), 0.1 * math.sin(p))
        return np.concatenate([pos, geometry.rot6d_from_matrix(r), [0.04 + 0.04 * math.sin(p)]])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from impact_hal.learning.train import train

    out = tmp_path_factory.mktemp("graph_policy")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(NearHome(n_episodes=2, episode_length=16, image_size=(48, 64)), out, 20, 8, config=TINY, progress=False)
    finally:
        torch.set_num_threads(before)
    return out


def _run(checkpoint: Path, out: Path, graph: bool) -> dict[str, Any]:
    spec = EvalSpec(
        task="wipe",
        controllers=("adaptive",),
        episodes=1,
        seed=SEED,
        workers=1,
        out=out,
        max_seconds=SECONDS,
        policy=str(checkpoint),
        graph=graph,
    )
    return run_eval(spec, log=io.StringIO(), report=False)


def test_the_graph_gives_the_in_process_result(checkpoint: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    local = _run(checkpoint, tmp_path / "local", graph=False)
    wire = _run(checkpoint, tmp_path / "wire", graph=True)
    assert (local["policy_transport"], wire["policy_transport"]) == ("in-process", "zenoh")
    assert local["checkpoint"] == wire["checkpoint"] and Path(local["checkpoint"]).parent.name == "checkpoints"
    a, b = local["per_episode"]["adaptive"][0], wire["per_episode"]["adaptive"][0]
    assert a["error"] is None and b["error"] is None, (a["error"], b["error"])
    # the policy drove the arm: every target accepted, one per 20 ms, its k_st applied by the learned law
    assert a["law"] == "learned" and a["safety_rejections"] == 0 and a["polls"] == 50
    ignore = {"wall_time", "path", "t_start", "t_end"}
    assert {k: v for k, v in a.items() if k not in ignore} == {k: v for k, v in b.items() if k not in ignore}
    assert local["conditions"] == wire["conditions"]  # aggregated metrics, exactly

    ta = pq.read_table(episode_telemetry_path(tmp_path / "local", "adaptive", SEED))
    tb = pq.read_table(episode_telemetry_path(tmp_path / "wire", "adaptive", SEED))
    assert ta.num_rows == tb.num_rows == round(SECONDS * 1000)
    assert ta.column_names == tb.column_names
    for name in ta.column_names:  # per tick, bit for bit (NaN where both have none)
        x, y = ta.column(name).to_numpy(zero_copy_only=False), tb.column(name).to_numpy(zero_copy_only=False)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
    k_st = ta.column("k_st").to_numpy()
    assert np.ptp(k_st) > 1.0 and k_st.min() >= 200.0 - 1e-6  # the policy's k_st, not a constant
    assert np.ptp(ta.column("xd").to_numpy()) > 1e-4  # its targets moved the equilibrium
    assert episode_log_path(tmp_path / "wire", "adaptive", SEED).is_file()


def test_graph_needs_a_policy(tmp_path: Path) -> None:
    spec = EvalSpec(task="wipe", controllers=("adaptive",), episodes=1, seed=0, workers=1, out=tmp_path, graph=True)
    with pytest.raises(ConfigError, match="--graph runs the policy as the policy node"):
        spec.check()
