"""Rendering from snapshots (`impact_hal.backends.render`): the same pixels as the robot's own
cameras, in-process and in worker processes, on both engines; clear errors otherwise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from impact_hal.backends.render import InlineFrames, RenderWorkers, SceneRenderer, frame_source, renders_snapshots
from impact_hal.config import ImpactConfig, create_robot, load_config
from impact_hal.errors import DeviceError, UnsupportedOperationError, ValidationError
from impact_hal.types import CameraSpec, SceneSnapshot

pytest.importorskip("mujoco", reason="the render tests draw MuJoCo scenes (mujoco not installed)")

SMALL = (CameraSpec("wrist", 48, 64), CameraSpec("back", 48, 64))


def _config(backend: str, scene: str = "wipe") -> ImpactConfig:
    cfg = load_config("configs/mujoco_wipe.toml").with_backend(backend, scene=scene)
    return dataclasses.replace(cfg, cameras=SMALL)


def _moved(robot, rng: np.random.Generator) -> None:
    """Drive the scene somewhere the home pose is not: arm, fingers, free bodies, erased cells."""
    sim = robot._sim
    q = sim.joint_positions()
    q[:7] += rng.normal(0.0, 0.08, 7)
    q[7:] = rng.uniform(0.005, 0.035, 2)
    poses = {}
    for name in sim.free_bodies:
        pose = robot.object_pose(name)
        poses[name] = type(pose)(pose.position + rng.normal(0.0, 0.01, 3), pose.quaternion)
    sim.pose_for_render(q, poses)
    if sim.tracker is not None:
        sim.tracker.erased[rng.integers(0, len(sim.tracker.erased), 4)] = True


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
@pytest.mark.parametrize("scene", ["wipe", "plug"])
def test_a_snapshot_renders_the_same_pixels_elsewhere(backend: str, scene: str) -> None:
    if backend == "pybullet":
        pytest.importorskip("pybullet", reason="pybullet not installed")
    cfg = _config(backend, scene)
    robot = create_robot(cfg)
    robot.connect()
    renderer = SceneRenderer(cfg)
    try:
        robot.reset(3)
        rng = np.random.default_rng(7)
        for _ in range(3):
            _moved(robot, rng)
            snap = robot.scene_snapshot()
            frames = renderer.render(snap)
            for name in ("wrist", "back"):
                own = robot.cameras[name].read()
                assert np.array_equal(frames[name].rgb, own.rgb), name
                np.testing.assert_allclose(frames[name].extrinsics, own.extrinsics, atol=1e-9)
                np.testing.assert_allclose(frames[name].intrinsics, own.intrinsics)
                assert frames[name].stamp == snap.stamp
        # a new episode on the same seed un-erases the marks: the renderer follows
        robot.reset(3)
        frames = renderer.render(robot.scene_snapshot())
        assert np.array_equal(frames["back"].rgb, robot.cameras["back"].read().rgb)
    finally:
        renderer.close()
        robot.disconnect()


def test_workers_give_the_inline_frames_in_order() -> None:
    cfg = _config("mujoco")
    robot = create_robot(cfg)
    robot.connect()
    robot.reset(1)
    rng = np.random.default_rng(0)
    with RenderWorkers(cfg, workers=2) as workers:
        tickets, expected = [], []
        for _ in range(4):  # more than the two slots: submit waits for the oldest
            _moved(robot, rng)
            tickets.append(workers.submit(robot))
            expected.append((robot.now(), {c: robot.cameras[c].read().rgb for c in ("wrist", "back")}))
        for ticket, (stamp, rgb) in zip(tickets, expected, strict=True):
            frames = workers.collect(ticket)
            assert set(frames) == {"wrist", "back"}
            for name, img in rgb.items():
                assert np.array_equal(frames[name].rgb, img)
                assert frames[name].stamp == stamp
        with pytest.raises(KeyError, match="never submitted or was already collected"):
            workers.collect(tickets[0])
    robot.disconnect()


def test_frame_source_falls_back_to_the_robots_cameras_without_snapshots() -> None:
    cfg = load_config("configs/mock.toml")
    assert not renders_snapshots(cfg)
    robot = create_robot(cfg)
    robot.connect()
    with pytest.raises(UnsupportedOperationError, match="mock"):
        robot.scene_snapshot()
    with pytest.raises(UnsupportedOperationError, match="mock"):
        SceneRenderer(cfg)
    source = frame_source(robot, cfg, tuple(robot.cameras), workers=2)
    assert isinstance(source, InlineFrames)
    robot.disconnect()


def test_a_worker_that_cannot_start_says_why() -> None:
    cfg = _config("mujoco")
    broken = cfg.with_backend("mujoco", scene="no-such-scene")
    with pytest.raises(DeviceError, match=r"could not start: .*no-such-scene"):
        RenderWorkers(broken, workers=1)
    with pytest.raises(DeviceError, match="no camera"):
        RenderWorkers(cfg, cameras=("left",))


def test_snapshot_validation_and_scene_mismatch() -> None:
    good = dict(stamp=0.5, seed=1, joints=np.zeros(9), bodies=np.zeros((1, 7)), erased=np.zeros(3, bool))
    SceneSnapshot(**good)
    for key, bad, match in [
        ("stamp", float("nan"), "finite"),
        ("seed", 1.5, "int"),
        ("joints", np.zeros(0), "non-empty"),
        ("joints", [np.nan] * 9, "NaN"),
        ("bodies", np.zeros((1, 6)), r"\(n, 7\)"),
        ("erased", np.zeros((2, 2), bool), "vector"),
    ]:
        with pytest.raises(ValidationError, match=match):
            SceneSnapshot(**{**good, key: bad})
    cfg = _config("mujoco", "plug")
    renderer = SceneRenderer(cfg)
    try:
        wipe_robot = create_robot(_config("mujoco", "wipe"))
        wipe_robot.connect()
        with pytest.raises(ValidationError, match="does not fit scene 'plug'"):
            renderer.render(wipe_robot.scene_snapshot())
        wipe_robot.disconnect()
    finally:
        renderer.close()
