"""`FrankaRobot`: the real rig as one `Robot` -- Panda over FCI, a gripper, an F/T source, cameras.

Every constructor keyword is a key of the ``[backend]`` table (configs/franka_real.toml); the
parts are chosen by name from the `GRIPPERS` and `FT_SENSORS` tables and, per camera, from
`CAMERA_KINDS`. Gripper, F/T and cameras stamp with the arm's robot clock and read the arm's
latest kinematics (flange pose for the F/T sensor and a flange-mounted camera).

`FrankaRobot.cameras_without_arm` builds the same cameras from a ``[backend]`` table without the
arm, for a camera node in its own process: it places a flange-mounted camera from the TCP pose
the controller publishes, and the controller then runs with no camera (``--cameras node``).

Threads vs the GIL: pylibfranka holds the GIL while it blocks (readOnce waits up to 1 ms per tick),
so the Franka Hand runs in its own process (`gripper_isolation`), and the Net F/T is read in the
control thread by draining its socket (`netft_background = false`) so F_ext is fresh every tick.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from impact_hal.backends.fci.arm import (
    DEFAULT_COLLISION_LOWER_FORCE,
    DEFAULT_COLLISION_LOWER_TORQUE,
    DEFAULT_COLLISION_UPPER_FORCE,
    DEFAULT_COLLISION_UPPER_TORQUE,
    FrankaArm,
)
from impact_hal.backends.fci.cameras import StreamingCamera, build_cameras
from impact_hal.backends.fci.frames import KinematicsSource, ToolKinematics, parse_transform
from impact_hal.backends.fci.franka_hand import FRANKA_HAND_SPEC, FrankaHandGripper
from impact_hal.backends.fci.netft import RDT_PORT, NetFTSensor
from impact_hal.backends.fci.robotiq import ROBOTIQ_2F85_SPEC, Robotiq2F85Gripper
from impact_hal.backends.fci.wrench import FrankaExternalWrench
from impact_hal.errors import ConfigError
from impact_hal.interfaces import ForceTorqueSensor, Gripper, Robot
from impact_hal.types import CameraFrame, CameraSpec, GripperSpec

__all__ = ["FT_SENSORS", "GRIPPERS", "FrankaRobot", "GripperChoice", "PartOptions"]

IDENTITY_POSE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class PartOptions:
    """The [backend] keys the gripper and F/T factories read."""

    ip: str
    driver: str | ModuleType
    gripper_homing: bool
    gripper_isolation: str
    gripper_port: str
    gripper_slave_id: int
    gripper_baudrate: int
    netft_ip: str
    netft_port: int
    netft_counts_per_force: float
    netft_counts_per_torque: float
    netft_sensor_pose: Any
    netft_tool_mass: float
    netft_tool_com: Sequence[float]
    netft_stale_after: float
    netft_background: bool


@dataclass(frozen=True)
class GripperChoice:
    """A gripper option: its spec (known before connecting) and how to build it."""

    spec: GripperSpec | None
    build: Callable[[FrankaArm, PartOptions], Gripper | None]


GRIPPERS: dict[str, GripperChoice] = {
    "franka_hand": GripperChoice(
        FRANKA_HAND_SPEC,
        lambda arm, o: FrankaHandGripper(
            o.ip, driver=o.driver, isolation=o.gripper_isolation, homing=o.gripper_homing, clock=arm.clock
        ),
    ),
    "robotiq": GripperChoice(
        ROBOTIQ_2F85_SPEC,
        lambda arm, o: Robotiq2F85Gripper(
            o.gripper_port, slave_id=o.gripper_slave_id, baudrate=o.gripper_baudrate, clock=arm.clock
        ),
    ),
    "none": GripperChoice(None, lambda arm, o: None),
}

FT_SENSORS: dict[str, Callable[[FrankaArm, PartOptions], ForceTorqueSensor]] = {
    "franka": lambda arm, o: FrankaExternalWrench(arm),
    "netft": lambda arm, o: NetFTSensor(
        o.netft_ip,
        port=o.netft_port,
        counts_per_force=o.netft_counts_per_force,
        counts_per_torque=o.netft_counts_per_torque,
        sensor_pose=o.netft_sensor_pose,
        tool_mass=o.netft_tool_mass,
        tool_com=o.netft_tool_com,
        kinematics=arm.tool_kinematics,
        clock=arm.clock,
        stale_after=o.netft_stale_after,
        background=o.netft_background,
    ),
}


def _choice(name: str, value: str, table: Mapping[str, Any]) -> None:
    if value not in table:
        raise ConfigError(f"{name} must be one of {sorted(table)}, got {value!r}")


class FrankaRobot(Robot):
    """The Imp-ACT rig on FCI. Construction checks the config and opens nothing; `connect` opens all."""

    backend = "fci"

    def __init__(
        self,
        ip: str = "172.16.0.2",
        *,
        driver: str = "pylibfranka",
        realtime_config: str = "enforce",
        collision_lower_torque: Sequence[float] = DEFAULT_COLLISION_LOWER_TORQUE,
        collision_upper_torque: Sequence[float] = DEFAULT_COLLISION_UPPER_TORQUE,
        collision_lower_force: Sequence[float] = DEFAULT_COLLISION_LOWER_FORCE,
        collision_upper_force: Sequence[float] = DEFAULT_COLLISION_UPPER_FORCE,
        ee_to_tcp: Any = IDENTITY_POSE,
        load_mass: float = 0.0,
        load_com: Sequence[float] = (0.0, 0.0, 0.0),
        load_inertia: Sequence[float] = (0.0,) * 9,
        success_rate_warn: float = 0.95,
        success_rate_stop: float = 0.9,
        torque_lowpass_cutoff: float = 0.0,
        rt_priority: int = 0,
        f_t_ee: Any = None,
        gripper: str = "franka_hand",
        gripper_homing: bool = False,
        gripper_isolation: str = "process",
        gripper_port: str = "/dev/ttyUSB0",
        gripper_slave_id: int = 9,
        gripper_baudrate: int = 115200,
        ft: str = "franka",
        netft_ip: str = "192.168.1.1",
        netft_port: int = RDT_PORT,
        netft_counts_per_force: float = 1_000_000.0,
        netft_counts_per_torque: float = 1_000_000.0,
        netft_sensor_pose: Any = IDENTITY_POSE,
        netft_tool_mass: float = 0.0,
        netft_tool_com: Sequence[float] = (0.0, 0.0, 0.0),
        netft_stale_after: float = 0.05,
        netft_background: bool = False,
        camera_devices: Mapping[str, Mapping[str, Any]] | None = None,
        cameras: tuple[CameraSpec, ...] = (),
    ) -> None:
        _choice("gripper", gripper, GRIPPERS)
        _choice("ft", ft, FT_SENSORS)
        options = PartOptions(
            ip=ip,
            driver=driver,
            gripper_homing=gripper_homing,
            gripper_isolation=gripper_isolation,
            gripper_port=gripper_port,
            gripper_slave_id=gripper_slave_id,
            gripper_baudrate=gripper_baudrate,
            netft_ip=netft_ip,
            netft_port=netft_port,
            netft_counts_per_force=netft_counts_per_force,
            netft_counts_per_torque=netft_counts_per_torque,
            netft_sensor_pose=netft_sensor_pose,
            netft_tool_mass=netft_tool_mass,
            netft_tool_com=netft_tool_com,
            netft_stale_after=netft_stale_after,
            netft_background=netft_background,
        )
        choice = GRIPPERS[gripper]
        arm = FrankaArm(
            ip,
            driver=driver,
            realtime_config=realtime_config,
            collision_lower_torque=collision_lower_torque,
            collision_upper_torque=collision_upper_torque,
            collision_lower_force=collision_lower_force,
            collision_upper_force=collision_upper_force,
            ee_to_tcp=ee_to_tcp,
            load_mass=load_mass,
            load_com=load_com,
            load_inertia=load_inertia,
            success_rate_warn=success_rate_warn,
            success_rate_stop=success_rate_stop,
            torque_lowpass_cutoff=torque_lowpass_cutoff,
            rt_priority=rt_priority,
            f_t_ee=f_t_ee,
            cameras=tuple(cameras),
            gripper_spec=choice.spec,
        )
        grip = choice.build(arm, options)
        try:
            sensor = FT_SENSORS[ft](arm, options)
        except ValueError as exc:
            raise ConfigError(f"ft = {ft!r}: {exc}") from None
        super().__init__(arm, sensor, grip, self._cameras_from(cameras, camera_devices or {}, arm))
        self.arm: FrankaArm = arm
        self.gripper_name = gripper
        self.ft_name = ft

    @staticmethod
    def _cameras_from(
        specs: Sequence[CameraSpec], devices: Mapping[str, Mapping[str, Any]], arm: FrankaArm
    ) -> dict[str, StreamingCamera]:
        where = f"the real robot (Franka at {arm.ip})"
        return build_cameras(specs, devices, kinematics=arm.tool_kinematics, clock=arm.clock, where=where)

    @classmethod
    def cameras_without_arm(
        cls,
        options: Mapping[str, Any],
        specs: Sequence[CameraSpec],
        *,
        tcp: Callable[[], tuple[np.ndarray, float] | None],
        names: Sequence[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[CameraFrame], None] | None = None,
    ) -> dict[str, StreamingCamera]:
        """The cameras of the ``[backend]`` table `options` (`names` of ``[cameras]``, default all),
        built as `FrankaRobot` builds them but without the arm (not connected): for a camera node.

        `tcp` returns the TCP pose (4x4, base frame) and its robot-time stamp to place a
        flange-mounted camera with at capture, or None while there is none (the frame then carries
        the camera's pose in the flange frame). The flange is ``TCP * (F_T_EE * ee_to_tcp)^-1`` with
        `f_t_ee` and `ee_to_tcp` from `options`: a flange camera needs `f_t_ee`, the F_T_EE the
        controller checks the robot against at connect, since only the robot knows it otherwise.
        """
        where = "the real robot (camera node)"
        devices = options.get("camera_devices") or {}
        try:
            ee_to_tcp = parse_transform(options.get("ee_to_tcp", IDENTITY_POSE), "ee_to_tcp")
            raw = options.get("f_t_ee")
            f_t_ee = None if raw is None else parse_transform(raw, "f_t_ee")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        flange = sorted(
            n
            for n, table in devices.items()
            if (names is None or n in names) and isinstance(table, Mapping) and table.get("mount") == "flange"
        )
        if flange and f_t_ee is None:
            raise ConfigError(
                f"camera(s) {flange} are flange-mounted: a camera node places them from the TCP pose of the state, "
                "and needs f_t_ee in [backend] (the F_T_EE Desk reports; the controller refuses a robot that "
                "reports another) to find the flange from it"
            )

        def kinematics() -> ToolKinematics | None:
            got = tcp()
            if got is None or f_t_ee is None:
                return None
            return ToolKinematics.from_tcp(got[0], f_t_ee, ee_to_tcp, got[1])

        source: KinematicsSource = kinematics
        return build_cameras(
            specs, devices, kinematics=source, clock=clock, names=names, on_frame=on_frame, where=where
        )

    def recover(self) -> None:
        """Clear a reflex on the arm (``automatic_error_recovery``); see `FrankaArm.recover`."""
        self._require_connected("recover")
        self.arm.recover()

    def _now(self) -> float:
        return self.arm.robot_time()
