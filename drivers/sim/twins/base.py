"""The mobile-base twin: drives the true base pose in the world; its odometry drifts."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from drivers.errors import DeviceFault
from drivers.interfaces import (
    BaseDriver,
    BaseLimits,
    BaseStatus,
    Odometry,
    StopCounter,
    VelocityCommand,
    clamp_symmetric,
)
from drivers.sim.twins.base_model import UnicycleModel, UnicycleNoise
from drivers.sim.twins.lifecycle import SimLink
from drivers.sim.world import SimWorld
from rebar_common.se3 import planar_from_T, planar_T

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimBaseConfig:
    limits: BaseLimits = field(default_factory=BaseLimits)
    watchdog_timeout_s: float = 0.5
    noise: UnicycleNoise = field(default_factory=UnicycleNoise)
    timeout_s: float = 1.0


class SimBase(SimLink, BaseDriver):
    """Holds the true base pose in the world; odometry drifts away from it."""

    link_name = "sim base"

    def __init__(
        self, config: SimBaseConfig, world: SimWorld, rng: np.random.Generator | None = None
    ) -> None:
        self.config = config
        self.world = world
        self._stops = StopCounter()
        x, y, yaw = planar_from_T(world.world_T_base)
        self._z_m = float(world.world_T_base[2, 3])
        self.model = UnicycleModel(
            config.limits,
            config.watchdog_timeout_s,
            world.clock.now_s(),
            pose=(x, y, yaw),
            noise=config.noise,
            rng=rng if rng is not None else world.spawn_rng(),
        )
        self._estop = False
        world.add_stepper(self._step)

    def _step(self, now_s: float) -> None:
        with self.model.lock:
            self.model.advance_to(now_s)
            T = planar_T(self.model.x_m, self.model.y_m, self.model.yaw_rad)
        # Keep the base's height above the world floor; the twin only moves in the plane.
        T[2, 3] = self._z_m
        self.world.set_world_T_base(T)

    def inject_estop(self) -> None:
        self._estop = True
        self.model.stop(self.world.clock.now_s())

    def inject_odometry_reset(self) -> None:
        """A base-controller reboot (or a restarted driver): the command in flight is
        dropped and the odometry starts again at (0, 0, 0) where the base stands; the base
        itself stays where it is. The cell never sees the reboot except through the jump."""
        with self._stops.lock:
            self.model.reset_odometry(self.world.sync())
        log.warning("sim base: odometry reset (controller reboot)")

    @property
    def limits(self) -> BaseLimits:
        return self.config.limits

    @property
    def watchdog_timeout_s(self) -> float:
        return self.config.watchdog_timeout_s

    # A pulled cable (`inject_disconnect`) leaves the base to stop on its own through its
    # watchdog, as the real one does.

    def close(self) -> None:
        if self.is_connected:
            self.stop()
        super().close()

    @property
    def stop_generation(self) -> int:
        return self._stops.value

    def command_velocity(
        self, v_mps: float, omega_rad_s: float, *, stop_generation: int | None = None
    ) -> VelocityCommand:
        generation = self._stops.resolve(stop_generation)
        self._check_link()
        lim = self.config.limits
        v, cv = clamp_symmetric("v_mps", v_mps, lim.v_max_mps, lim.strict, log)
        w, cw = clamp_symmetric("omega_rad_s", omega_rad_s, lim.omega_max_rad_s, lim.strict, log)
        if self._estop:
            raise DeviceFault("sim base: e-stop engaged: clear_faults() first")
        with self._stops.lock:  # check and command as one step: a stop cannot slip between
            now_s = self.world.sync()
            if self._stops.stopped_since(generation):
                log.warning("sim base: velocity command after a stop sent as zero")
                v, w, cv, cw = 0.0, 0.0, True, True
            self.model.command(v, w, now_s)
        self._step(now_s)
        return VelocityCommand(v, w, float(v_mps), float(omega_rad_s), cv or cw, now_s)

    def odometry(self, timeout_s: float | None = None) -> Odometry:
        self._check_link()
        now_s = self.world.sync()
        m = self.model
        with m.lock:
            return Odometry(
                m.odom_x_m, m.odom_y_m, m.odom_yaw_rad, m.odom_v_mps, m.odom_omega_rad_s, now_s
            )

    def stop(self) -> bool:
        with self._stops.lock:
            self._stops.bump()
            now_s = self.world.sync()
            self.model.stop(now_s)
        return self.is_connected

    def status(self, timeout_s: float | None = None) -> BaseStatus:
        self._check_link()
        self.world.sync()
        m = self.model
        faults = (("watchdog",) if m.watchdog_tripped else ()) + (("estop",) if self._estop else ())
        return BaseStatus(
            connected=True,
            watchdog_tripped=m.watchdog_tripped,
            estop=self._estop,
            faults=faults,
            v_mps=m.v_mps,
            omega_rad_s=m.omega_rad_s,
        )

    def clear_faults(self) -> None:
        self._check_link()
        self._estop = False
        with self.model.lock:
            self.model.watchdog_tripped = False
