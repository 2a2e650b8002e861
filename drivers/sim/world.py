"""The one simulated world every twin shares: scene, true base pose, arm state, clock.

Twins write the ground truth here (SimBase the true `world_T_base`, SimArm the joint
state) and read it back (SimCamera renders from the true pose of its mount). Twins that
integrate lazily register a stepper, and `sync()` brings them all to the clock's now before
anyone samples the world, so a camera never renders from a pose that is behind the clock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.errors import DriverConfigError
from drivers.sim.clock import SimClock

FloatArray = npt.NDArray[np.float64]
#: Arm forward kinematics: joint positions (n_joints,) -> base_T_flange (4x4).
FlangePoseFn = Callable[[FloatArray], FloatArray]

UR_HOME_Q_RAD = (0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)


@dataclass(frozen=True)
class ArmState:
    q_rad: FloatArray
    qd_rad_s: FloatArray
    stamp_s: float


class SimWorld:
    def __init__(
        self,
        clock: SimClock | None = None,
        rng: np.random.Generator | None = None,
        scene: Any = None,
        world_T_base: FloatArray | None = None,
        q0_rad: tuple[float, ...] = UR_HOME_Q_RAD,
        base_T_flange_fn: FlangePoseFn | None = None,
    ) -> None:
        self.clock = clock if clock is not None else SimClock(time_scale=0.0)
        # A fixed seed by default keeps every dry run reproducible; pass rng to vary it.
        self.rng = rng if rng is not None else np.random.default_rng(0)
        #: The simulated scene (a `drivers.sim.scene.SimScene` when the renderer is wired).
        self.scene = scene
        self.base_T_flange_fn = base_T_flange_fn
        self._lock = threading.RLock()
        self._world_T_base = _checked_pose(
            "world_T_base", np.eye(4) if world_T_base is None else world_T_base
        )
        q0 = np.asarray(q0_rad, dtype=np.float64)
        self._arm = ArmState(q0.copy(), np.zeros_like(q0), self.clock.now_s())
        self._steppers: list[Callable[[float], None]] = []

    def spawn_rng(self) -> np.random.Generator:
        """An independent generator for one twin, derived from the world's."""
        with self._lock:
            return self.rng.spawn(1)[0]

    # -- base ----------------------------------------------------------------------------

    @property
    def world_T_base(self) -> FloatArray:
        with self._lock:
            return self._world_T_base.copy()

    def set_world_T_base(self, world_T_base: FloatArray) -> None:
        pose = _checked_pose("world_T_base", world_T_base)
        with self._lock:
            self._world_T_base = pose

    # -- arm -----------------------------------------------------------------------------

    @property
    def arm_state(self) -> ArmState:
        with self._lock:
            return ArmState(self._arm.q_rad.copy(), self._arm.qd_rad_s.copy(), self._arm.stamp_s)

    def set_arm_state(self, q_rad: FloatArray, qd_rad_s: FloatArray, stamp_s: float) -> None:
        with self._lock:
            self._arm = ArmState(
                np.array(q_rad, dtype=np.float64), np.array(qd_rad_s, dtype=np.float64), stamp_s
            )

    def base_T_flange(self) -> FloatArray:
        if self.base_T_flange_fn is None:
            raise DriverConfigError(
                "the sim world has no arm forward kinematics (base_T_flange_fn): an "
                "arm-mounted camera needs one"
            )
        return _checked_pose("base_T_flange", self.base_T_flange_fn(self.arm_state.q_rad))

    def world_T_flange(self) -> FloatArray:
        return self.world_T_base @ self.base_T_flange()

    # -- time ----------------------------------------------------------------------------

    def add_stepper(self, stepper: Callable[[float], None]) -> None:
        with self._lock:
            self._steppers.append(stepper)

    def remove_stepper(self, stepper: Callable[[float], None]) -> None:
        with self._lock:
            if stepper in self._steppers:
                self._steppers.remove(stepper)

    def sync(self) -> float:
        """Advance every lazily integrated twin to now; returns now (sim seconds)."""
        now_s = self.clock.now_s()
        with self._lock:
            steppers = list(self._steppers)
        for stepper in steppers:
            stepper(now_s)
        return now_s


def _checked_pose(name: str, pose: npt.ArrayLike) -> FloatArray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise DriverConfigError(f"{name}: expected a finite 4x4 pose, got shape {T.shape}")
    return T.copy()
