"""The monitor's layout: one rerun blueprint for the live viewer, the saved recording and the web viewer.

Left: the robot and the scene in 3D (stiffness ellipsoid, F_ext arrow, target, TCP trail) over
the two cameras. Right: the stiffness story (k_st beside K_x, K_y, K_z on one fixed range, so a
constant 200 N/m is a flat line, not rounding noise blown up), the contact force (|F| and F_z,
with the task's force band), task progress and gripper, and a text timeline of faults, holds
and node health, with joints, F_ext components and the controller's F_c in tabs beside it.

The entity paths the view logs to live here too, so what is drawn and what is laid out cannot
drift apart. Nothing here imports rerun at module level.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ELLIPSOID_M_PER_N_PER_M",
    "TIMELINE",
    "Layout",
    "build_blueprint",
    "ellipsoid_scale_text",
    "panel_names",
    "series_styles",
    "stiffness_range_for",
]

TIMELINE = "sim_time"  # the backend clock (s): sim time in simulation, robot time on hardware
ELLIPSOID_M_PER_N_PER_M = 2e-4  # semi-axis per N/m: 200 N/m -> 4 cm, 1000 N/m -> 20 cm
WRENCH_M_PER_N = 0.005  # arrow length per N of F_ext: 20 N -> 10 cm

# entity paths (shared by `MonitorView` and the blueprint)
WORLD = "world"
TCP = "world/tcp"
TARGET = "world/target"
TRAIL = "world/tcp_trail"
ELLIPSOID = "world/stiffness"
WRENCH_ARROW = "world/wrench"
CAMERA_POSES = "world/cameras"
CAMERAS = "cameras"
STIFFNESS = "stiffness"
FORCE = "force"
TASK = "task"
GRIPPER = "gripper"
JOINTS = "joints"
WRENCH = "wrench"
CONTROLLER = "controller"
EVENTS = "events"

# where the 3D eye starts: behind and left of the table, looking at the workspace in front of the robot
EYE_POSITION = (1.25, -0.95, 0.8)
EYE_TARGET = (0.45, 0.0, 0.1)


def ellipsoid_scale_text() -> str:
    """The ellipsoid's scale, as the 3D view states it."""
    return f"stiffness ellipsoid: 1 cm = {0.01 / ELLIPSOID_M_PER_N_PER_M:.0f} N/m"


@dataclass(frozen=True)
class Layout:
    """What the blueprint depends on: camera names, the stiffness range (N/m) and the force band (N)."""

    cameras: tuple[str, ...] = ("wrist", "back")
    stiffness_range: tuple[float, float] = (0.0, 1100.0)
    force_band: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        lo, hi = self.stiffness_range
        if not 0.0 <= lo < hi:
            raise ValueError(f"stiffness_range needs 0 <= low < high, got {self.stiffness_range}")
        if self.force_band is not None and not 0.0 <= self.force_band[0] < self.force_band[1]:
            raise ValueError(f"force_band needs 0 <= low < high, got {self.force_band}")


def stiffness_range_for(k_max: float | None) -> tuple[float, float]:
    """A fixed stiffness axis: 0 to 10 % above the law's k_max (1000 N/m without one)."""
    top = 1000.0 if k_max is None or k_max <= 0 else float(k_max)
    return 0.0, 1.1 * top


