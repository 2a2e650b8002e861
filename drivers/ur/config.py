"""`URArmConfig`: everything the UR driver needs (the `params` of `[arm]` in the cell config)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.errors import DriverConfigError
from drivers.interfaces import ArmLimits
from drivers.ur.constants import UR_DASHBOARD_PORT, UR_RTDE_PORT


@dataclass(frozen=True)
class URArmConfig:
    """Everything the UR driver needs; defaults suit a UR10e on a direct cable."""

    host: str = "127.0.0.1"
    #: Only the connect pre-check uses the port numbers: ur_rtde 1.6.5 has them built in.
    rtde_port: int = UR_RTDE_PORT
    dashboard_port: int = UR_DASHBOARD_PORT
    #: Bound on the pre-check (both ports must answer within it).
    connect_timeout_s: float = 2.0
    limits: ArmLimits = field(default_factory=ArmLimits)
    #: Multiplies moveJ speed and acceleration (1.0: as configured below).
    speed_scaling: float = 1.0
    movej_speed_rad_s: float = 1.05
    movej_accel_rad_s2: float = 1.4
    servo_lookahead_time_s: float = 0.1
    servo_gain: float = 300.0
    #: The e-Series control cycle; servoJ is paced by it.
    controller_period_s: float = 0.002
    #: Deceleration of the leading joint when stopping (stop(), end of a stream).
    stop_accel_rad_s2: float = 4.0
    #: After the last sample, the arm must be within this of it and at rest...
    settle_tolerance_rad: float = 1e-4
    settle_speed_tolerance_rad_s: float = 1e-3
    #: ...within this long, or `execute` raises DeviceTimeout.
    settle_timeout_s: float = 1.0
    #: Controller data older than this means the controller stopped answering.
    stale_timeout_s: float = 0.2
    #: Wall-clock margin on top of a trajectory's duration before `execute` gives up.
    timeout_margin_s: float = 2.0
    #: Default bound of the non-streaming calls (joint_state, stop).
    timeout_s: float = 1.0
    #: Connect attempts and the backoff between them (doubling each attempt).
    reconnect_attempts: int = 3
    reconnect_backoff_s: float = 0.5
    #: A real controller refuses to unlock a protective stop for 5 s after it happened.
    clear_fault_timeout_s: float = 8.0
    #: Bound on the control script starting again after a recovery.
    program_start_timeout_s: float = 3.0
    #: How long to wait for ur_rtde's own reconnect attempts to end after a lost link.
    bury_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if self.rtde_port != UR_RTDE_PORT or self.dashboard_port != UR_DASHBOARD_PORT:
            raise DriverConfigError(
                f"URArmConfig: rtde_port={self.rtde_port}, dashboard_port="
                f"{self.dashboard_port}: ur_rtde 1.6.5 only connects to {UR_RTDE_PORT} and "
                f"{UR_DASHBOARD_PORT}; run an emulator on its own loopback address instead"
            )
        for name in (
            "connect_timeout_s",
            "controller_period_s",
            "stale_timeout_s",
            "settle_timeout_s",
            "timeout_s",
            "stop_accel_rad_s2",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise DriverConfigError(f"URArmConfig.{name}={value!r}: expected a number > 0")
        if not 0.0 < self.speed_scaling <= 1.0:
            raise DriverConfigError(
                f"URArmConfig.speed_scaling={self.speed_scaling!r}: expected 0 < s <= 1"
            )
        if not 0.03 <= self.servo_lookahead_time_s <= 0.2:
            raise DriverConfigError(
                f"URArmConfig.servo_lookahead_time_s={self.servo_lookahead_time_s!r}: "
                "UR accepts [0.03, 0.2] s"
            )
        if not 100.0 <= self.servo_gain <= 2000.0:
            raise DriverConfigError(
                f"URArmConfig.servo_gain={self.servo_gain!r}: UR accepts [100, 2000]"
            )
        if self.reconnect_attempts < 1:
            raise DriverConfigError("URArmConfig.reconnect_attempts must be >= 1")
