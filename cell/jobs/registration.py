"""Zone registration of a cage job against the cage, as pure functions over arrays and
journal records.

Every capture of a zone is placed in the job's *cage frame*: x along the front layer's
horizontal normal (into the cage), y along the cage, z up, its origin where the base stood
at the job's first capture (zone 0). Yaw and depth come from the layer perceived at the
capture; the position along the cage is predicted (the zone's own journalled pose, or the
zone before's plus the shift between zones) and corrected by the crossings this capture
shares with the captures journalled before (`register_seam`). Nothing of it depends on
odometry, whose origin does not survive a restarted service or a rebooted base controller.
A prediction the grid cannot confirm (too few shared crossings, pairs that disagree, a
correction near half a bar spacing: the grid repeats) raises `SeamUnregistered` instead of
guessing.

Tie rows are journalled in the cage frame, so every zone, before or after a restart, leaves
out what any zone tied (`select_in_cage`) and never ties near a crossing journalled
`started` (`near_tie`). `untied_in_bands` finds crossings that were seen in a zone's band
and neither tied nor reported skipped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from cell.jobs.records import ZonePose
from cell.journal import TieRow
from rebar_common.errors import JobError
from rebar_common.se3 import planar_T

F64 = npt.NDArray[np.float64]

#: How far past its band's edge a zone looks for crossings the zone before it left out
#: (odometry slip on the shift between zones); well under half a bar spacing.
SEAM_MARGIN_M = 0.06
#: Crossings seen from two zones pair up within this distance after the odometry carry-over.
REGISTER_TOL_M = 0.07
#: Perceived intersections closer than this to a journalled one are the same intersection.
MATCH_TOL_M = 0.04
#: Nothing is tied this close to a tie journalled `started` (the tool may have fired): more
#: than MATCH_TOL_M plus what a registration may leave, under half a bar spacing.
STARTED_KEEPOUT_M = 0.07
#: A seam registration needs at least this many crossings seen by both captures.
MIN_SHARED_CROSSINGS = 3
#: A correction along the cage over this fraction of a bar spacing is ambiguous.
AMBIGUOUS_FRACTION = 0.4
#: The shared crossings may disagree with their median offset by this much (RMS, m).
RESIDUAL_MAX_M = 0.02
#: The bar spacing assumed when too few crossings were perceived to measure it.
DEFAULT_SPACING_M = 0.15


def in_zone(y_m: float, band_m: float, seam_side: float) -> bool:
    """Within the zone's band, or within SEAM_MARGIN_M beyond its edge toward the zone
    tied before (`seam_side`: +1 left, -1 right, 0 none). A crossing the shift left out of
    both bands would never be tied, so the seam is overlapped and `select_in_cage`
    drops what the other zone tied already."""
    if abs(y_m) <= band_m / 2:
        return True
    return seam_side != 0.0 and 0.0 < y_m * seam_side <= band_m / 2 + SEAM_MARGIN_M


def register(now_m: F64, before_m: F64) -> F64:
    """Median offset from `before_m` to `now_m` over nearest-neighbour pairs closer than
    REGISTER_TOL_M; zero when fewer than 3 pairs (too little overlap to trust)."""
    if len(now_m) == 0 or len(before_m) == 0:
        return np.zeros(3)
    d = np.linalg.norm(now_m[:, None, :] - before_m[None, :, :], axis=2)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(now_m)), j] <= REGISTER_TOL_M
    if int(ok.sum()) < 3:
        return np.zeros(3)
    return np.asarray(np.median(now_m[ok] - before_m[j[ok]], axis=0), dtype=np.float64)


def carry(points: object, M: F64) -> F64:
    """Points (N x 3) through the rigid transform M."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(P @ M[:3, :3].T + M[:3, 3], dtype=np.float64)


class SeamUnregistered(JobError):
    """A zone could not be registered against the cage: its seam with the zones before is
    unknown, so what they tied cannot be told apart from what this zone must tie."""

    code = "seam_unregistered"


def bar_spacing(points_m: F64) -> float:
    """The grid's bar spacing: the median distance of each crossing to its nearest
    neighbour (DEFAULT_SPACING_M with fewer than two crossings). Points within MATCH_TOL_M
    of each other are one crossing seen by two captures (the journalled crossings of every
    earlier zone hold each seam twice), not a spacing."""
    P = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(P) < 2:
        return DEFAULT_SPACING_M
    d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)
    d[d <= MATCH_TOL_M] = np.inf
    near = d.min(axis=1)
    near = near[np.isfinite(near)]
    return float(np.median(near)) if near.size else DEFAULT_SPACING_M


