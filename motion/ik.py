"""Inverse kinematics on the `tcp` frame: damped least squares (Pinocchio) from several seeds.

Seeds, in order: the current configuration, then the analytic solutions of ur-analytic-ik when
the robot is a generated UR model (the package is optional), then random configurations from a
passed `numpy.random.Generator` when nothing has converged yet. Every converged candidate
inside the joint limits and away from singularities competes; the one closest to the current
configuration (in time at the velocity limits) wins.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg import lapack

from motion.errors import PoseError, UnreachableError
from motion.model import RobotModel
from rebar_common.se3 import Mat4, check_pose, inv, rotation_angle_rad

Vec = npt.NDArray[np.float64]
SeedKind = Literal["current", "analytic", "random", "none"]
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class IKOptions:
    """Solver settings. Tolerances are far below the 1e-6 round-trip target because DLS
    converges quadratically near the answer, so the last digits cost one iteration."""

    position_tol_m: float = 1e-10
    rotation_tol_rad: float = 1e-10
    max_iterations: int = 60
    damping: float = 1e-8
    max_step_rad: float = 0.4
    n_random_seeds: int = 12
    min_manipulability: float = 1e-3
    # With the analytic solutions as a fallback the DLS from the current configuration only
    # needs to catch the nearby answer, so it gets a short budget.
    current_seed_iterations_with_analytic: int = 20
    use_analytic: bool = True


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK query. `q_rad` is the best candidate even when not converged."""

    q_rad: Vec
    converged: bool
    position_residual_m: float
    rotation_residual_rad: float
    iterations: int
    manipulability: float = 0.0
    seed: SeedKind = "none"
    reason: str = ""


def _load_analytic(ur_type: str | None) -> ModuleType | None:
    if ur_type is None:
        return None
    try:
        module = importlib.import_module("ur_analytic_ik")
    except ImportError:
        return None
    sub = getattr(module, ur_type, None)
    return sub if isinstance(sub, ModuleType) else None


