"""A slide's trend: per-film medians against a metadata key (e.g. composition).

The trend is judged by Spearman's rank correlation, which assumes only that the value rises
(or falls) with the key. What a film *should* read, for the non-uniformity flag, comes from a
local straight line in log(value) through the films nearest in the key, fitted by Theil-Sen
(the median of pairwise slopes) so that one degraded neighbour cannot drag it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def spearman(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Spearman's rho, or None with fewer than 3 points or a constant side."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(spearmanr(x, y).statistic)


def local_prediction(key: np.ndarray, log_value: np.ndarray, j: int, neighbours: int,
                     min_points: int) -> float | None:
    """log(value) expected for point ``j`` from the ``neighbours`` points nearest in ``key``.

    Point ``j`` itself is left out, so a defect cannot vouch for itself. None when fewer than
    ``min_points`` other points have a value, or when they all share one key.
    """
    from scipy.stats import theilslopes

    ok = np.isfinite(log_value) & np.isfinite(key)
    ok[j] = False
    idx = np.nonzero(ok)[0]
    if len(idx) < min_points or not math.isfinite(key[j]):
        return None
    idx = idx[np.argsort(np.abs(key[idx] - key[j]), kind="stable")[:neighbours]]
    x, y = key[idx], log_value[idx]
    if np.ptp(x) == 0:
        return None
    slope, intercept, *_ = theilslopes(y, x)
    return float(intercept + slope * key[j])
