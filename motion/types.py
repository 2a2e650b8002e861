"""Sampled joint trajectories: what the planner produces and an arm driver streams."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rebar_common.errors import MotionError


@dataclass(frozen=True)
class JointTrajectory:
    """Joint positions and velocities sampled at a fixed controller period.

    q_rad and qd_rad_s have shape (n_samples, n_joints); sample k is at time k * period_s
    from the start of the trajectory.
    """

    q_rad: npt.NDArray[np.float64]
    qd_rad_s: npt.NDArray[np.float64]
    period_s: float
    joint_names: tuple[str, ...] = ()
    label: str = ""

    def __post_init__(self) -> None:
        q = np.asarray(self.q_rad, dtype=np.float64)
        qd = np.asarray(self.qd_rad_s, dtype=np.float64)
        if q.ndim != 2 or q.shape[0] == 0:
            raise MotionError(f"trajectory q_rad has shape {q.shape}: expected (n_samples>0, n_joints)")
        if qd.shape != q.shape:
            raise MotionError(f"trajectory qd_rad_s has shape {qd.shape}: expected {q.shape} like q_rad")
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            raise MotionError("trajectory holds NaN or infinite samples")
        if not (self.period_s > 0.0 and np.isfinite(self.period_s)):
            raise MotionError(f"trajectory period_s={self.period_s}: expected a positive number")
        if self.joint_names and len(self.joint_names) != q.shape[1]:
            raise MotionError(
                f"trajectory has {q.shape[1]} joints but {len(self.joint_names)} joint names"
            )
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "qd_rad_s", qd)

    @property
    def n_samples(self) -> int:
        return int(self.q_rad.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.q_rad.shape[1])

    @property
    def duration_s(self) -> float:
        return (self.n_samples - 1) * self.period_s

    def times_s(self) -> npt.NDArray[np.float64]:
        return np.arange(self.n_samples, dtype=np.float64) * self.period_s
