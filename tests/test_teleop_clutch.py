"""ClutchMapper: relative (clutched) control, frame transform, trigger, retain/discard edges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from impact_hal import geometry
from impact_hal.teleop import OPENXR_TO_ROBOT, ClutchConfig, ClutchMapper, EpisodeOutcome
from impact_hal.types import Pose, TeleopSample

TCP = Pose(np.array([0.4, 0.1, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))  # top-down


def dev(x: float = 0.0, y: float = 0.0, z: float = 0.0, rot: np.ndarray | None = None) -> Pose:
    return Pose.from_rotation(np.array([x, y, z]), np.eye(3) if rot is None else rot)


def sample(pose: Pose, clutch: bool = True, trigger: float = 0.0, t: float = 0.0, **kw: bool) -> TeleopSample:
    return TeleopSample(pose, clutch, trigger, t, **kw)


def test_nothing_before_the_first_engagement() -> None:
    m = ClutchMapper()
    out = m.update(sample(dev(0.1), clutch=False), TCP)
    assert out.target is None and not out.recording_active and not out.engaged


def test_engagement_anchors_to_the_tcp_and_maps_relative_motion() -> None:
    m = ClutchMapper()
    out = m.update(sample(dev(1.0, 2.0, 3.0), t=0.0), TCP)  # absolute device pose is irrelevant
    assert out.engaged and out.recording_active and m.recording_active
    np.testing.assert_allclose(out.target.pose.position, TCP.position)
    np.testing.assert_allclose(out.target.pose.rotation(), TCP.rotation(), atol=1e-12)
    out = m.update(sample(dev(1.03, 1.98, 3.01), t=0.02), TCP)
    np.testing.assert_allclose(out.target.pose.position, TCP.position + np.array([0.03, -0.02, 0.01]), atol=1e-12)


def test_targets_carry_no_stiffness_and_stamp_from_the_caller() -> None:
    m = ClutchMapper()
    m.update(sample(dev(), t=5.0), TCP, stamp=100.0)
    out = m.update(sample(dev(0.01), t=5.02), TCP, stamp=100.02)
    assert out.target.k_st is None and out.target.stiffness is None
    assert out.target.stamp == pytest.approx(100.02)


def test_frame_transform_and_translation_scale() -> None:
    m = ClutchMapper(ClutchConfig(device_to_robot=OPENXR_TO_ROBOT, translation_scale=0.5))
    m.update(sample(dev()), TCP)
    # OpenXR: -z forward -> robot +x, +x right -> robot -y, +y up -> robot +z
    out = m.update(sample(dev(x=0.02, y=0.04, z=-0.06), t=0.02), TCP)
    np.testing.assert_allclose(out.target.pose.position - TCP.position, [0.03, -0.01, 0.02], atol=1e-12)


def test_rotation_maps_through_the_frame_and_turns_about_the_tcp() -> None:
    m = ClutchMapper(ClutchConfig(device_to_robot=OPENXR_TO_ROBOT))
    m.update(sample(dev()), TCP)
    turn = geometry.so3_exp(np.array([0.0, math.radians(30.0), 0.0]))  # about the device's up axis
    out = m.update(sample(dev(rot=turn), t=0.02), TCP)
    expected = geometry.so3_exp(np.array([0.0, 0.0, math.radians(30.0)])) @ TCP.rotation()  # about robot z
    np.testing.assert_allclose(out.target.pose.rotation(), expected, atol=1e-9)
    np.testing.assert_allclose(out.target.pose.position, TCP.position, atol=1e-12)


def test_rotation_scale() -> None:
    m = ClutchMapper(ClutchConfig(rotation_scale=0.5))
    m.update(sample(dev()), TCP)
    out = m.update(sample(dev(rot=geometry.so3_exp(np.array([0.0, 0.0, 0.4]))), t=0.02), TCP)
    err = geometry.so3_log(out.target.pose.rotation() @ TCP.rotation().T)
    np.testing.assert_allclose(err, [0.0, 0.0, 0.2], atol=1e-9)


def test_release_pauses_updates_and_recording_and_keeps_the_target() -> None:
    m = ClutchMapper()
    m.update(sample(dev()), TCP)
    held = m.update(sample(dev(0.05), t=0.02), TCP).target.pose.position.copy()
    for i, x in enumerate([0.1, -0.3, 0.7]):  # hand moves around with the clutch released
        out = m.update(sample(dev(x), clutch=False, t=0.04 + 0.02 * i), TCP)
        assert not out.recording_active and not out.engaged
        np.testing.assert_allclose(out.target.pose.position, held)
        assert np.all(out.target.twist.vector() == 0.0)
    # re-engage far away: the target continues from the last target, no jump
    out = m.update(sample(dev(0.7), t=0.2), Pose(np.zeros(3)))
    np.testing.assert_allclose(out.target.pose.position, held)
    out = m.update(sample(dev(0.72), t=0.22), TCP)
    np.testing.assert_allclose(out.target.pose.position, held + np.array([0.02, 0.0, 0.0]), atol=1e-12)
    assert m.engagements == 2


def test_anchor_to_tcp_re_anchors_every_engagement() -> None:
    m = ClutchMapper(ClutchConfig(anchor_to_tcp=True))
    m.update(sample(dev()), TCP)
    m.update(sample(dev(0.05), t=0.02), TCP)
    m.update(sample(dev(0.05), clutch=False, t=0.04), TCP)
    measured = Pose(np.array([0.41, 0.1, 0.3]), TCP.quaternion)
    out = m.update(sample(dev(0.05), t=0.06), measured)
    np.testing.assert_allclose(out.target.pose.position, measured.position)


def test_no_engagement_without_a_reference() -> None:
    m = ClutchMapper()
    out = m.update(sample(dev()), None)
    assert out.target is None and not out.engaged
    assert m.update(sample(dev(), t=0.02), TCP).engaged


def test_trigger_sets_the_gripper_aperture_proportionally() -> None:
    m = ClutchMapper(ClutchConfig(max_width=0.08))
    widths = [m.update(sample(dev(), trigger=t), TCP).target.gripper.width for t in (0.0, 0.25, 1.0)]
    np.testing.assert_allclose(widths, [0.08, 0.06, 0.0])
    # the trigger still works with the clutch released (the pose is held)
    out = m.update(sample(dev(0.2), clutch=False, trigger=0.5), TCP)
    assert out.target.gripper.width == pytest.approx(0.04)


def test_trigger_deadband_keeps_the_command() -> None:
    m = ClutchMapper(ClutchConfig(gripper_deadband=1e-3))
    a = m.update(sample(dev(), trigger=0.5), TCP).target.gripper
    b = m.update(sample(dev(), trigger=0.505, t=0.02), TCP).target.gripper
    c = m.update(sample(dev(), trigger=0.6, t=0.04), TCP).target.gripper
    assert b is a and c.width == pytest.approx(0.032)


def test_retain_and_discard_are_edge_triggered() -> None:
    m = ClutchMapper()
    events = []
    buttons = [(False, False), (True, False), (True, False), (False, False), (True, False), (False, True)]
    for i, (r, d) in enumerate(buttons):
        out = m.update(sample(dev(), t=0.02 * i, retain=r, discard=d), TCP)
        events.append(None if out.event is None else out.event.outcome)
    assert events == [None, EpisodeOutcome.RETAIN, None, None, EpisodeOutcome.RETAIN, EpisodeOutcome.DISCARD]


def test_discard_wins_when_both_rise_together() -> None:
    m = ClutchMapper()
    out = m.update(sample(dev(), retain=True, discard=True, t=1.5), TCP)
    assert out.event is not None and out.event.outcome is EpisodeOutcome.DISCARD
    assert not out.event.retain and out.event.stamp == 1.5


def test_twist_estimate_follows_the_hand() -> None:
    m = ClutchMapper(ClutchConfig(twist_smoothing=0.0))
    m.update(sample(dev(), t=0.0), TCP)
    out = m.update(sample(dev(0.002), t=0.02), TCP)
    np.testing.assert_allclose(out.target.twist.linear, [0.1, 0.0, 0.0], atol=1e-9)
    off = ClutchMapper(ClutchConfig(estimate_twist=False))
    off.update(sample(dev()), TCP)
    assert np.all(off.update(sample(dev(0.002), t=0.02), TCP).target.twist.vector() == 0.0)


def test_a_burst_of_samples_never_sends_a_twist_the_controller_rejects() -> None:
    """Two samples 1 ms apart, 2 cm and 0.1 rad between them (a burst on a loaded machine):
    the finite difference says 20 m/s and 100 rad/s; the mapper sends at most its caps, along
    the motion, below the controller's hard limits (0.9 m/s, 2.5 rad/s)."""
    m = ClutchMapper(ClutchConfig(twist_smoothing=0.0))
    m.update(sample(dev(), t=0.0), TCP)
    out = m.update(sample(dev(0.02, rot=geometry.so3_exp(np.array([0.0, 0.0, 0.1]))), t=0.001), TCP)
    lin, ang = out.target.twist.linear, out.target.twist.angular
    assert np.linalg.norm(lin) == pytest.approx(0.8) and np.linalg.norm(ang) == pytest.approx(2.0)
    assert lin[0] > 0.0 and abs(lin[1]) < 1e-9  # the direction of the motion is kept
    slow = m.update(sample(dev(0.022, rot=geometry.so3_exp(np.array([0.0, 0.0, 0.1]))), t=0.021), TCP)
    np.testing.assert_allclose(slow.target.twist.linear, [0.1, 0.0, 0.0], atol=1e-9)  # below the cap: as is
    with pytest.raises(ValueError, match="max_twist_linear"):
        ClutchConfig(max_twist_linear=0.0)


