"""Sampled joint trajectories: what the planner produces and an arm driver streams."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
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
            raise MotionError(
                f"trajectory q_rad has shape {q.shape}: expected (n_samples>0, n_joints)"
            )
        if qd.shape != q.shape:
            raise MotionError(
                f"trajectory qd_rad_s has shape {qd.shape}: expected {q.shape} like q_rad"
            )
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

    @property
    def q_start_rad(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.q_rad[0], dtype=np.float64)

    @property
    def q_end_rad(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.q_rad[-1], dtype=np.float64)

    def qdd_rad_s2(self) -> npt.NDArray[np.float64]:
        """Accelerations by finite differences of the sampled velocities (zero at the end)."""
        out = np.zeros_like(self.qd_rad_s)
        if self.n_samples > 1:
            out[:-1] = np.diff(self.qd_rad_s, axis=0) / self.period_s
        return out

    def reversed(self, label: str | None = None) -> JointTrajectory:
        """The same path run backwards in time (velocities change sign)."""
        return JointTrajectory(
            self.q_rad[::-1].copy(),
            -self.qd_rad_s[::-1],
            self.period_s,
            self.joint_names,
            self.label if label is None else label,
        )

    @staticmethod
    def concatenate(parts: Sequence[JointTrajectory], label: str = "") -> JointTrajectory:
        """Chain trajectories that meet end to start (the shared sample is kept once)."""
        if not parts:
            raise MotionError("concatenate: no trajectories given")
        period = parts[0].period_s
        names = parts[0].joint_names
        qs = [parts[0].q_rad]
        qds = [parts[0].qd_rad_s]
        for prev, nxt in itertools.pairwise(parts):
            if nxt.period_s != period or nxt.n_joints != prev.n_joints:
                raise MotionError(f"concatenate: {nxt.label!r} has another period or joint count")
            gap = float(np.abs(nxt.q_rad[0] - prev.q_rad[-1]).max())
            if gap > 1e-6:
                raise MotionError(
                    f"concatenate: {nxt.label!r} starts {gap:.2e} rad from the end of {prev.label!r}"
                )
            qs.append(nxt.q_rad[1:])
            qds.append(nxt.qd_rad_s[1:])
        return JointTrajectory(np.concatenate(qs), np.concatenate(qds), period, names, label)
