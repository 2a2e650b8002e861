"""Matching detections to ground truth, one to one, with don't-care ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class MatchResult:
    """pairs: (prediction index, ground-truth index) of the matches; errors in pixels."""

    pairs: list[tuple[int, int]]
    errors_px: npt.NDArray[np.float64]
    false_positives: list[int]
    missed: list[int]
    ignored: list[int]  # predictions that matched only don't-care ground truth

    @property
    def tp(self) -> int:
        return len(self.pairs)


def match_centres(
    pred_px: npt.ArrayLike,
    gt_px: npt.ArrayLike,
    radius_px: npt.ArrayLike,
    dont_care_px: npt.ArrayLike | None = None,
    dont_care_radius_px: npt.ArrayLike | None = None,
) -> MatchResult:
    """Optimal one-to-one matching of predicted to GT centres within each GT's radius.

    Unmatched predictions within a don't-care GT's radius (partly visible or cut by the
    image border) are ignored rather than counted as false positives.
    """
    p = np.asarray(pred_px, dtype=np.float64).reshape(-1, 2)
    g = np.asarray(gt_px, dtype=np.float64).reshape(-1, 2)
    r = np.broadcast_to(np.asarray(radius_px, dtype=np.float64), (len(g),))
    pairs: list[tuple[int, int]] = []
    if len(p) and len(g):
        dist = np.linalg.norm(p[:, None] - g[None], axis=2)
        cost = np.where(dist <= r[None], dist, 1e9)
        rows, cols = linear_sum_assignment(cost)
        pairs = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] < 1e9]
    matched_p = {i for i, _ in pairs}
    matched_g = {j for _, j in pairs}
    errors = np.array([np.linalg.norm(p[i] - g[j]) for i, j in pairs], dtype=np.float64)
    fp, ignored = [], []
    dc = np.asarray(
        dont_care_px if dont_care_px is not None else np.zeros((0, 2)), dtype=np.float64
    ).reshape(-1, 2)
    dcr = np.broadcast_to(
        np.asarray(
            dont_care_radius_px if dont_care_radius_px is not None else 0.0, dtype=np.float64
        ),
        (len(dc),),
    )
    for i in range(len(p)):
        if i in matched_p:
            continue
        if len(dc) and (np.linalg.norm(dc - p[i], axis=1) <= dcr).any():
            ignored.append(i)
        else:
            fp.append(i)
    missed = [j for j in range(len(g)) if j not in matched_g]
    return MatchResult(pairs, errors, fp, missed, ignored)