def _panels(layout: Layout) -> dict[str, Any]:
    import rerun.blueprint as rrb

    force_name = "Contact force (N): |F|, F_z"
    if layout.force_band is not None:
        force_name += f", task band {layout.force_band[0]:g}-{layout.force_band[1]:g}"
    panels: dict[str, Any] = {
        "3d": rrb.Spatial3DView(
            name=f"Robot and scene ({ellipsoid_scale_text()})",
            origin=WORLD,
            line_grid=rrb.LineGrid3D(visible=False),  # the table top is at z = 0, where the grid would be
            eye_controls=rrb.EyeControls3D(position=EYE_POSITION, look_target=EYE_TARGET, eye_up=(0.0, 0.0, 1.0)),
        ),
        "stiffness": rrb.TimeSeriesView(
            name="Stiffness (N/m): k_st, K_x, K_y, K_z",
            origin=STIFFNESS,
            axis_y=rrb.ScalarAxis(range=layout.stiffness_range, zoom_lock=False),
        ),
        "force": rrb.TimeSeriesView(name=force_name, origin=FORCE),
        "task": rrb.TimeSeriesView(
            name="Task progress: erased fraction, insertion depth (cm)",
            origin=TASK,
            axis_y=rrb.ScalarAxis(range=(0.0, 1.6), zoom_lock=False),
        ),
        "gripper": rrb.TimeSeriesView(name="Gripper: width (cm), force (N), holding", origin=GRIPPER),
        "events": rrb.TextLogView(name="Faults, holds and health", origin=EVENTS),
        "joints": rrb.TimeSeriesView(name="Joints q1-q7 (rad)", origin=JOINTS),
        "wrench": rrb.TimeSeriesView(name="F_ext components (N, Nm)", origin=WRENCH),
        "controller": rrb.TimeSeriesView(name="Controller: F_c, target age, holding", origin=CONTROLLER),
    }
    for cam in layout.cameras:
        panels[f"camera:{cam}"] = rrb.Spatial2DView(name=f"{cam} camera", origin=f"{CAMERAS}/{cam}")
    return panels


def build_blueprint(layout: Layout | None = None) -> Any:
    """The rerun `Blueprint` for `layout` (default: wrist and back cameras, 0-1100 N/m, no band)."""
    import rerun.blueprint as rrb

    layout = layout or Layout()
    p = _panels(layout)
    cams = [p[f"camera:{c}"] for c in layout.cameras]
    left = rrb.Vertical(p["3d"], rrb.Horizontal(*cams), row_shares=[2.3, 1.0]) if cams else p["3d"]
    right = rrb.Vertical(
        p["stiffness"],
        p["force"],
        rrb.Horizontal(p["task"], p["gripper"]),
        rrb.Tabs(p["events"], p["joints"], p["wrench"], p["controller"], active_tab=0),
        row_shares=[1.2, 1.2, 1.0, 1.0],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[1.25, 1.0]),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )


def panel_names(layout: Layout | None = None) -> list[str]:
    """The names of the blueprint's views, in layout order (what a test looks for in the viewer)."""
    layout = layout or Layout()
    p = _panels(layout)
    order = ["3d", *(f"camera:{c}" for c in layout.cameras), "stiffness", "force", "task", "gripper"]
    order += ["events", "joints", "wrench", "controller"]
    return [str(p[k].name) for k in order]


def series_styles() -> Sequence[tuple[str, str, tuple[int, int, int]]]:
    """(entity, legend name, colour) of the series whose look the view fixes once (static)."""
    styles = [
        (f"{STIFFNESS}/k_st", "k_st", (230, 60, 200)),
        (f"{STIFFNESS}/K_x", "K_x", (220, 80, 60)),
        (f"{STIFFNESS}/K_y", "K_y", (70, 170, 70)),
        (f"{STIFFNESS}/K_z", "K_z", (60, 110, 230)),
        (f"{FORCE}/norm", "|F|", (240, 140, 20)),
        (f"{FORCE}/F_z", "F_z", (60, 110, 230)),
        (f"{FORCE}/band_low", "band low", (150, 150, 150)),
        (f"{FORCE}/band_high", "band high", (150, 150, 150)),
        (f"{TASK}/erased_fraction", "erased fraction", (40, 160, 220)),
        (f"{TASK}/insertion_depth_cm", "insertion depth (cm)", (200, 120, 40)),
        (f"{GRIPPER}/width_cm", "width (cm)", (90, 90, 200)),
        (f"{GRIPPER}/force", "force (N)", (200, 90, 90)),
        (f"{GRIPPER}/object_detected", "holding", (60, 170, 60)),
    ]
    return styles
