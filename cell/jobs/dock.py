"""The dock step: the closed docking loop, in the `docking` job state.

The stand-off is measured level at the survey height (`zones.level_distance_m`), where the
arm works, so an inclined cage is docked to as a vertical one is at that height.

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
import numpy.typing as npt

from cell.assembly import survey_q
from cell.jobs.context import CAGE_FRONT_M, JobContext, Survey
from cell.jobs.states import Aborted, DockPhase
from cell.jobs.zones import level_distance_m, survey_height_m
from cell.schemas import CageJobSpec, DockingResult, DockSpec, JobState, ZoneJobSpec
from motion.base_sweep import BaseLeg
from motion.collision import CagePlane
from perception.docking import estimate_docking
from perception.docking.estimate import DockingEstimate, docking_estimate
from perception.pipeline import PerceptionResult
from perception.surfaces import CylinderSurface
from rebar_common.errors import CellError, JobError

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]


#: Docking corrects a base that stands roughly in front of the cage: a heading error
#: beyond this is a misread layer (or a base placed wrong), never driven to.
MAX_TURN_RAD = math.radians(20.0)
#: A zone's first docking read may differ this much (m) from where the cage was carried
#: from the zone before (odometry over a zone shift, the grid's own unevenness); more is a
#: misread layer.
MAX_DOCK_JUMP_M = 0.10
#: A perceived cylinder whose axis is within this of vertical is a column cage.
COLUMN_AXIS_TILT_RAD = math.radians(10.0)


def _column_docking(result: PerceptionResult, base_T_cam: F64) -> tuple[float, float] | None:
    """For a column cage (the layer a vertical cylinder): the heading error toward its
    axis and the level distance from the base's origin to its front (m); None otherwise."""
    layer = result.layer
    if layer is None or not isinstance(layer.surface, CylinderSurface):
        return None
    cyl = layer.surface
    axis_b = base_T_cam[:3, :3] @ cyl.axis
    if math.acos(min(1.0, abs(float(axis_b[2])))) > COLUMN_AXIS_TILT_RAD:
        return None
    p_b = base_T_cam[:3, :3] @ cyl.axis_point + base_T_cam[:3, 3]
    heading = math.atan2(float(p_b[1]), float(p_b[0]))
    return heading, float(math.hypot(p_b[0], p_b[1])) - float(cyl.radius_m)


#: A layer inclined this far or more gets a survey pose tilted to face it.
SURVEY_TILT_MIN_RAD = math.radians(5.0)


def tilt_survey(ctx: JobContext, tilt_rad: float, standoff_m: float) -> None:
    """This job's survey pose faces a layer inclined by `tilt_rad`: the tool along its
    normal onto the layer point at the survey height, the stand-off ahead."""
    cell, sv = ctx.cell, ctx.cell.config.survey
    try:
        q = survey_q(
            cell.robot, cell.ik, standoff_m, survey_height_m(cell), sv.tcp_distance_m, tilt_rad
        )
    except CellError as e:
        raise JobError(
            f"docking: the layer is inclined {math.degrees(tilt_rad):.1f} deg; no survey pose "
            f"faces it from the {standoff_m:.2f} m stand-off (out of the arm's reach: {e})"
        ) from None
    ctx.robot.survey = Survey(q, tilt_rad)
    log.info("survey pose tilted %.1f deg to face the inclined layer", math.degrees(tilt_rad))


def _layer_plane_docking(result: PerceptionResult, base_T_cam: F64, why: str) -> DockingEstimate:
    """Where too few crossings are in view for SC-RANSAC's keypoints (a coarse grid seen
    close: one or two rows, collinear), the layer perception chose stands in: its plane
    through the crossings (the detector's mid-plane) or through the bars' surfaces, fitted
    on every bar pixel of the layer, not on the crossings alone."""
    layer = result.layer
    plane = None
    if layer is not None:
        plane = layer.mid_plane if layer.mid_plane is not None else layer.plane
    if plane is None:
        return DockingEstimate.failed(f"{why}; and no layer plane to dock to")
    est = docking_estimate(plane, base_T_cam)
    if not est.ok:
        return DockingEstimate.failed(f"{why}; the layer's plane: {est.reason}")
    log.info("docking on the layer's plane (%s)", why)
    return est