class IKSolver:
    """DLS IK for one robot; holds the robot's Pinocchio data, so one solver per thread."""

    def __init__(self, robot: RobotModel, options: IKOptions | None = None) -> None:
        self.robot = robot
        self.options = options or IKOptions()
        self._model = robot.model
        self._data = robot.model.createData()
        self._fid = robot.tcp_frame_id
        self._lo = robot.limits.lower_rad
        self._hi = robot.limits.upper_rad
        self._w = 1.0 / robot.limits.velocity_rad_s
        self._analytic = _load_analytic(robot.ur_type) if self.options.use_analytic else None
        self._arm_T_base = inv(robot.base_T_arm)
        self._tcp_T_flange = inv(robot.flange_T_tcp)

    @property
    def has_analytic(self) -> bool:
        return self._analytic is not None

    # -- single DLS run ------------------------------------------------------------------

    def refine(
        self,
        base_T_tcp: Mat4,
        q_seed: Vec,
        max_iterations: int | None = None,
        tol: float | None = None,
    ) -> tuple[Vec, bool, float, float, int]:
        """DLS from `q_seed` toward `base_T_tcp` (both unchecked: callers validate).

        `tol` (m and rad) overrides the options' tolerances. Returns (q, converged, position
        residual m, rotation residual rad, iterations).
        """
        opt = self.options
        n_max = opt.max_iterations if max_iterations is None else max_iterations
        tol_p = opt.position_tol_m if tol is None else tol
        tol_r = opt.rotation_tol_rad if tol is None else tol
        model, data, fid = self._model, self._data, self._fid
        des = pin.SE3(base_T_tcp[:3, :3], base_T_tcp[:3, 3])
        q = np.clip(np.asarray(q_seed, dtype=np.float64), self._lo, self._hi)
        lo, hi = self._lo, self._hi
        it = 0
        while True:
            # computeFrameJacobian alone leaves data.oMf stale; this pair updates both.
            pin.computeJointJacobians(model, data, q)
            M = pin.updateFramePlacement(model, data, fid)
            iMd = M.actInv(des)
            err = pin.log6(iMd).vector
            # The log's linear part is the position error in the tool frame up to second
            # order, so the test is exact at the tolerances used here.
            e_p = math.sqrt(float(err[:3] @ err[:3]))
            e_r = math.sqrt(float(err[3:] @ err[3:]))
            if (e_p <= tol_p and e_r <= tol_r) or it >= n_max:
                pos = float(np.linalg.norm(M.translation - des.translation))
                rot = rotation_angle_rad(M.rotation.T @ des.rotation)
                ok = pos <= max(tol_p, 1e-12) * 2.0 and rot <= max(tol_r, 1e-12) * 2.0
                return q, ok, pos, rot, it
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
            Jl = pin.Jlog6(iMd.inverse()) @ J
            A = Jl @ Jl.T
            # Damping grows with the error: Gauss-Newton steps near the answer, a trust
            # region far from it or near a singularity.
            A.flat[:: A.shape[0] + 1] += opt.damping + 1e-3 * (e_p * e_p + e_r * e_r)
            _, x, info = lapack.dposv(A, err)
            if info != 0:
                pos = float(np.linalg.norm(M.translation - des.translation))
                return q, False, pos, rotation_angle_rad(M.rotation.T @ des.rotation), it
            dq = Jl.T @ x
            step = float(np.abs(dq).max())
            if step > opt.max_step_rad:
                dq *= opt.max_step_rad / step
            q = np.minimum(np.maximum(q + dq, lo), hi)
            it += 1

    # -- full query ------------------------------------------------------------------------

    def _accept(self, q: Vec) -> tuple[bool, float]:
        w = self.robot.manipulability(q)
        return w >= self.options.min_manipulability, w

    def _wrap_near(self, q: Vec, q_ref: Vec) -> Vec:
        """The 2*pi-equivalent of `q` nearest `q_ref` that stays inside the limits."""
        k = np.round((q_ref - q) / TWO_PI)
        out = q + k * TWO_PI
        for _ in range(2):
            out = np.where(out > self._hi, out - TWO_PI, out)
            out = np.where(out < self._lo, out + TWO_PI, out)
        return out

    def analytic_solutions(self, base_T_tcp: Mat4, q_ref: Vec) -> list[Vec]:
        """ur-analytic-ik's solutions for a tcp pose, each wrapped near `q_ref` (none when
        the robot is not a generated UR or the package is missing)."""
        if self._analytic is None:
            return []
        arm_T_flange = self._arm_T_base @ base_T_tcp @ self._tcp_T_flange
        sols = self._analytic.inverse_kinematics(np.ascontiguousarray(arm_T_flange))
        return [self._wrap_near(np.asarray(s, dtype=np.float64).reshape(-1), q_ref) for s in sols]

    def distance(self, q_a: Vec, q_b: Vec) -> float:
        """Joint-space distance weighted by 1/velocity limit (about the travel time)."""
        return float(np.abs((q_a - q_b) * self._w).max())

    def solve(
        self,
        base_T_tcp: npt.ArrayLike,
        q_current: npt.ArrayLike,
        rng: np.random.Generator | None = None,
        *,
        name: str = "base_T_tcp",
    ) -> IKResult:
        """Best IK solution for `base_T_tcp`; `converged` is False (with a reason) if none."""
        target = check_pose(base_T_tcp, name, error=PoseError)
        q0 = self.robot.check_q(q_current, "q_current")
        best: IKResult | None = None
        best_d = np.inf
        closest_fail: IKResult | None = None
        n_singular = 0

        def consider(q_seed: Vec, kind: SeedKind, max_it: int | None = None) -> None:
            nonlocal best, best_d, closest_fail, n_singular
            q, ok, pos, rot, it = self.refine(target, q_seed, max_it)
            if not ok:
                if closest_fail is None or pos < closest_fail.position_residual_m:
                    closest_fail = IKResult(q, False, pos, rot, it, 0.0, kind)
                return
            good, w = self._accept(q)
            if not good:
                n_singular += 1
                return
            d = self.distance(q, q0)
            if d < best_d:
                best_d = d
                best = IKResult(q, True, pos, rot, it, w, kind)

        consider(
            q0,
            "current",
            self.options.current_seed_iterations_with_analytic if self.has_analytic else None,
        )
        for q_seed in self.analytic_solutions(target, q0):
            # A solution further away than the best so far cannot win; polishing moves it by
            # rounding only, since analytic solutions are exact.
            if self.distance(q_seed, q0) < best_d - 1e-9:
                consider(q_seed, "analytic", 5)
        if best is None and rng is not None:
            for _ in range(self.options.n_random_seeds):
                consider(rng.uniform(self._lo, self._hi), "random")
                if best is not None:
                    break
        if best is not None:
            return best
        if n_singular:
            reason = f"{name}: {n_singular} solution(s) found but all near a singularity"
        else:
            reason = f"{name}: no converged IK solution (out of reach or outside joint limits)"
        fail = closest_fail or IKResult(q0, False, np.inf, np.inf, 0)
        return IKResult(
            fail.q_rad,
            False,
            fail.position_residual_m,
            fail.rotation_residual_rad,
            fail.iterations,
            0.0,
            fail.seed,
            reason,
        )

    def solve_or_raise(
        self,
        base_T_tcp: npt.ArrayLike,
        q_current: npt.ArrayLike,
        rng: np.random.Generator | None = None,
        *,
        name: str = "base_T_tcp",
    ) -> IKResult:
        res = self.solve(base_T_tcp, q_current, rng, name=name)
        if not res.converged:
            raise UnreachableError(res.reason)
        return res
