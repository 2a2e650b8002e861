"""Zone registration of a cage job, as pure functions over arrays and journal records.

The base's shift between zones is measured by wheel odometry, which slips, so a crossing
near the seam could land in both zones' bands or in neither. Each zone therefore also looks
`SEAM_MARGIN_M` past its band edge toward the zone before (`in_zone`), and leaves out what
another zone journalled a tie at (`tied_in_other_zones`): the other zone's ties are carried
into this zone's base frame by odometry and corrected by the median offset between the
crossings both zones saw (`register`). `match_prior` pairs perceived crossings with the
journalled ties of the same zone (a resumed job never ties one twice).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cell.jobs.records import ZoneCapture
from cell.journal import TieRow
from rebar_common.se3 import planar_T

F64 = npt.NDArray[np.float64]

#: How far past its band's edge a zone looks for crossings the zone before it left out
#: (odometry slip on the shift between zones); well under half a bar spacing.
SEAM_MARGIN_M = 0.06
#: Crossings seen from two zones pair up within this distance after the odometry carry-over.
REGISTER_TOL_M = 0.07
#: Perceived intersections closer than this to a journalled one are the same intersection.
MATCH_TOL_M = 0.04


def in_zone(y_m: float, band_m: float, seam_side: float) -> bool:
    """Within the zone's band, or within SEAM_MARGIN_M beyond its edge toward the zone
    tied before (`seam_side`: +1 left, -1 right, 0 none). A crossing the shift left out of
    both bands would never be tied, so the seam is overlapped and `tied_in_other_zones`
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


@dataclass(frozen=True)
class Carried:
    """Another zone's ties in this zone's base frame, and the correction applied."""

    zone: int
    ties_m: F64
    shift_m: F64


def tied_in_other_zones(
    here_odom_T_base: F64,
    seen_m: Sequence[F64],
    ties_by_zone: Mapping[int, Sequence[TieRow]],
    captures: Mapping[int, ZoneCapture | None],
) -> tuple[list[Carried], list[int]]:
    """Where the other zones journalled ties, in this zone's base frame.

    Each zone journals the odometry and every crossing it perceived at its capture
    (`captures`). Odometry alone carries the other zone's ties over with its slip (a few
    cm over a zone shift); the crossings both zones saw (`seen_m`, this zone's, base
    frame) pin the residual down (`register`). Returns what was carried, per zone, and
    the zones left out because they have no capture."""
    here_inv = np.linalg.inv(here_odom_T_base)
    now = np.asarray(seen_m, dtype=np.float64).reshape(-1, 3)
    out: list[Carried] = []
    missing: list[int] = []
    for j, rows in sorted(ties_by_zone.items()):
        cap = captures.get(j)
        if cap is None:
            missing.append(j)
            continue
        M = here_inv @ planar_T(*cap.odom)
        shift = register(now, carry(cap.seen_m, M))
        out.append(Carried(j, carry([r.position_base_m for r in rows], M) + shift, shift))
    return out, missing


def select_zone(
    positions_m: Sequence[F64], band_m: float, seam_side: float, elsewhere_m: Sequence[F64]
) -> tuple[list[int], int]:
    """The indices of the crossings this zone ties (in its band or seam margin, and not
    within MATCH_TOL_M of a tie of another zone), and how many were left out as tied
    elsewhere."""
    keep: list[int] = []
    dropped = 0
    for k, p in enumerate(positions_m):
        if not in_zone(float(p[1]), band_m, seam_side):
            continue
        if any(np.linalg.norm(p - q) <= MATCH_TOL_M for q in elsewhere_m):
            dropped += 1
            continue
        keep.append(k)
    return keep, dropped


def match_prior(positions_m: Sequence[F64], prior: Sequence[TieRow]) -> dict[int, TieRow]:
    """Perceived crossing index -> the first journalled tie row within MATCH_TOL_M."""
    done: dict[int, TieRow] = {}
    for k, p in enumerate(positions_m):
        for row in prior:
            if np.linalg.norm(np.asarray(row.position_base_m) - p) <= MATCH_TOL_M:
                done[k] = row
                break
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