def _tilt_of(normal_base: F64) -> float:
    """A layer's inclination from its normal (base frame, toward the base): how far the
    normal faces up from level (rad)."""
    return math.atan2(float(normal_base[2]), float(np.hypot(normal_base[0], normal_base[1])))


def _face_layer(ctx: JobContext, tilt_rad: float, standoff_m: float) -> None:
    """Tilt this job's survey to the layer and keep the tilt in the job's spec."""
    tilt_survey(ctx, tilt_rad, standoff_m)
    with ctx.machine.lock:
        ctx.rec.spec["survey_tilt_deg"] = math.degrees(tilt_rad)
        ctx.save()


def dock(ctx: JobContext, spec: DockSpec | CageJobSpec | ZoneJobSpec, zone: int) -> None:
    ctx.check()
    ctx.machine.transition(JobState.DOCKING)
    standoff = spec.standoff_m if spec.standoff_m is not None else ctx.cell.standoff_m
    # A cage job faces an inclined layer (the runner restores a resumed job's tilt).
    cage_job = isinstance(spec, CageJobSpec)
    height_m = survey_height_m(ctx.cell)
    last: DockingResult | None = None
    for it in range(1, spec.max_iterations + 1):
        ctx.machine.dock_phase(DockPhase.PERCEIVING)
        seen = ctx.perceive()
        result, b_T_c = seen.result, seen.base_T_cam
        ctx.machine.dock_phase(DockPhase.ESTIMATING)
        if (
            cage_job
            and ctx.robot.survey is None
            and not result.intersections
            and result.plane is not None
        ):
            # A layer too oblique to tie from the level survey (a steep incline): face it
            # and perceive again before anything moves.
            tilt = _tilt_of(b_T_c[:3, :3] @ np.asarray(result.plane.n, dtype=np.float64))
            if abs(tilt) >= SURVEY_TILT_MIN_RAD:
                _face_layer(ctx, tilt, standoff)
                continue
        if not result.intersections or result.bar_diameter_m is None:
            raise JobError(
                "docking: no intersections in view ("
                + "; ".join(result.diagnostics or ["nothing detected"])
                + ")"
            )
        column = _column_docking(result, b_T_c)
        if column is not None:
            # A column cage: no plane to dock to; face its axis, the front at the stand-off.
            est = DockingEstimate(True, None, column[0], column[1], 0.0)
            d_err = column[1] - standoff
        else:
            est, res, _kps = estimate_docking(
                seen.frame,
                [i.detection for i in result.intersections],
                float(result.bar_diameter_m),
                b_T_c,
                rng=np.random.default_rng(it),
            )
            if not est.ok and res is None:
                est = _layer_plane_docking(result, b_T_c, str(est.reason))
            if not est.ok:
                raise JobError(f"docking: {est.reason}")
            n_b = np.asarray(est.normal_base, dtype=np.float64)
            d_err = level_distance_m(n_b, est.distance_m, height_m) - standoff
            if cage_job and ctx.robot.survey is None:
                tilt = _tilt_of(n_b)
                if abs(tilt) >= SURVEY_TILT_MIN_RAD:
                    _face_layer(ctx, tilt, standoff)
        if it == 1 and ctx.robot.cage_front is not None:
            # The cage carried from the zone before (or the last capture) says where the
            # layer is; a read far off it is a misread (a back layer, a board), never
            # driven to.
            front = ctx.robot.cage_front
            carried = (
                level_distance_m(front.normal, front.origin_distance_m, height_m) - CAGE_FRONT_M
            )
            if math.isfinite(carried) and abs(d_err + standoff - carried) > MAX_DOCK_JUMP_M:
                raise JobError(
                    f"docking: the layer reads {d_err + standoff:.3f} m ahead, "
                    f"{d_err + standoff - carried:+.3f} m off where the cage was carried to "
                    f"({carried:.3f} m): a misread layer (a back layer, a board?), not driven"
                )
        if abs(est.heading_err_rad) > MAX_TURN_RAD:
            raise JobError(
                f"docking: the layer reads {math.degrees(est.heading_err_rad):+.1f} deg off the "
                f"base's heading, beyond what docking corrects ({math.degrees(MAX_TURN_RAD):.0f} "
                "deg): a curved or broken layer, or the base not in front of the cage"
            )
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