def register_seam(now_m: F64, before_m: F64, spacing_m: float | None = None) -> F64:
    """The offset that brings `now_m` (a zone's crossings, carried into the cage frame by
    the predicted pose) onto `before_m` (the crossings earlier captures journalled there).

    The grid repeats every bar spacing, so only a prediction within half a spacing can be
    corrected; this refuses (`SeamUnregistered`) instead of guessing when
    - fewer than MIN_SHARED_CROSSINGS crossings pair up within REGISTER_TOL_M,
    - the correction along the cage is over AMBIGUOUS_FRACTION of a spacing (the seam may
      be a whole bar spacing off the other way),
    - the pairs disagree (RMS about their median over RESIDUAL_MAX_M).
    """
    now = np.asarray(now_m, dtype=np.float64).reshape(-1, 3)
    before = np.asarray(before_m, dtype=np.float64).reshape(-1, 3)
    s = float(spacing_m) if spacing_m is not None else bar_spacing(before)
    if len(now) == 0 or len(before) == 0:
        raise SeamUnregistered(
            f"too few shared crossings (0 of {len(now)} perceived; {len(before)} journalled before)"
        )
    d = np.linalg.norm(now[:, None, :] - before[None, :, :], axis=2)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(now)), j] <= REGISTER_TOL_M
    n = int(ok.sum())
    if n < MIN_SHARED_CROSSINGS:
        raise SeamUnregistered(
            f"too few shared crossings ({n} of {len(now)} perceived within "
            f"{REGISTER_TOL_M} m of the {len(before)} journalled before, need "
            f"{MIN_SHARED_CROSSINGS})"
        )
    diffs = before[j[ok]] - now[ok]
    off = np.asarray(np.median(diffs, axis=0), dtype=np.float64)
    if abs(float(off[1])) > AMBIGUOUS_FRACTION * s:
        raise SeamUnregistered(
            f"ambiguous offset along the cage: {off[1]:+.3f} m is near half the bar "
            f"spacing ({s:.3f} m): the seam could be a whole bar spacing off"
        )
    rms = float(np.sqrt(np.mean(np.sum((diffs - off) ** 2, axis=1))))
    if rms > RESIDUAL_MAX_M:
        raise SeamUnregistered(
            f"residual too large: {rms:.3f} m RMS over {n} shared crossings "
            f"(at most {RESIDUAL_MAX_M} m)"
        )
    return off


def cage_heading(normal_b: F64 | None, points_b: F64) -> tuple[float, float]:
    """The base's yaw in the cage frame and its distance to the front layer, from the
    perceived layer normal (base frame) and the crossings (base frame): the cage frame's
    x axis is the layer's horizontal normal pointing into the cage."""
    P = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    n = None if normal_b is None else np.asarray(normal_b, dtype=np.float64)
    if n is None and len(P) >= 3:
        _u, _s, vt = np.linalg.svd(P - P.mean(axis=0))
        n = vt[2]
    a = np.array([1.0, 0.0]) if n is None else np.asarray(n[:2], dtype=np.float64)
    if float(np.linalg.norm(a)) < 1e-6:
        a = np.array([1.0, 0.0])
    a = a / np.linalg.norm(a)
    c = P.mean(axis=0)[:2] if len(P) else np.array([1.0, 0.0])
    if float(a @ c) < 0.0:
        a = -a
    phi = math.atan2(float(a[1]), float(a[0]))
    return -phi, float(a @ c)


def cage_T(pose: tuple[float, float, float]) -> F64:
    """cage_T_base of a planar pose (x_m, y_m, yaw_rad) in the cage frame."""
    return np.asarray(planar_T(*pose), dtype=np.float64)


def predicted_pose(
    zone: int,
    poses: Mapping[int, ZonePose],
    lateral_m: float,
    yaw_rad: float,
    depth_m: float,
) -> tuple[tuple[float, float, float] | None, float]:
    """Where zone `zone`'s base stands in the cage frame before registration, and where the
    front layer lies along the cage frame's x (`plane_x_m`).

    Yaw and depth come from this capture's perceived layer; along the cage, the zone's own
    journalled pose (a capture again after a restart: the base has not moved along the
    cage since) or the zone before's plus the shift between zones (`lateral_m`, the move
    the base servoed). None: the first capture of the job, which defines the cage frame."""
    if not poses:
        return None, depth_m
    plane_x = next(iter(poses.values())).plane_x_m
    if zone in poses:
        y = poses[zone].pose[1]
    elif zone - 1 in poses:
        _px, py, pyaw = poses[zone - 1].pose
        y = py + lateral_m * math.cos(pyaw)
    else:
        raise SeamUnregistered(
            f"zone {zone - 1} has no registered pose in the journal: zone {zone} cannot be "
            "placed on the cage"
        )
    return (plane_x - depth_m, y, yaw_rad), plane_x


