"""The width of a cage job's zones, from the arm's reach and the camera's view.

A zone is what the base ties from one stand: its crossings must all be in the survey
frame and within the arm's reach, and two neighbouring views must share crossings for
the seam registration (`registration.register_seam`). So the width is the least of
- the camera's view across the layer at the survey pose (the inner VIEW_FRACTION of it:
  crossings at the image edge are cut off) less the seam shared with the next view:
  SEAM_OVERLAP_M, or on a grid wider than that (the bar spacing along the cage the first
  docking saw) SEAM_SPACINGS of its spacing, so a column of crossings always falls in the
  seam whatever the docking and odometry error; one more spacing per column needed where
  too few rows are in view for one column to hold the registration's shared crossings;
- twice the lateral reach: the farthest offset along the layer at which the approach and
  tie poses of the survey height's rows (the view's upper and lower thirds) solve by IK.
An explicit `zone_width_m` in the job spec is used as given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.assembly import Cell
from cell.jobs.context import Survey
from cell.jobs.registration import MIN_SHARED_CROSSINGS
from motion.targets import tool_targets
from rebar_common.se3 import make_T

F64 = npt.NDArray[np.float64]

#: The inner fraction of the image width where crossings are reliably whole.
VIEW_FRACTION = 0.95
#: Neighbouring views share this much of the layer: a bar spacing of the usual grid, one
#: column of shared crossings (the registration needs three).
SEAM_OVERLAP_M = 0.15
#: On a grid whose spacing along the cage is over SEAM_OVERLAP_M (+ SPACING_TOL_M for
#: the measurement), the seam is this many spacings.
SEAM_SPACINGS = 1.25
SPACING_TOL_M = 0.01
#: How much of a row spacing a view's height may fall short by and still count as
#: holding that row (the bars' placement error on the spacing the capture measured).
ROW_SLACK = 0.15
#: Crossings within this along the cage are one column (m).
COLUMN_TOL_M = 0.04
#: Lateral reach is probed in steps of this (m), up to MAX_HALF_WIDTH_M.
REACH_STEP_M = 0.05
MAX_HALF_WIDTH_M = 1.0
#: Never narrower than this (m).
MIN_WIDTH_M = 0.15


def _survey(cell: Cell, survey: Survey | None) -> Survey:
    return survey if survey is not None else Survey(cell.q_survey)


def survey_height_m(cell: Cell) -> float:
    """The survey height (m above the base frame): the level survey pose's TCP height,
    where a tilted survey's tool axis meets the layer too."""
    return float(cell.robot.base_T_tcp(cell.q_survey)[2, 3])


def level_distance_m(normal_base: F64, d_m: float, height_m: float) -> float:
    """How far the plane n . p + d = 0 (base frame, `normal_base` toward the base, `d_m`
    the base origin's distance from it) lies from the base, level along its horizontal
    normal and `height_m` up (m): the plane's distance for a vertical layer; an inclined
    one (top leaning away) lies farther up there than from the base's origin on the
    floor. Infinite for a level plane."""
    n = np.asarray(normal_base, dtype=np.float64)
    horiz = float(np.hypot(n[0], n[1]))
    if horiz < 1e-6:
        return math.inf
    return float((d_m + height_m * n[2]) / horiz)


def _layer(cell: Cell, tilt_rad: float) -> tuple[F64, F64, F64]:
    """The docked layer at the survey height: its point straight ahead, its normal
    (toward the base) and its up direction, in the base frame."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    p = np.array([cell.standoff_m, 0.0, survey_height_m(cell)])
    return p, np.array([-c, 0.0, s]), np.array([s, 0.0, c])


def survey_depth_m(cell: Cell, survey: Survey | None = None) -> float:
    """How far along the optical axis the docked layer (`cell.standoff_m` ahead of the
    base at the survey height) lies from the camera at the survey pose (m)."""
    sv = _survey(cell, survey)
    base_T_cam = cell.base_T_cam(sv.q_rad)
    z_cam = base_T_cam[:3, 2]  # optical axis
    p, n, _up = _layer(cell, sv.tilt_rad)
    return float((p - base_T_cam[:3, 3]) @ n) / min(float(z_cam @ n), -1e-6)


def view_height_m(cell: Cell, survey: Survey | None = None) -> float:
    """The camera's view up the docked layer from the survey pose (m)."""
    intr = cell.intrinsics
    half = min(intr.cy, intr.height - intr.cy) / intr.fy
    return 2.0 * survey_depth_m(cell, survey) * half


def view_width_m(cell: Cell, survey: Survey | None = None) -> float:
    """The camera's view across the docked layer from the survey pose (m)."""
    intr = cell.intrinsics
    half = min(intr.cx, intr.width - intr.cx) / intr.fx
    return 2.0 * survey_depth_m(cell, survey) * half


