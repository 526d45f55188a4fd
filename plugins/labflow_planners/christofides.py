"""Christofides adapted to the open path from a fixed start (Hoogeveen's variant).

The closed algorithm pairs up the MST's odd-degree vertices so that every degree is even and
an Euler circuit exists. For a path from the start s to a free end t we want s and t odd and
everything else even, so:

1. T = a minimum spanning tree of start and nodes.
2. O = the odd-degree vertices of T, with s's membership flipped (s must end odd). |O| is odd.
3. A minimum-weight matching M on O that leaves exactly one vertex t unmatched. It is found as
   a perfect matching on O plus a helper vertex at cost 0 from every vertex of O; whichever
   vertex the helper takes is t (if it takes s, s is even and the Euler walk is closed).
4. T + M has odd vertices {s, t} only: walk an Euler path from s, skip repeats.

The matching is an exact 0/1 program (each vertex of degree 1 in M) solved by HiGHS through
``scipy.optimize.milp``; networkx's blossom is not a dependency here. With metric costs the
path is at most 5/3 of the optimum (Hoogeveen, 1991).
"""

from __future__ import annotations

import numpy as np

from labflow_planners.base import PlannerParams, check_cost, check_symmetric
from labflow_planners.trees import prim


def min_weight_perfect_matching(cost: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (i, j) of a perfect matching of least total cost on an even-sized square matrix."""
    from scipy import sparse  # scipy.optimize is slow to import; keep `labflow --help` quick
    from scipy.optimize import Bounds, LinearConstraint, milp

    m = cost.shape[0]
    if m == 0:
        return []
    iu, ju = np.triu_indices(m, 1)
    e = len(iu)
    incidence = sparse.csr_matrix(
        (np.ones(2 * e), (np.concatenate([iu, ju]), np.tile(np.arange(e), 2))), shape=(m, e)
    )
    res = milp(cost[iu, ju], constraints=[LinearConstraint(incidence, 1.0, 1.0)],
               integrality=np.ones(e), bounds=Bounds(0.0, 1.0))
    if res.x is None:
        raise RuntimeError(f"matching solver failed: {res.message}")
    chosen = res.x > 0.5
    return list(zip(iu[chosen].tolist(), ju[chosen].tolist(), strict=True))


def euler_walk(adjacency: list[list[int]], start: int) -> list[int]:
    """Vertices of an Euler trail from ``start`` (Hierholzer); ``adjacency`` is consumed."""
    stack, walk = [start], []
    while stack:
        v = stack[-1]
        if adjacency[v]:
            u = adjacency[v].pop()
            adjacency[u].remove(v)
            stack.append(u)
        else:
            walk.append(stack.pop())
    return walk[::-1]


class ChristofidesPlanner:
    """MST + minimum matching + Euler path with shortcuts, open at a free end."""

    class Params(PlannerParams):
        pass

    max_nodes = 2_000

    def plan(self, cost: np.ndarray) -> list[int]:
        c = check_cost(cost, self.max_nodes)
        check_symmetric(c)
        size = c.shape[0]
        parent, _ = prim(c)
        edges = [(int(v), int(p)) for v, p in enumerate(parent) if p >= 0]
        degree = np.bincount(np.array(edges).ravel(), minlength=size) if edges else np.zeros(1)
        odd = degree % 2 == 1
        odd[0] = not odd[0]
        odd_nodes = np.flatnonzero(odd)
        helper = len(odd_nodes)
        with_helper = np.zeros((helper + 1, helper + 1))
        with_helper[:helper, :helper] = c[np.ix_(odd_nodes, odd_nodes)]
        for i, j in min_weight_perfect_matching(with_helper):
            if j != helper:  # the vertex paired with the helper stays odd: the path's end
                edges.append((int(odd_nodes[i]), int(odd_nodes[j])))
        adjacency: list[list[int]] = [[] for _ in range(size)]
        for a, b in edges:
            adjacency[a].append(b)
            adjacency[b].append(a)
        seen = np.zeros(size, bool)
        order = []
        for v in euler_walk(adjacency, 0):
            if not seen[v]:
                seen[v] = True
                order.append(v - 1)
        return order[1:]  # drop the start
