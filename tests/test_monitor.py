"""The rerun monitor: its blueprint, the robot and scene in 3D, the saved recording, ``impact view``,
and the monitor node's fault timeline and force band (docs/monitor.md)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from impact_hal.errors import ConfigError
from impact_hal.model import PANDA_HOME, default_model
from impact_hal.monitor import blueprint as bp
from impact_hal.scene import build_scene
from impact_hal.types import ArmState, CameraFrame, GripperState, Pose, Twist, Wrench

# -------------------------------------------------------------------------- shared helpers


def arm_state(t: float, q: np.ndarray | None = None) -> ArmState:
    """An arm reading at joint angles `q` (default: home moving slowly), its TCP from the model."""
    q = PANDA_HOME + 0.2 * math.sin(t) * np.eye(7)[0] if q is None else q
    tcp = default_model().fk(q)
    return ArmState(q, np.zeros(7), np.zeros(7), tcp, Twist(), t)


def sample_recording(path: Path, seconds: float = 1.0, rate: float = 30.0, **view_kw: Any) -> Any:
    """A short recording through `MonitorView`: the wipe scene, both cameras, k_st ramping from
    200 to 600 N/m, a hold and its release on the fault timeline. Returns the closed view."""
    from impact_hal.monitor.recording import MonitorView

    scene = build_scene("wipe", 0)
    layout = bp.Layout(("wrist", "back"), bp.stiffness_range_for(1000.0), (12.0, 36.0))
    view = MonitorView("impact_hal_test", save=path, layout=layout, scene=scene, **view_kw)
    n = int(seconds * rate)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (200, 60, 40)
    k_intr = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    for i in range(n):
        t = i / rate
        state = arm_state(t)
        k_st = 200.0 + 400.0 * i / max(n - 1, 1)
        k = np.diag([k_st, 200.0, 200.0, 30.0, 30.0, 30.0])
        view.set_time(t)
        view.log_gripper(GripperState(0.08 - 0.05 * i / n, 0.0, 5.0, i > n // 2, t))
        view.log_arm(state)
        view.log_target(state.tcp_pose)
        view.log_stiffness(k, k_st, state.tcp_pose.position)
        view.log_wrench(Wrench(np.array([0.0, 0.0, -10.0 * i / n]), np.zeros(3), t), state.tcp_pose.position)
        erased = tuple(j < i for j in range(len(np.concatenate([m.cells for m in scene.wipe.marks]))))  # type: ignore[union-attr]
        view.log_task({"erased_fraction": float(np.mean(erased)), "ink_erased": erased})
        if i % 3 == 0:
            for name in ("wrist", "back"):
                view.log_camera(CameraFrame(name, rgb, k_intr, np.eye(4), t))
        if i == n // 3:
            view.log_fault("controller holding at k_min: TARGET_STALE", level="ERROR")
        if i == 2 * n // 3:
            view.log_fault("controller tracking: no fault", level="INFO")
    view.close()
    return view


# -------------------------------------------------------------------------- blueprint


def test_blueprint_names_every_panel_the_issue_asks_for() -> None:
    pytest.importorskip("rerun")
    layout = bp.Layout(("wrist", "back"), (0.0, 1100.0), (12.0, 36.0))
    names = bp.panel_names(layout)
    assert len(names) == len(set(names)) == 11
    joined = " | ".join(names)
    for needed in (
        "Robot and scene",
        "wrist camera",
        "back camera",
        "k_st, K_x, K_y, K_z",
        "|F|, F_z, task band 12-36",
    ):
        assert needed in joined
    for needed in ("erased fraction", "insertion depth", "Gripper", "Faults, holds"):
        assert needed in joined
    assert f"1 cm = {0.01 / bp.ELLIPSOID_M_PER_N_PER_M:.0f} N/m" in names[0]  # the scale is stated in the view
    blueprint = bp.build_blueprint(layout)
    assert blueprint is not None
    assert bp.panel_names(bp.Layout(cameras=())) == [n for n in bp.panel_names() if "camera" not in n]


def test_stiffness_range_is_fixed_from_k_max_and_layout_rejects_bad_ranges() -> None:
    assert bp.stiffness_range_for(1000.0) == pytest.approx((0.0, 1100.0))
    assert bp.stiffness_range_for(None) == pytest.approx((0.0, 1100.0))
    assert bp.stiffness_range_for(2500.0)[1] == pytest.approx(2750.0)
    with pytest.raises(ValueError, match="stiffness_range"):
        bp.Layout(stiffness_range=(500.0, 100.0))
    with pytest.raises(ValueError, match="force_band"):
        bp.Layout(force_band=(36.0, 12.0))


def test_ellipsoid_is_visible_at_k_min_and_stretched_along_the_stiff_axis() -> None:
    from impact_hal.monitor.recording import stiffness_ellipsoid

    half, quat = stiffness_ellipsoid(np.diag([200.0, 200.0, 200.0]))
    assert half == pytest.approx([0.04, 0.04, 0.04])  # 200 N/m: a 4 cm semi-axis, visible beside the hand
    rot = Pose(np.zeros(3), np.array([0.0, 0.0, math.sin(0.3), math.cos(0.3)])).rotation()
    k = rot @ np.diag([1000.0, 200.0, 200.0]) @ rot.T
    half, quat = stiffness_ellipsoid(k)
    r = Pose(np.zeros(3), quat).rotation()
    longest = r[:, int(np.argmax(half))]
    assert max(half) == pytest.approx(1000.0 * bp.ELLIPSOID_M_PER_N_PER_M)
    assert abs(float(longest @ rot[:, 0])) == pytest.approx(1.0, abs=1e-9)  # along the stiff direction


# -------------------------------------------------------------------------- robot and scene in 3D


def test_robot_links_follow_the_model_fk_and_the_fingers_the_gripper() -> None:
    pytest.importorskip("pinocchio")
    from impact_hal.monitor.robot3d import RobotDrawer

    drawer = RobotDrawer()
    assert {"panda_link0", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"} <= set(drawer.links)
    assert all(g.mesh.is_file() for g in drawer.geometry if g.mesh is not None)
    assert sum(g.kind == "mesh" for g in drawer.geometry) == 9  # link0-7 and the hand: the STLs MuJoCo loads
    model = default_model()
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = rng.uniform(model.q_lower, model.q_upper)
        poses = drawer.link_poses(q, 0.08)
        np.testing.assert_allclose(poses["panda_hand"], model.frame_matrix(q, "panda_hand"), atol=1e-9)
        np.testing.assert_allclose(poses["panda_link4"], model.frame_matrix(q, "panda_link4"), atol=1e-9)
    open_, closed = drawer.link_poses(PANDA_HOME, 0.08), drawer.link_poses(PANDA_HOME, 0.02)

    def gap(p: dict[str, np.ndarray]) -> float:
        return float(np.linalg.norm(p["panda_leftfinger"][:3, 3] - p["panda_rightfinger"][:3, 3]))

    assert gap(open_) == pytest.approx(0.08, abs=1e-9) and gap(closed) == pytest.approx(0.02, abs=1e-9)


def test_urdf_collision_paths_resolve_package_uris(tmp_path: Path) -> None:
    from impact_hal.monitor.robot3d import urdf_collision_geometry

    desc = tmp_path / "my_description"
    (desc / "urdf").mkdir(parents=True)
    (desc / "meshes").mkdir()
    (desc / "meshes" / "a.stl").write_bytes(b"solid a\nendsolid a\n")
    (desc / "urdf" / "r.urdf").write_text(
        """<robot name="r"><link name="l0"><collision><origin xyz="0 0 0.1" rpy="0 0 0"/><geometry>
        <mesh filename="package://pkg/robots/my_description/meshes/a.stl"/></geometry></collision>
        <collision><geometry><box size="0.2 0.4 0.6"/></geometry></collision></link></robot>"""
    )
    geoms = urdf_collision_geometry(desc / "urdf" / "r.urdf")
    assert [g.kind for g in geoms] == ["mesh", "box"]
    assert geoms[0].mesh == desc / "meshes" / "a.stl" and geoms[0].origin[2, 3] == pytest.approx(0.1)
    assert geoms[1].size == pytest.approx((0.2, 0.4, 0.6))


def test_grasp_follower_carries_the_held_body_and_leaves_it_where_released() -> None:
    from impact_hal.monitor.scene3d import GraspFollower

    scene = build_scene("wipe", 0)
    eraser = scene.body("eraser")
    assert eraser.grasp is not None
    grasp = eraser.pose.compose(eraser.grasp)
    follower = GraspFollower(scene)
    far = Pose(grasp.position + np.array([0.0, 0.0, 0.2]), grasp.quaternion)
    assert follower.update(far, holding=True)["eraser"] == eraser.pose  # closing far from it: not held
    follower.update(far, holding=False)
    follower.update(grasp, holding=True)
    assert follower.held == "eraser"
    lifted = Pose(grasp.position + np.array([0.1, 0.05, 0.12]), grasp.quaternion)
    moved = follower.update(lifted, holding=True)["eraser"]
    np.testing.assert_allclose(moved.position, eraser.pose.position + np.array([0.1, 0.05, 0.12]), atol=1e-9)
    dropped = follower.update(Pose(np.array([0.3, 0.3, 0.5]), grasp.quaternion), holding=False)["eraser"]
    np.testing.assert_allclose(dropped.position, moved.position)  # released: stays where it was let go
    assert follower.held is None


class _Rec:
    """Records what is logged: (path, archetypes, static)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], bool]] = []

    def log(self, path: str, *archetypes: Any, static: bool = False) -> None:
        self.calls.append((path, archetypes, static))


