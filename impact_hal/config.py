"""Typed configuration from TOML, and the lazy backend registry.

A config file picks the backend in one line (``[backend] name = "mujoco"``); every other key of
the ``[backend]`` table is passed to that backend's constructor and checked against its
signature. Unknown sections, keys and backends raise `ConfigError` listing the valid ones.

Backends are ``"module:Class"`` strings, imported only when used, so ``import impact_hal``
never imports a simulator. Third-party backends register under the entry-point group
``impact_hal.backends``.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

from impact_hal.errors import BackendNotFoundError, ConfigError
from impact_hal.types import CameraSpec

if TYPE_CHECKING:
    from impact_hal.interfaces import Robot

__all__ = [
    "BUILTIN_BACKENDS",
    "BackendConfig",
    "ControllerConfig",
    "ImpactConfig",
    "SafetyConfig",
    "available_backends",
    "create_robot",
    "load_backend",
    "load_config",
    "read_toml",
]

BUILTIN_BACKENDS: dict[str, str] = {
    "mock": "impact_hal.backends.mock:MockRobot",
    "mujoco": "impact_hal.backends.mujoco:MujocoRobot",
    "pybullet": "impact_hal.backends.pybullet:PyBulletRobot",
    "fci": "impact_hal.backends.fci:FrankaRobot",
}
ENTRY_POINT_GROUP = "impact_hal.backends"
STIFFNESS_LAWS = ("adaptive", "low", "high", "learned")
X_ERR_NORMS = ("full", "along_motion")  # Algorithm 1's error measure (docs/stiffness.md); "full": the paper
DIRECTIONS = ("step", "window")  # the motion direction P (docs/stiffness.md); "step": the paper


def _check_keys(where: str, given: Mapping[str, Any], valid: list[str]) -> None:
    unknown = sorted(set(given) - set(valid))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(valid)}")


def _from_table(cls: type, where: str, table: Mapping[str, Any]) -> Any:
    """Build a dataclass from a TOML table, rejecting unknown keys and wrong types."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _check_keys(where, table, list(fields))
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        default = fields[key].default
        if isinstance(default, bool) and not isinstance(value, bool):
            raise ConfigError(f"{where}.{key} must be true or false, got {value!r}")
        if isinstance(default, float) and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ConfigError(f"{where}.{key} must be a number, got {value!r}")
        if isinstance(default, tuple):
            value = tuple(value)
        kwargs[key] = float(value) if isinstance(default, float) else value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class ControllerConfig:
    """Impedance controller and stiffness law parameters; defaults are the paper's (Sec. IV-D)."""

    stiffness: str = "adaptive"
    k_min: float = 200.0
    k_max: float = 1000.0
    k_rot: float = 30.0
    zeta: float = 0.7
    alpha: float = 1000.0
    x_err_th: float = 0.05
    f_dot_th: float = 2.0
    nullspace_stiffness: float = 10.0
    passivity_guard: bool = False
    tank_energy_max: float = 2.0
    force_filter_hz: float = 0.0  # low-pass on |F_ext| before the force-drop rate; 0 = off (the paper)
    singular_damping: float = 1e-6  # mu in (J M^-1 J^T + mu I)^-1 near singularities
    min_step: float = 1e-6  # m; |P| below this keeps the last motion direction
    # Variants of Algorithm 1, all off by default (the paper's law); see docs/stiffness.md.
    x_err_norm: str = "full"  # "full": ||X_err|| (paper) | "along_motion": |P_hat . X_err|
    direction: str = "step"  # "step": P = X_d(t) - X_d(t-1) (paper) | "window": leaky sum of the steps
    direction_window: float = 0.3  # s; the time constant T of direction = "window"
    direction_tangential: bool = False  # True: P without its component along F_ext while in contact
    tangential_force_th: float = 5.0  # N; ||F_ext_trans|| above which it projects (why 5: docs/stiffness.md)

    def __post_init__(self) -> None:
        if self.stiffness not in STIFFNESS_LAWS:
            raise ValueError(f"stiffness must be one of {list(STIFFNESS_LAWS)}, got {self.stiffness!r}")
        if self.x_err_norm not in X_ERR_NORMS:
            raise ValueError(f"x_err_norm must be one of {list(X_ERR_NORMS)}, got {self.x_err_norm!r}")
        if self.direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {list(DIRECTIONS)}, got {self.direction!r}")
        if not isinstance(self.direction_tangential, bool):
            raise ValueError(f"direction_tangential must be true or false, got {self.direction_tangential!r}")
        for name in ("direction_window", "tangential_force_th"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 < value < float("inf")):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not 0.0 < self.k_min <= self.k_max:
            raise ValueError(f"need 0 < k_min <= k_max, got k_min={self.k_min}, k_max={self.k_max}")
        for name in ("k_rot", "zeta", "alpha", "x_err_th", "f_dot_th", "tank_energy_max"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("nullspace_stiffness", "force_filter_hz"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("singular_damping", "min_step"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the controller enforces before any torque leaves it."""

    torque_rate_limit: float = 1000.0  # Nm/s, i.e. 1 Nm per 1 ms tick, as libfranka's limiter
    max_position_error: float = 0.1  # m; Cartesian error clipping (SERL-style)
    max_orientation_error: float = 0.5  # rad
    max_target_jump: float = 0.1  # m between consecutive targets
    max_target_rotation_jump: float = 0.5  # rad between consecutive targets
    workspace_min: tuple[float, float, float] = (0.1, -0.6, -0.05)
    workspace_max: tuple[float, float, float] = (0.85, 0.6, 0.9)
    error_clip: str = "norm"  # "norm": clip |e| (keeps direction) | "axis": clip per axis (SERL)
    target_timeout: float = 0.0  # s of backend time; 0 = off; an older target -> hold at k_min
    # The envelope of docs/safety.md (issue 15). Feed-forward twist of a target, by norm: above
    # twist_clip_* it is scaled down to it (counted), above max_twist_* the target is rejected.
    # Our own sources: the scripted operator's min-jerk moves peak at 1.875 x its average speed,
    # at most 0.45 m/s and 1.9 rad/s (measured: 0.44 m/s wipe, 1.16 rad/s plug); the policy
    # sends none. A sustained twist v on a still pose offsets the TCP by 2 zeta v / sqrt(k)
    # (10 cm per m/s at k_min), so a clip that keeps it within 1 cm (0.1 m/s) would cut
    # legitimate targets: the clip is the hard limit by default, i.e. reject (docs/safety.md).
    max_twist_linear: float = 0.9  # m/s, twice the operator's peak; beyond: Rejection.TWIST
    max_twist_angular: float = 2.5  # rad/s, libfranka's Cartesian rotational limit; beyond: Rejection.TWIST
    twist_clip_linear: float = 0.9  # m/s (<= max_twist_linear); beyond: scaled down to it
    twist_clip_angular: float = 2.5  # rad/s (<= max_twist_angular)
    # Full 6x6 K of a target (learned law): eigenvalues of the translational block above
    # ControllerConfig.k_max and of the rotational block above this are clamped (counted).
    # Nm/rad: the upper bound of franka_ros' cartesian impedance example (compliance_param.cfg, 0-30),
    # also the paper's k_rot; translational: k_max (1000 N/m, the paper's; franka_ros allows up to 4000)
    max_rotational_stiffness: float = 30.0
    symmetry_tolerance: float = 1e-6  # relative (to max |K|): a less symmetric K is rejected
    # Speed reflexes (libfranka include/franka/rate_limiting.h: Cartesian 1.7 m/s, 2.5 rad/s;
    # joints 2.175 rad/s (1-4), 2.61 rad/s (5-7), the RobotSpec.dq_max of the Panda model).
    # Above any of them the controller holds at k_min where the reflex fired; 0 = that check off.
    # The angular one is off by default: libfranka's 2.5 rad/s bounds Cartesian motion-generator
    # commands, and one wrist joint at its own limit (2.61 rad/s) already turns the TCP faster,
    # so it would fire on motions the joint limits allow; the joint reflex bounds rotation.
    max_tcp_speed: float = 1.7  # m/s
    max_tcp_angular_speed: float = 0.0  # rad/s; 0 = off (see above)
    max_joint_speed_scale: float = 1.0  # x RobotSpec.dq_max per joint
    # s; the speeds are low-passed (first order) before the comparison, so a one-sample spike
    # (noise of a differentiated encoder signal) is no reflex; a real runaway took 50 ms from
    # 0.5 to 1.5 m/s (wipe, seed 22), so 10 ms delays the reflex by about that much
    reflex_filter_time: float = 0.01
    # A reflex hold brakes: the C(q, dq) dq feed-forward (which, compensated, feeds the arm energy
    # ~ dq^3 at runaway speeds) is dropped and every joint gets the damping D_i = scale x
    # tau_max_i / dq_max_i (the damping that spends the joint's whole torque at its speed limit)
    reflex_brake_scale: float = 1.0
    reflex_rest_fraction: float = 0.1  # a reflex hold may end once all speeds stay below this fraction ...
    reflex_rest_time: float = 0.2  # s ... of their limits for this long (then the resume rule, docs/safety.md)

    def __post_init__(self) -> None:
        for name in (
            "torque_rate_limit",
            "max_position_error",
            "max_orientation_error",
            "max_target_jump",
            "max_target_rotation_jump",
            "max_twist_linear",
            "max_twist_angular",
            "twist_clip_linear",
            "twist_clip_angular",
            "max_rotational_stiffness",
            "symmetry_tolerance",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < float("inf")):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.twist_clip_linear > self.max_twist_linear or self.twist_clip_angular > self.max_twist_angular:
            raise ValueError("twist_clip_linear/angular must not exceed max_twist_linear/angular")
        for name in (
            "max_tcp_speed",
            "max_tcp_angular_speed",
            "max_joint_speed_scale",
            "reflex_rest_time",
            "reflex_filter_time",
            "reflex_brake_scale",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0 (0: off), got {value!r}")
        if not 0.0 < self.reflex_rest_fraction <= 1.0:
            raise ValueError(f"reflex_rest_fraction must be in (0, 1], got {self.reflex_rest_fraction!r}")
        if self.error_clip not in ("norm", "axis"):
            raise ValueError(f"error_clip must be 'norm' or 'axis', got {self.error_clip!r}")
        if self.target_timeout < 0.0:
            raise ValueError(f"target_timeout must be >= 0, got {self.target_timeout}")
        if len(self.workspace_min) != 3 or len(self.workspace_max) != 3:
            raise ValueError("workspace_min and workspace_max need 3 numbers each")
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max, strict=True)):
            raise ValueError("workspace_min must be below workspace_max on every axis")


@dataclass(frozen=True)
class BackendConfig:
    """Which backend, and the options passed to its constructor."""

    name: str = "mock"
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ImpactConfig:
    """One whole configuration: robot name, backend, cameras, controller and safety."""

    robot: str = "panda"
    backend: BackendConfig = field(default_factory=BackendConfig)
    cameras: tuple[CameraSpec, ...] = (CameraSpec("wrist"), CameraSpec("back"))
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    transport: Mapping[str, Any] = field(default_factory=dict)  # [transport]: see transport.session
    source: Path | None = None

    def with_backend(self, name: str, **options: Any) -> ImpactConfig:
        """The same config on another backend (keeps the options the new backend accepts)."""
        merged = {**self.backend.options, **options}
        return dataclasses.replace(self, backend=BackendConfig(name, merged))


_TOP_KEYS = ["robot", "backend", "cameras", "controller", "safety", "transport"]
_CAMERA_KEYS = ["height", "width", "fps"]


def _table(where: str, key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: [{key}] must be a table, got {type(value).__name__}")
    return dict(value)


def parse_config(data: Mapping[str, Any], source: Path | None = None) -> ImpactConfig:
    """Validate a parsed TOML document into an `ImpactConfig`."""
    where = str(source) if source else "config"
    _check_keys(where, data, _TOP_KEYS)
    robot = data.get("robot", "panda")
    if not isinstance(robot, str) or not robot.isidentifier():
        raise ConfigError(f"{where}: robot must be a name made of letters, digits and _, got {robot!r}")
    backend_table = dict(data.get("backend", {}))
    if not isinstance(data.get("backend", {}), Mapping):
        raise ConfigError(f'{where}: [backend] must be a table with at least `name = "..."`')
    name = backend_table.pop("name", "mock")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: backend.name must be a string; registered: {available_backends()}")
    cams_table = data.get("cameras")
    cameras: tuple[CameraSpec, ...]
    if cams_table is None:
        cameras = ImpactConfig.cameras
    else:
        if not isinstance(cams_table, Mapping):
            raise ConfigError(f"{where}: [cameras] must be a table of [cameras.<name>] tables")
        specs = []
        for cam_name, cam in cams_table.items():
            if not isinstance(cam, Mapping):
                raise ConfigError(f"{where}: cameras.{cam_name} must be a table with keys {_CAMERA_KEYS}")
            _check_keys(f"{where} [cameras.{cam_name}]", cam, _CAMERA_KEYS)
            try:
                specs.append(CameraSpec(cam_name, **cam))
            except ValueError as exc:
                raise ConfigError(f"{where} [cameras.{cam_name}]: {exc}") from None
        cameras = tuple(specs)
    return ImpactConfig(
        robot=robot,
        backend=BackendConfig(name, backend_table),
        cameras=cameras,
        controller=_from_table(ControllerConfig, f"{where} [controller]", data.get("controller", {})),
        safety=_from_table(SafetyConfig, f"{where} [safety]", data.get("safety", {})),
        transport=_table(where, "transport", data.get("transport", {})),
        source=source,
    )


def read_toml(path: str | Path, what: str = "config") -> tuple[dict[str, Any], Path]:
    """The top-level table of the TOML file at `path`, and the path; a missing file or bad TOML
    is one ConfigError line (``<what> file not found: ...``, ``<path>: invalid TOML: ...``)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} file not found: {p}")
    try:
        return tomllib.loads(p.read_text()), p
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None


def load_config(path: str | Path) -> ImpactConfig:
    """Read and validate a TOML config file."""
    return parse_config(*read_toml(path, "config"))


def _entry_point_backends() -> dict[str, str]:
    found: dict[str, str] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found[ep.name] = ep.value
    return found


def available_backends() -> list[str]:
    """Names of the built-in and entry-point backends (none is imported)."""
    return sorted({**BUILTIN_BACKENDS, **_entry_point_backends()})


def load_backend(name: str) -> type[Robot]:
    """Import and return the Robot class registered under `name`."""
    registry = {**_entry_point_backends(), **BUILTIN_BACKENDS}
    if name not in registry:
        raise BackendNotFoundError(f"unknown backend {name!r}; registered backends: {sorted(registry)}")
    target = registry[name]
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = {"mujoco": "mujoco", "pybullet": "pybullet", "fci": "franka"}.get(name, name)
        raise BackendNotFoundError(
            f"backend {name!r} ({target}) could not be imported: {exc}. "
            f"Install its extra: pip install 'impact_hal[{extra}]'"
        ) from exc
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BackendNotFoundError(f"backend {name!r}: {module_name} has no attribute {attr!r}") from None


def backend_options(cls: type, options: Mapping[str, Any]) -> dict[str, Any]:
    """Check `options` against the backend constructor's keyword parameters."""
    params = inspect.signature(cls.__init__).parameters
    valid = [p for p in params if p not in ("self", "cameras") and params[p].kind is not inspect.Parameter.VAR_KEYWORD]
    _check_keys(f"[backend] for {cls.__name__}", options, ["name", *valid])
    return dict(options)


def create_robot(config: ImpactConfig | str | Path | None = None, **overrides: Any) -> Robot:
    """Construct (not connect) the configured robot. `overrides` replace [backend] options."""
    if config is None:
        cfg = ImpactConfig()
    elif isinstance(config, ImpactConfig):
        cfg = config
    else:
        cfg = load_config(config)
    cls = load_backend(cfg.backend.name)
    options = backend_options(cls, {**cfg.backend.options, **overrides})
    try:
        return cls(cameras=cfg.cameras, **options)  # type: ignore[call-arg]
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"backend {cfg.backend.name!r}: {exc}") from exc
