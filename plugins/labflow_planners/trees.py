"""Minimum spanning trees on dense cost matrices (Prim, vectorised), for Christofides and A*.

scipy's ``minimum_spanning_tree`` reads a zero entry as "no edge", which would drop the edge
between two poses at the same XY; Prim on the dense matrix has no such blind spot.
"""

from __future__ import annotations

import numpy as np


def prim(cost: np.ndarray, nodes: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """MST over ``nodes`` (all if None): ``parent`` per node (-1 at the root) and total weight.

    ``parent`` indexes into ``nodes``; the root is nodes[0].
    """
    sub = cost if nodes is None else cost[np.ix_(nodes, nodes)]
    m = sub.shape[0]
    parent = np.full(m, -1)
    if m <= 1:
        return parent, 0.0
    in_tree = np.zeros(m, bool)
    in_tree[0] = True
    best = sub[0].astype(float).copy()
    via = np.zeros(m, int)
    best[0] = np.inf
    total = 0.0
    for _ in range(m - 1):
        j = int(np.argmin(best))
        total += best[j]
        parent[j] = via[j]
        in_tree[j] = True
        best[j] = np.inf
        closer = (~in_tree) & (sub[j] < best)
        best[closer] = sub[j][closer]
        via[closer] = j
    return parent, total


def mst_weight(cost: np.ndarray, nodes: np.ndarray) -> float:
    return prim(cost, nodes)[1]