def near_tie(p: F64, row: TieRow) -> bool:
    """Whether the crossing at `p` (cage frame) is the one `row` journalled: within
    MATCH_TOL_M, or STARTED_KEEPOUT_M of a tie that was `started` (the tool may have
    fired; nothing is tied near it)."""
    tol = STARTED_KEEPOUT_M if row.status == "started" else MATCH_TOL_M
    return float(np.linalg.norm(np.asarray(row.position_m) - p)) <= tol


#: Crossings closer than this along the cage are one column (half the smallest bar spacing
#: the grid detector takes, 0.05 m): band membership is decided per column.
COLUMN_TOL_M = 0.02


def column_y(positions_m: Sequence[F64]) -> list[float]:
    """Each crossing's column position along the cage (y, cage frame): the median y of the
    crossings within COLUMN_TOL_M of it. A column standing on a band edge is then in or
    out as a whole, instead of split by millimetres of noise between its crossings."""
    ys = np.asarray([float(p[1]) for p in positions_m], dtype=np.float64)
    return [float(np.median(ys[np.abs(ys - y) <= COLUMN_TOL_M])) for y in ys]


def select_in_cage(
    positions_m: Sequence[F64],
    centre_y_m: float,
    band_m: float,
    seam_side: float,
    other_rows: Sequence[TieRow],
) -> tuple[list[int], int]:
    """The indices of the crossings (cage frame) this zone ties: in its band about
    `centre_y_m` along the cage or its seam margin, and not a tie of another zone
    (`near_tie`). Returns them and how many were left out as tied elsewhere."""
    keep: list[int] = []
    dropped = 0
    cols = column_y(positions_m)
    for k, p in enumerate(positions_m):
        if not in_zone(cols[k] - centre_y_m, band_m, seam_side):
            continue
        if any(near_tie(p, row) for row in other_rows):
            dropped += 1
            continue
        keep.append(k)
    return keep, dropped


def untied_in_bands(
    poses: Mapping[int, ZonePose],
    centres_y_m: Sequence[float],
    band_m: float,
    rows: Sequence[TieRow],
    skipped_m: Sequence[F64],
) -> dict[int, list[F64]]:
    """Crossings any capture saw (cage frame) inside a zone's band that no zone tied,
    started or reported skipped: zone -> positions."""
    out: dict[int, list[F64]] = {}
    seen: list[F64] = []
    for pose in poses.values():
        for q in pose.seen_m:
            p = np.asarray(q, dtype=np.float64)
            if any(float(np.linalg.norm(p - o)) <= MATCH_TOL_M for o in seen):
                continue
            seen.append(p)
    cols = column_y(seen)
    for p, col in zip(seen, cols, strict=True):
        for zone, c in enumerate(centres_y_m):
            if not in_zone(col - c, band_m, 0.0):
                continue
            if any(near_tie(p, row) for row in rows):
                break
            if any(float(np.linalg.norm(p - q)) <= MATCH_TOL_M for q in skipped_m):
                break
            out.setdefault(zone, []).append(p)
            break
    return out


def match_prior(positions_m: Sequence[F64], prior: Sequence[TieRow]) -> dict[int, TieRow]:
    """Perceived crossing index -> the nearest journalled tie row it is (`near_tie`: within
    MATCH_TOL_M, STARTED_KEEPOUT_M of a `started` one); the same frame on both sides."""
    done: dict[int, TieRow] = {}
    for k, p in enumerate(positions_m):
        hits = [row for row in prior if near_tie(np.asarray(p, dtype=np.float64), row)]
        if hits:
            done[k] = min(hits, key=lambda r: float(np.linalg.norm(np.asarray(r.position_m) - p)))
    return done


def journal_orders(orders: Sequence[int], used: set[int]) -> dict[int, int]:
    """Journal keys for the perception orders about to be tied: the order itself unless a
    journalled row (of an intersection tied before a restart, at another position) holds
    it already; never overwrite one. Returns order -> key for the remapped ones only."""
    used = set(used)
    free = 10000
    remap: dict[int, int] = {}
    for o in orders:
        if o in used:
            while free in used:
                free += 1
            remap[o] = free
            used.add(free)
        else:
            used.add(o)
    return remap
