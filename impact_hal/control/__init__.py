"""Control: Cartesian impedance (paper eqs. 1-3), stiffness laws (Algorithm 1), safety (docs/safety.md), the 1 kHz loop.

Pure computation: no I/O, no backend imports. `build_controller` wires the pieces from a config.
"""

from __future__ import annotations

from impact_hal.config import ControllerConfig, SafetyConfig
from impact_hal.control.impedance import CartesianImpedanceController, ControlDiagnostics
from impact_hal.control.loop import ControlLoop, TickTimer
from impact_hal.control.passivity import EnergyTank
from impact_hal.control.safety import (
    Rejection,
    SafetyCounters,
    TargetGuard,
    TorqueLimiter,
    check_stiffness,
    clamp_stiffness,
    clip_error,
    clip_twist,
)
from impact_hal.control.stiffness import (
    STIFFNESS_LAWS,
    FixedStiffness,
    LearnedStiffness,
    SelfTuningStiffness,
    StiffnessLaw,
    make_stiffness,
)
from impact_hal.model import RobotModel
from impact_hal.types import RobotSpec

__all__ = [
    "STIFFNESS_LAWS",
    "CartesianImpedanceController",
    "ControlDiagnostics",
    "ControlLoop",
    "EnergyTank",
    "FixedStiffness",
    "LearnedStiffness",
    "Rejection",
    "SafetyCounters",
    "SelfTuningStiffness",
    "StiffnessLaw",
    "TargetGuard",
    "TickTimer",
    "TorqueLimiter",
    "build_controller",
    "check_stiffness",
    "clamp_stiffness",
    "clip_error",
    "clip_twist",
    "make_stiffness",
]


def build_controller(
    spec: RobotSpec,
    config: ControllerConfig | None = None,
    safety: SafetyConfig | None = None,
    model: RobotModel | None = None,
) -> CartesianImpedanceController:
    """The configured controller for a robot `spec` (stiffness law from `config.stiffness`)."""
    from impact_hal.model import default_model

    config = config or ControllerConfig()
    if model is None:  # J at the frame the backend reports the TCP pose of
        model = default_model() if spec.tcp_frame == default_model().tcp_frame else RobotModel(tcp_frame=spec.tcp_frame)
    safety = safety or SafetyConfig()
    return CartesianImpedanceController(
        model,
        spec,
        make_stiffness(config),
        config,
        safety,
        error_clip=safety.error_clip,  # type: ignore[arg-type]
        target_timeout=safety.target_timeout or None,
        singular_damping=config.singular_damping,
    )
