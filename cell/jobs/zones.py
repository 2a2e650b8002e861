"""The width of a cage job's zones, from the arm's reach and the camera's view.

A zone is what the base ties from one stand: its crossings must all be in the survey
frame and within the arm's reach, and two neighbouring views must share crossings for
the seam registration (`registration.register_seam`). So the width is the least of
- the camera's view across the layer at the survey pose (the inner VIEW_FRACTION of it:
  crossings at the image edge are cut off) less SEAM_OVERLAP_M shared with the next view;
- twice the lateral reach: the farthest offset along the layer at which the approach and
  tie poses of the survey height's rows (the view's upper and lower thirds) solve by IK.
An explicit `zone_width_m` in the job spec is used as given.
"""

from __future__ import annotations

import numpy as np

from cell.assembly import Cell
from motion.targets import tool_targets
from rebar_common.se3 import make_T

#: The inner fraction of the image width where crossings are reliably whole.
VIEW_FRACTION = 0.95
#: Neighbouring views share this much of the layer: a bar spacing of the usual grid, one
#: column of shared crossings (the registration needs three).
SEAM_OVERLAP_M = 0.15
#: Lateral reach is probed in steps of this (m), up to MAX_HALF_WIDTH_M.
REACH_STEP_M = 0.05
MAX_HALF_WIDTH_M = 1.0
#: Never narrower than this (m).
MIN_WIDTH_M = 0.15


def survey_depth_m(cell: Cell) -> float:
    """How far along the optical axis the docked layer (`cell.standoff_m` ahead of the
    base) lies from the camera at the survey pose (m)."""
    base_T_cam = cell.base_T_cam(cell.q_survey)
    z_cam = base_T_cam[:3, 2]  # optical axis
    return (cell.standoff_m - float(base_T_cam[0, 3])) / max(float(z_cam[0]), 1e-6)


def view_width_m(cell: Cell) -> float:
    """The camera's view across the docked layer from the survey pose (m)."""
    intr = cell.intrinsics
    half = min(intr.cx, intr.width - intr.cx) / intr.fx
    return 2.0 * survey_depth_m(cell) * half


def reach_half_width_m(cell: Cell, heights_m: tuple[float, ...]) -> float:
    """The farthest lateral offset (m, both sides) at which a crossing on the docked layer
    at each of `heights_m` can be approached and tied."""
    robot, ik = cell.robot, cell.ik
    # A vertical layer facing the robot: object z toward the robot (-x of the base).
    R = np.stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]], axis=1)
    rng = np.random.default_rng(0)
    best = 0.0
    for y in np.arange(REACH_STEP_M, MAX_HALF_WIDTH_M + 1e-9, REACH_STEP_M):
        for side in (1.0, -1.0):
            for h in heights_m:
                tgt = tool_targets(make_T(R, (cell.standoff_m, side * y, h)))
                for T in (tgt.approach, tgt.tie):
                    res = ik.solve(T, cell.q_survey, rng)
                    if not res.converged or robot.manipulability(res.q_rad) < (
                        ik.options.min_manipulability
                    ):
                        return best
        best = float(y)
    return best


def zone_width_for(cell: Cell) -> float:
    """The zone width of a cage job that does not set one (see the module docstring)."""
    view = VIEW_FRACTION * view_width_m(cell)
    intr = cell.intrinsics
    tcp_h = float(cell.robot.base_T_tcp(cell.q_survey)[2, 3])
    half_v = survey_depth_m(cell) * min(intr.cy, intr.height - intr.cy) / intr.fy
    heights = (tcp_h - half_v / 1.5, tcp_h + half_v / 1.5)
    reach = 2.0 * reach_half_width_m(cell, heights)
    return float(max(MIN_WIDTH_M, min(view - SEAM_OVERLAP_M, reach)))
