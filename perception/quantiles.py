"""Medians and percentiles for the front end's many small arrays.

`np.median` and `np.nanpercentile` cost 15-60 us of dispatch each (`nanpercentile` along
an axis loops in Python with `apply_along_axis`); the detector takes hundreds of them per
frame on arrays of 5-50 values. These give the same values, bit for bit, as numpy's
default (`linear`) method: the same sort order, the same index arithmetic and the same
interpolation (numpy 2's `_lerp`, which interpolates from the upper neighbour for weights
of one half and more).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def median_1d(values: npt.NDArray[np.float64]) -> float:
    """`float(np.median(values))` of a non-empty 1-D array."""
    s = np.sort(values)
    n = len(s)
    m = n // 2
    if n % 2:
        return float(s[m])
    return float((s[m - 1] + s[m]) / 2.0)


def nanpercentile_rows(values: npt.NDArray[np.float64], q: float) -> npt.NDArray[np.float64]:
    """`np.nanpercentile(values, q, axis=1)` of a 2-D array: each row's `q` percentile
    (0-100) over its finite values; NaN for a row without any."""
    s = np.sort(values, axis=1)  # NaN sorts last
    n = np.count_nonzero(~np.isnan(s), axis=1)
    out = np.full(len(s), np.nan)
    has = n > 0
    if not has.any():
        return out
    s, n = s[has], n[has]
    virtual = (n - 1) * (q / 100.0)
    prev = np.floor(virtual).astype(np.intp)
    nxt = np.minimum(prev + 1, n - 1)
    gamma = virtual - prev
    rows = np.arange(len(s))
    a, b = s[rows, prev], s[rows, nxt]
    diff = b - a
    res = a + diff * gamma
    upper = gamma >= 0.5
    res[upper] = b[upper] - diff[upper] * (1.0 - gamma[upper])
    out[has] = res
    return out