def reach_half_width_m(
    cell: Cell, offsets_m: tuple[float, ...], survey: Survey | None = None
) -> float:
    """The farthest lateral offset (m, both sides) at which a crossing on the docked layer
    at each of `offsets_m` up the layer from the survey height can be approached and tied."""
    robot, ik = cell.robot, cell.ik
    sv = _survey(cell, survey)
    p, n, up = _layer(cell, sv.tilt_rad)
    # The layer facing the robot: object z toward the robot, y up the layer.
    R = np.stack([np.array([0.0, -1.0, 0.0]), up, n], axis=1)
    rng = np.random.default_rng(0)
    best = 0.0
    for y in np.arange(REACH_STEP_M, MAX_HALF_WIDTH_M + 1e-9, REACH_STEP_M):
        for side in (1.0, -1.0):
            for a in offsets_m:
                tgt = tool_targets(make_T(R, p + np.array([0.0, side * y, 0.0]) + a * up))
                for T in (tgt.approach, tgt.tie):
                    res = ik.solve(T, sv.q_rad, rng)
                    if not res.converged or robot.manipulability(res.q_rad) < (
                        ik.options.min_manipulability
                    ):
                        return best
        best = float(y)
    return best


@dataclass(frozen=True)
class GridSeen:
    """The grid one capture saw: the widest spacing between neighbouring columns along
    the cage (m) and how many rows of crossings were in view."""

    spacing_m: float
    rows: int


def _clusters(values: npt.NDArray[np.float64]) -> list[float]:
    v = np.sort(values)
    cuts = np.flatnonzero(np.diff(v) > COLUMN_TOL_M)
    return [float(np.mean(c)) for c in np.split(v, cuts + 1)]


def grid_seen(
    points_cam: npt.NDArray[np.float64], base_T_cam: F64, view_height_m: float | None = None
) -> GridSeen | None:
    """The grid of the crossings seen in one capture (camera frame, (n, 3)), in the base
    frame (columns along its y, rows along its z); None with fewer than two columns.
    With `view_height_m` (up the layer) the rows are those every view of that height
    holds whatever its offset: no more than it spans of the widest row spacing."""
    p_b = points_cam @ base_T_cam[:3, :3].T + base_T_cam[:3, 3]
    cols = _clusters(p_b[:, 1])
    if len(cols) < 2:
        return None
    rows = _clusters(p_b[:, 2])
    n_rows = len(rows)
    if view_height_m is not None and n_rows >= 2:
        # Slack for the bars' placement error on the measured spacing (ROW_SLACK).
        span = view_height_m / float(np.max(np.diff(rows))) + ROW_SLACK
        n_rows = min(n_rows, max(1, math.floor(span)))
    return GridSeen(float(np.max(np.diff(cols))), n_rows)


def seam_overlap_m(grid: GridSeen | None) -> float:
    """What two neighbouring zones' views share along the cage (module docstring)."""
    if grid is None:
        return SEAM_OVERLAP_M
    # The seam registration pairs MIN_SHARED_CROSSINGS crossings: with few rows in view
    # that takes more than one shared column.
    columns = math.ceil(MIN_SHARED_CROSSINGS / max(grid.rows, 1))
    if columns == 1 and grid.spacing_m <= SEAM_OVERLAP_M + SPACING_TOL_M:
        return SEAM_OVERLAP_M
    return max(SEAM_OVERLAP_M, (columns - 1 + SEAM_SPACINGS) * grid.spacing_m)


def zone_width_for(cell: Cell, grid: GridSeen | None = None, survey: Survey | None = None) -> float:
    """The zone width of a cage job that does not set one (see the module docstring);
    `grid`: the grid the first docking saw, where known; `survey`: the job's survey pose
    (None: the cell's level one)."""
    view = VIEW_FRACTION * view_width_m(cell, survey)
    half_v = view_height_m(cell, survey) / 2.0
    offsets = (-half_v / 1.5, half_v / 1.5)
    reach = 2.0 * reach_half_width_m(cell, offsets, survey)
    return float(max(MIN_WIDTH_M, min(view - seam_overlap_m(grid), reach)))


def seam_problem(
    cell: Cell, grid: GridSeen | None, n_seen: int, survey: Survey | None = None
) -> str | None:
    """Why neighbouring zones' seams cannot be registered from this survey pose, given
    the grid and the count of crossings the first docking saw; None when they can. The
    registration pairs MIN_SHARED_CROSSINGS crossings both views see; a coarse grid seen
    close shows too few rows and columns for that and still leave a zone to tie."""
    if n_seen < MIN_SHARED_CROSSINGS:
        return (
            f"only {n_seen} crossing(s) in view: the seams between zones need "
            f"{MIN_SHARED_CROSSINGS} that both neighbouring views see"
        )
    view = VIEW_FRACTION * view_width_m(cell, survey)
    if grid is None:
        return f"one column of crossings in the {view:.2f} m view: the bar spacing along the cage is wider"
    overlap = seam_overlap_m(grid)
    if view - overlap < grid.spacing_m:
        return (
            f"a {grid.spacing_m:.3f} m grid with {grid.rows} row(s) in view needs "
            f"{overlap:.2f} m of each {view:.2f} m view shared at the seams, leaving under one "
            "bar spacing to tie per zone"
        )
    return None
