"""Messages of the mobile-base controller protocol (see docs/protocols.md).

Host -> base requests have TYPE < 0x80; the base answers each with one reply of TYPE >= 0x80
(or `Nack`) carrying the request's SEQ. Velocities are float32 SI units; the fault word is a bit set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from drivers.protocol.messages import Message, Nack, make_table

# Fault flag bits of the base's fault word.
FAULT_WATCHDOG = 1 << 0
FAULT_ESTOP = 1 << 1
FAULT_MOTOR = 1 << 2
FAULT_OVERCURRENT = 1 << 3
FAULT_LOW_BATTERY = 1 << 4
FAULT_COMM = 1 << 5
FAULT_NAMES = {
    FAULT_WATCHDOG: "watchdog",
    FAULT_ESTOP: "estop",
    FAULT_MOTOR: "motor",
    FAULT_OVERCURRENT: "overcurrent",
    FAULT_LOW_BATTERY: "low_battery",
    FAULT_COMM: "comm",
}
#: Faults that stop the base until cleared (the watchdog clears itself on the next command).
LATCHING_FAULTS = FAULT_ESTOP | FAULT_MOTOR | FAULT_OVERCURRENT


def fault_names(faults: int) -> tuple[str, ...]:
    return tuple(name for bit, name in FAULT_NAMES.items() if faults & bit)


@dataclass(frozen=True)
class SetVelocity(Message):
    TYPE: ClassVar[int] = 0x01
    FORMAT: ClassVar[str] = "ff"
    v_mps: float
    omega_rad_s: float


@dataclass(frozen=True)
class Stop(Message):
    TYPE: ClassVar[int] = 0x02


@dataclass(frozen=True)
class GetOdometry(Message):
    TYPE: ClassVar[int] = 0x03


@dataclass(frozen=True)
class Heartbeat(Message):
    TYPE: ClassVar[int] = 0x04


@dataclass(frozen=True)
class ClearFaults(Message):
    TYPE: ClassVar[int] = 0x05


@dataclass(frozen=True)
class VelocityAck(Message):
    """Reply to SetVelocity and Stop: the target twist the base actually applies."""

    TYPE: ClassVar[int] = 0x81
    FORMAT: ClassVar[str] = "ffH"
    v_mps: float
    omega_rad_s: float
    faults: int


@dataclass(frozen=True)
class OdometryReport(Message):
    TYPE: ClassVar[int] = 0x83
    FORMAT: ClassVar[str] = "fffffIH"
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_rad_s: float
    stamp_ms: int
    faults: int


@dataclass(frozen=True)
class HeartbeatAck(Message):
    TYPE: ClassVar[int] = 0x84
    FORMAT: ClassVar[str] = "HIH"
    faults: int
    uptime_ms: int
    watchdog_ms: int


@dataclass(frozen=True)
class ClearFaultsAck(Message):
    TYPE: ClassVar[int] = 0x85
    FORMAT: ClassVar[str] = "H"
    faults: int


BASE_MESSAGES = make_table(
    SetVelocity,
    Stop,
    GetOdometry,
    Heartbeat,
    ClearFaults,
    VelocityAck,
    OdometryReport,
    HeartbeatAck,
    ClearFaultsAck,
    Nack,
)