def test_a_tracking_glitch_is_rate_limited() -> None:
    m = ClutchMapper(ClutchConfig(max_step=0.02))
    m.update(sample(dev()), TCP)
    out = m.update(sample(dev(0.5), t=0.02), TCP)
    assert np.linalg.norm(out.target.pose.position - TCP.position) == pytest.approx(0.02)


def test_reset_forgets_everything() -> None:
    m = ClutchMapper()
    m.update(sample(dev()), TCP)
    m.reset()
    assert m.target is None and not m.engaged and m.engagements == 0


def test_mapping_is_deterministic() -> None:
    rng = np.random.default_rng(3)
    poses = [dev(*rng.normal(0, 0.05, 3), rot=geometry.so3_exp(rng.normal(0, 0.2, 3))) for _ in range(20)]

    def run() -> list[np.ndarray]:
        m = ClutchMapper(ClutchConfig(device_to_robot=OPENXR_TO_ROBOT))
        return [m.update(sample(p, t=0.02 * i), TCP).target.pose.matrix() for i, p in enumerate(poses)]

    for a, b in zip(run(), run(), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"device_to_robot": np.diag([1.0, 1.0, -1.0])},  # a reflection
        {"device_to_robot": np.ones((3, 3))},
        {"translation_scale": 0.0},
        {"twist_smoothing": 1.0},
        {"max_width": -1.0},
    ],
)
def test_bad_configs_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="must be"):
        ClutchConfig(**kwargs)


