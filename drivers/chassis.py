"""The mobile base over its serial motor controller (protocol: docs/protocols.md).

Velocity commands are one-shot: the controller's watchdog stops the base when commands stop
arriving, so the caller (the docking servo) must keep sending at a rate above
1 / watchdog_timeout_s. The driver deliberately never repeats motion commands on its own,
or a hung caller would keep the base moving.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TypeVar

from drivers.errors import DeviceFault, DriverConfigError, NotConnected
from drivers.interfaces import (
    BaseDriver,
    BaseLimits,
    BaseStatus,
    Odometry,
    StopCounter,
    VelocityCommand,
    clamp_symmetric,
)
from drivers.protocol import base_protocol as bp
from drivers.protocol.link import SerialLink
from drivers.protocol.messages import Message
from rebar_common.errors import DriverError

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class SerialBaseConfig:
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    limits: BaseLimits = field(default_factory=BaseLimits)
    #: Wait for one reply; a request makes 1 + retries attempts.
    reply_timeout_s: float = 0.05
    retries: int = 2
    #: Bound on any single blocking call that is not a request (opening, writing).
    timeout_s: float = 1.0


class SerialBase(BaseDriver):
    def __init__(self, config: SerialBaseConfig) -> None:
        if config.retries < 0 or not config.reply_timeout_s > 0:
            raise DriverConfigError("SerialBaseConfig: retries >= 0 and reply_timeout_s > 0")
        self.config = config
        self.link = SerialLink(config.port, config.baudrate, bp.BASE_MESSAGES, "base")
        self._watchdog_timeout_s = 0.0
        self._connected = False
        self._stops = StopCounter()

    @property
    def limits(self) -> BaseLimits:
        return self.config.limits

    @property
    def watchdog_timeout_s(self) -> float:
        return self._watchdog_timeout_s

    def connect(self) -> None:
        self.link.open(write_timeout_s=self.config.timeout_s)
        try:
            hb = self._request(bp.Heartbeat(), bp.HeartbeatAck)
        except DriverError:
            self.link.close()
            raise
        self._watchdog_timeout_s = hb.watchdog_ms / 1000.0
        self._connected = True
        if hb.faults:
            log.warning("base connected with faults: %s", ", ".join(bp.fault_names(hb.faults)))

    def close(self) -> None:
        if self._connected and self.link.is_open:
            self.stop()
        self._connected = False
        self.link.close()

    @property
    def is_connected(self) -> bool:
        return self._connected and self.link.is_open

    def _request(self, message: Message, reply_type: type[M], timeout_s: float | None = None) -> M:
        return self.link.request(
            message,
            reply_type,
            timeout_s=self.config.reply_timeout_s if timeout_s is None else timeout_s,
            retries=self.config.retries,
        )

    def _check(self) -> None:
        if not self._connected:
            raise NotConnected("base: not connected (call connect() first)")

    @property
    def stop_generation(self) -> int:
        return self._stops.value

    def command_velocity(
        self, v_mps: float, omega_rad_s: float, *, stop_generation: int | None = None
    ) -> VelocityCommand:
        generation = self._stops.resolve(stop_generation)
        self._check()
        lim = self.config.limits
        v, cv = clamp_symmetric("v_mps", v_mps, lim.v_max_mps, lim.strict, log)
        w, cw = clamp_symmetric("omega_rad_s", omega_rad_s, lim.omega_max_rad_s, lim.strict, log)
        if self._stops.stopped_since(generation):
            log.warning("base: velocity command after a stop sent as zero")
            v, w, cv, cw = 0.0, 0.0, True, True
        ack = self._request(bp.SetVelocity(v, w), bp.VelocityAck)
        if (v != 0.0 or w != 0.0) and self._stops.stopped_since(generation):
            # A stop landed while this command was on the wire and may have reached the
            # controller first: stop again so the base does not drive on until the watchdog.
            ack = self._request(bp.Stop(), bp.VelocityAck)
        if ack.faults & bp.LATCHING_FAULTS:
            raise DeviceFault(
                f"base refused motion: faults {', '.join(bp.fault_names(ack.faults))} "
                "(clear_faults() once the cause is gone)"
            )
        return VelocityCommand(
            v_mps=ack.v_mps,
            omega_rad_s=ack.omega_rad_s,
            requested_v_mps=float(v_mps),
            requested_omega_rad_s=float(omega_rad_s),
            clamped=cv or cw or abs(ack.v_mps - v) > 1e-4 or abs(ack.omega_rad_s - w) > 1e-4,
            stamp_s=time.monotonic(),
        )

    def odometry(self, timeout_s: float | None = None) -> Odometry:
        self._check()
        rep = self._request(bp.GetOdometry(), bp.OdometryReport, timeout_s)
        return Odometry(
            x_m=rep.x_m,
            y_m=rep.y_m,
            yaw_rad=rep.yaw_rad,
            v_mps=rep.v_mps,
            omega_rad_s=rep.omega_rad_s,
            # Host time on arrival, like every other stamp the host sees; the controller's
            # own clock (rep.stamp_ms) runs from its power-up.
            stamp_s=time.monotonic(),
        )

    def stop(self) -> bool:
        self._stops.bump()
        if not self.link.is_open:
            log.error("base stop: link is down; the controller's watchdog stops the base")
            return False
        try:
            self._request(bp.Stop(), bp.VelocityAck)
            return True
        except (DriverError, NotConnected) as err:
            log.error("base stop not confirmed (%s); the controller's watchdog stops the base", err)
            return False

    def status(self, timeout_s: float | None = None) -> BaseStatus:
        self._check()
        hb = self._request(bp.Heartbeat(), bp.HeartbeatAck, timeout_s)
        odo = self._request(bp.GetOdometry(), bp.OdometryReport, timeout_s)
        return BaseStatus(
            connected=True,
            watchdog_tripped=bool(hb.faults & bp.FAULT_WATCHDOG),
            estop=bool(hb.faults & bp.FAULT_ESTOP),
            faults=bp.fault_names(hb.faults),
            v_mps=odo.v_mps,
            omega_rad_s=odo.omega_rad_s,
        )

    def clear_faults(self) -> None:
        self._check()
        ack = self._request(bp.ClearFaults(), bp.ClearFaultsAck)
        if ack.faults & bp.LATCHING_FAULTS:
            raise DeviceFault(f"base faults persist: {', '.join(bp.fault_names(ack.faults))}")
