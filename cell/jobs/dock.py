"""The dock step: the closed docking loop, in the `docking` job state.

Each iteration goes through the docking sub-states (`DockPhase`): perceive from the survey
pose, estimate the front layer's plane (keypoints + SC-RANSAC) and from it the heading and
distance errors, and unless they are within tolerance correct the base (turn by the
heading error, then drive by the distance error, both clearance-checked first) and perceive
again. After `max_iterations` without converging the job fails with the residuals.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from cell.jobs.context import CAGE_FRONT_M, JobContext
from cell.jobs.states import Aborted, DockPhase
from cell.schemas import CageJobSpec, DockingResult, DockSpec, JobState, ZoneJobSpec
from motion.base_sweep import BaseLeg
from motion.collision import CagePlane
from perception.docking import estimate_docking
from rebar_common.errors import JobError

log = logging.getLogger(__name__)


def dock(ctx: JobContext, spec: DockSpec | CageJobSpec | ZoneJobSpec, zone: int) -> None:
    ctx.check()
    ctx.machine.transition(JobState.DOCKING)
    standoff = spec.standoff_m if spec.standoff_m is not None else ctx.cell.standoff_m
    last: DockingResult | None = None
    for it in range(1, spec.max_iterations + 1):
        ctx.machine.dock_phase(DockPhase.PERCEIVING)
        seen = ctx.perceive()
        result, b_T_c = seen.result, seen.base_T_cam
        ctx.machine.dock_phase(DockPhase.ESTIMATING)
        if not result.intersections or result.bar_diameter_m is None:
            raise JobError(
                "docking: no intersections in view ("
                + "; ".join(result.diagnostics or ["nothing detected"])
                + ")"
            )
        est, _res, _kps = estimate_docking(
            seen.frame,
            [i.detection for i in result.intersections],
            float(result.bar_diameter_m),
            b_T_c,
            rng=np.random.default_rng(it),
        )
        if not est.ok:
            raise JobError(f"docking: {est.reason}")
        d_err = est.distance_m - standoff
        ok = abs(est.heading_err_rad) <= spec.heading_tol_rad and abs(d_err) <= spec.distance_tol_m
        last = DockingResult(
            zone=zone,
            ok=ok,
            iterations=it,
            heading_err_rad=est.heading_err_rad,
            distance_err_m=d_err,
            lateral_offset_m=est.lateral_offset_m,
        )
        log.info(
            "dock zone %d it %d: heading %.3f deg, distance error %.1f mm",
            zone,
            it,
            math.degrees(est.heading_err_rad),
            d_err * 1e3,
        )
        if ok:
            break
        ctx.machine.dock_phase(DockPhase.CORRECTING)
        if result.plane is not None:
            n_b = b_T_c[:3, :3] @ np.asarray(result.plane.n, dtype=np.float64)
            p_b = b_T_c[:3, :3] @ (-result.plane.d * np.asarray(result.plane.n)) + b_T_c[:3, 3]
            ctx.robot.cage_front = CagePlane(p_b + CAGE_FRONT_M * n_b, n_b)
        # After the turn the base faces the layer, so driving forward closes the gap.
        legs = [
            BaseLeg("turn", est.heading_err_rad),
            BaseLeg("drive", d_err * math.cos(est.heading_err_rad)),
        ]
        ctx.check_base_move(legs, ctx.robot.cage_front)
        ctx.servo(legs[0].amount, angular=True)
        ctx.servo(legs[1].amount, angular=False)
        ctx.carry_cage(legs)
        ctx.save_sim_state()
    if last is None:  # max_iterations >= 1 (the spec's bound): a bug if reached
        raise JobError("docking: no iteration ran")
    if not last.ok:
        last = last.model_copy(
            update={
                "reason": (
                    f"did not converge in {spec.max_iterations} iterations: heading "
                    f"{math.degrees(last.heading_err_rad or 0):.3f} deg, distance error "
                    f"{(last.distance_err_m or 0) * 1e3:.1f} mm"
                )
            }
        )
    rec = ctx.rec
    with ctx.machine.lock:
        rec.results.docking.append(last)
        ctx.save()
        ctx.emit("docking", docking=last)
    if not last.ok:
        raise Aborted(JobState.FAILED, f"docking {last.reason}")