def test_reanchor_continues_from_the_measured_tcp_and_keeps_buttons_and_gripper() -> None:
    """After a controller hold: the next target starts at the TCP, not where the hand went."""
    m = ClutchMapper()
    m.update(sample(dev(0.0), trigger=0.8, t=0.0), TCP)
    m.update(sample(dev(0.20), trigger=0.8, t=0.02, retain=True), TCP)  # the hand moved on 20 cm
    gripper = m.target.gripper
    held = Pose(np.array([0.41, 0.1, 0.3]), TCP.quaternion)  # where the controller holds the arm
    m.reanchor(held)
    assert not m.engaged and np.allclose(m.target.pose.position, held.position)
    out = m.update(sample(dev(0.20), trigger=0.8, t=0.04, retain=True), TCP)  # same hand, retain still held
    assert out.engaged and out.event is None  # the held retain button does not fire again
    np.testing.assert_allclose(out.target.pose.position, held.position, atol=1e-12)
    assert out.target.gripper == gripper and np.allclose(out.target.twist.vector(), 0.0)
    out = m.update(sample(dev(0.21), trigger=0.8, t=0.06, retain=True), TCP)
    np.testing.assert_allclose(out.target.pose.position, held.position + np.array([0.01, 0.0, 0.0]), atol=1e-12)