def test_scene_drawer_logs_bodies_from_the_description_and_the_ink_on_change() -> None:
    pytest.importorskip("rerun")
    from impact_hal.monitor.scene3d import SceneDrawer

    scene = build_scene("wipe", 1)
    drawer, rec = SceneDrawer(scene), _Rec()
    drawer.log_static(rec)
    paths = {p for p, _, _ in rec.calls}
    for body in scene.bodies:
        assert f"world/scene/{body.name}" in paths
        for g in body.geoms:
            assert f"world/scene/{body.name}/{g.name}" in paths
    statics = {p: s for p, _, s in rec.calls}
    assert statics["world/scene/whiteboard"] and not statics["world/scene/eraser"]  # the eraser moves
    n = len(drawer.cells)
    assert n > 0
    rec.calls.clear()
    drawer.log_ink(rec, [False] * n)  # unchanged since log_static: nothing logged
    assert rec.calls == []
    drawer.log_ink(rec, [i < n // 2 for i in range(n)])
    counts = {p: len(a[0].centers.as_arrow_array()) for p, a, _ in rec.calls}
    assert counts == {"world/scene/ink": n - n // 2, "world/scene/ink_erased": n // 2}

    blind, rec = SceneDrawer(scene, ink=False), _Rec()  # the monitor node before any task state
    blind.log_static(rec)
    assert not any("ink" in p for p, _, _ in rec.calls)  # it cannot tell yet which ink is gone
    assert any(p == "world/scene/whiteboard" for p, _, _ in rec.calls)
    rec.calls.clear()
    blind.log_ink(rec, [True] * n)  # a mask (a TaskState from the controller): now it can
    counts = {p: len(a[0].centers.as_arrow_array()) for p, a, _ in rec.calls}
    assert counts == {"world/scene/ink": 0, "world/scene/ink_erased": n}


def test_trail_logs_its_tail_at_checkpoints_and_keeps_the_head_short() -> None:
    from impact_hal.monitor.recording import _Trail

    trail = _Trail(seconds=2.0, checkpoint=0.5)
    tails, heads = [], []
    for i in range(150):  # 5 s at 30 Hz
        tail, head = trail.add(i / 30.0, np.array([i, 0.0, 0.0]))
        tails.append(tail)
        heads.append(len(head))
    assert sum(t is not None for t in tails) == 10  # every 0.5 s
    assert max(heads) <= 16  # at most one checkpoint's worth of points per frame
    last_tail = next(t for t in reversed(tails) if t is not None)
    assert len(last_tail) <= 61 and last_tail[-1][0] > 130  # only the last 2 s, up to date


# -------------------------------------------------------------------------- the saved recording


def test_saved_recording_has_one_timeline_the_blueprint_and_is_compacted(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    pytest.importorskip("pinocchio")
    import rerun.chunk as rc

    out = tmp_path / "m.rrd"
    view = sample_recording(out, seconds=1.0)
    before, after = view.compaction
    assert out.stat().st_size == after and 0 < after <= before
    assert not list(tmp_path.glob("*.optimizing"))
    reader = rc.RrdReader(out)
    assert [b.application_id for b in reader.blueprints()] == ["impact_hal_test"]
    schema = reader.store(store=reader.recordings()[0]).schema()
    paths = set(schema.entity_paths())
    for needed in (
        "/world/robot/panda_hand",
        "/world/robot/panda_link0/collision_0",
        "/world/scene/eraser",
        "/world/scene/ink",
        "/world/scene/ink_erased",
        "/world/stiffness",
        "/world/wrench",
        "/world/tcp_trail/tail",
        "/stiffness/k_st",
        "/stiffness/K_z",
        "/force/norm",
        "/force/band_low",
        "/task/erased_fraction",
        "/gripper/width_cm",
        "/cameras/wrist",
        "/world/cameras/back",
        "/events/faults",
    ):
        assert needed in paths, needed
    timelines = {c.name for c in schema.index_columns()}
    assert timelines == {bp.TIMELINE}  # no wall-clock log_time, no log_tick
    stats = rc.RrdReader(out).store(store=reader.recordings()[0]).summary()
    assert "EncodedImage" in stats  # camera frames stored as JPEG


def test_compaction_leaves_a_file_it_cannot_read_as_it_was(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    from impact_hal.monitor.recording import compact_recording

    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording at all")
    assert compact_recording(bad) == (22, 22)
    assert bad.read_bytes() == b"not a recording at all"
    assert not list(tmp_path.glob("*.optimizing"))


# -------------------------------------------------------------------------- impact view


def _view_args(file: Path, *extra: str) -> argparse.Namespace:
    from impact_hal.monitor.view import add_view_parser

    parser = argparse.ArgumentParser(prog="impact")
    add_view_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["view", str(file), *extra])


def test_view_uses_the_recordings_blueprint_or_adds_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rerun")
    pytest.importorskip("pinocchio")
    import rerun as rr

    from impact_hal.monitor.view import recording_info

    ours = tmp_path / "ours.rrd"
    sample_recording(ours, seconds=0.3)
    info = recording_info(ours)
    assert info.application_id == "impact_hal_test" and info.has_blueprint and info.cameras == ("back", "wrist")
    args = _view_args(ours, "--web", "--print-command")
    assert args.func(args) == 0
    line = capsys.readouterr().out.strip()
    assert str(ours) in line and ".rbl" not in line and "--renderer webgl" in line and "127.0.0.1" in line

    bare = tmp_path / "bare.rrd"  # e.g. an older recording: no blueprint in it
    rec = rr.RecordingStream("someone_else")
    rec.save(str(bare))
    rec.set_time("sim_time", duration=0.0)
    rec.log("cameras/top", rr.Image(np.zeros((4, 4, 3), np.uint8)))
    rec.flush()
    rec.disconnect()
    info = recording_info(bare)
    assert not info.has_blueprint and info.cameras == ("top",)
    args = _view_args(bare, "--print-command")
    assert args.func(args) == 0
    assert "impact_monitor.rbl" in capsys.readouterr().out


def test_view_refuses_what_is_not_a_recording(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    text = tmp_path / "notes.rrd"
    text.write_text("hello")
    for path, message in ((text, "not a rerun recording"), (tmp_path / "missing.rrd", "no such file")):
        args = _view_args(path)
        with pytest.raises(ConfigError, match=message):
            args.func(args)


# -------------------------------------------------------------------------- the monitor node's choices


def test_fault_text_names_every_fault_bit_without_a_list_of_them() -> None:
    from impact_hal.nodes.monitor import fault_level, fault_text
    from impact_hal.transport.messages import ControllerDiagnostics, Fault

    every = Fault(0)
    for f in Fault:
        every |= f
    diag = ControllerDiagnostics(1.0, 200.0, np.eye(6), np.zeros(6), np.zeros(6), 0.5, every, True)
    text = fault_text(diag)
    assert text.startswith("controller holding at k_min")
    for f in Fault:
        if f:
            assert f.name in text
    assert fault_level(diag) == "ERROR"
    tracking = ControllerDiagnostics(1.0, 200.0, np.eye(6), np.zeros(6), np.zeros(6), 0.5, Fault.ENERGY_TANK, False)
    assert fault_level(tracking) == "WARN"
    assert fault_level(ControllerDiagnostics(1.0, 200.0, np.eye(6), np.zeros(6), np.zeros(6))) == "INFO"


def test_force_band_is_the_tasks_gauge_band_and_only_where_a_task_runs() -> None:
    from impact_hal.config import ImpactConfig, load_config
    from impact_hal.nodes.monitor import config_scene, default_force_band
    from impact_hal.tasks import GaugeBand

    root = Path(__file__).resolve().parent.parent
    scene = config_scene(load_config(root / "configs" / "mujoco_wipe.toml"))
    assert scene is not None and scene.name == "wipe"
    assert default_force_band(scene) == (GaugeBand().low, GaugeBand().high)
    assert default_force_band(build_scene("empty", 0)) is None
    assert default_force_band(None) is None
    assert config_scene(ImpactConfig()) is None  # no scene named (a real robot): nothing to draw


def test_monitor_node_draws_robot_scene_and_faults_from_zenoh(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    pytest.importorskip("rerun")
    pytest.importorskip("pinocchio")
    import time

    import rerun.chunk as rc
    from test_nodes_util import wait_for

    from impact_hal.monitor.recording import MonitorView
    from impact_hal.nodes.monitor import MonitorNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import ControllerDiagnostics, Fault, RobotObservation
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    out = tmp_path / "node.rrd"
    scene = build_scene("wipe", 0)
    view = MonitorView("node_test", save=out, scene=scene)
    monitor = MonitorNode(view, "monbot", scene=scene, rate=30.0, transport=transport)
    src = Node("src", "monbot", transport=transport, health_period=None)
    eraser = scene.body("eraser")
    assert eraser.grasp is not None
    grasp = eraser.pose.compose(eraser.grasp)
    try:
        state = src.publisher(keys.state("monbot"), RobotObservation)
        diag = src.publisher(keys.diagnostics("monbot"), ControllerDiagnostics)
        assert wait_for(state.matched, 10.0) and wait_for(diag.matched, 10.0)
        k = np.diag([200.0, 200.0, 200.0, 30.0, 30.0, 30.0])
        for i in range(8):
            t = 0.05 * i
            arm = arm_state(t)
            tcp = Pose(grasp.position + np.array([0.0, 0.0, 0.01 * i]), grasp.quaternion)
            arm = ArmState(arm.q, arm.dq, arm.tau, tcp, Twist(), t)
            gripper = GripperState(0.025, 0.0, 20.0, i >= 2, t)
            state.put(RobotObservation(arm, Wrench(stamp=t), gripper))
            faults = Fault.SPEED_REFLEX if 3 <= i < 5 else Fault.NONE
            diag.put(ControllerDiagnostics(t, 200.0, k, np.zeros(6), np.zeros(6), 0.02, faults, 3 <= i < 5))
            time.sleep(0.02)
            monitor.tick()
        time.sleep(0.1)
        monitor.on_stop()
        assert monitor.drawn["state"] >= 4
        assert monitor._bodies is not None and monitor._bodies.held == "eraser"  # carried by the hand
        assert monitor._last_faults == (0, False)
    finally:
        src.close()
        monitor.close()
    reader = rc.RrdReader(out)
    paths = set(reader.store(store=reader.recordings()[0]).schema().entity_paths())
    assert {"/world/robot/panda_hand", "/world/scene/eraser", "/events/faults", "/stiffness/k_st"} <= paths


def test_monitor_node_draws_task_progress_and_ink_from_task_state(tmp_path: Path) -> None:
    """The controller's `TaskState` over Zenoh: the monitor logs the erased fraction and the
    insertion depth on the progress panel, draws the ink from the mask (none before it), and puts
    the success edge on the timeline, through the demo's `MonitorView.log_task`."""
    pytest.importorskip("zenoh")
    pytest.importorskip("rerun")
    import time

    import rerun.chunk as rc
    from test_nodes_util import wait_for

    from impact_hal.monitor.recording import MonitorView
    from impact_hal.nodes.monitor import MonitorNode
    from impact_hal.transport import keys
    from impact_hal.transport.messages import TaskState
    from impact_hal.transport.node import Node
    from impact_hal.transport.session import TransportConfig, free_port

    transport = TransportConfig(port=free_port())
    out = tmp_path / "task.rrd"
    scene = build_scene("wipe", 0)
    view = MonitorView("task_test", save=out, scene=scene, robot=False, ink=False)
    logged: list[tuple[str, Any]] = []
    log_task, log_ink = view.log_task, view._scene.log_ink  # type: ignore[union-attr]
    view.log_task = lambda state: (logged.append(("task", dict(state))), log_task(state))[1]  # type: ignore[method-assign]
    view._scene.log_ink = lambda rec, mask: (logged.append(("ink", tuple(mask))), log_ink(rec, mask))[1]  # type: ignore[union-attr,method-assign]
    monitor = MonitorNode(view, "taskbot", scene=scene, rate=30.0, transport=transport)
    src = Node("src", "taskbot", transport=transport, health_period=None)
    n = len(view._scene.cells)  # type: ignore[union-attr]
    try:
        pub = src.publisher(keys.task("taskbot"), TaskState)
        assert wait_for(pub.matched, 10.0)
        for i in range(5):
            mask = tuple(j < i * n // 4 for j in range(n))
            pub.put(TaskState(0.1 * i, "wipe", i == 4, sum(mask) / n, mask))
            assert wait_for(
                lambda i=i: monitor._task is not None and monitor._task.stamp == pytest.approx(0.1 * i), 5.0
            )
            monitor.tick()
        monitor.tick()  # nothing new: nothing drawn again
        time.sleep(0.05)
        monitor.on_stop()
    finally:
        src.close()
        monitor.close()
    assert monitor.drawn["task"] == 5
    fractions = [s["erased_fraction"] for k, s in logged if k == "task"]
    assert fractions == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0], abs=1.0 / n)
    masks = [m for k, m in logged if k == "ink"]
    assert len(masks) == 5 and sum(masks[-1]) == n and sum(masks[2]) == 2 * n // 4
    reader = rc.RrdReader(out)
    paths = set(reader.store(store=reader.recordings()[0]).schema().entity_paths())
    assert {"/task/erased_fraction", "/world/scene/ink", "/world/scene/ink_erased", "/events/task"} <= paths
    assert not any("insertion_depth" in s for k, s in logged if k == "task")  # no plug in this scene
