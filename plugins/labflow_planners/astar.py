"""A* over partial paths with an MST lower bound, bounded in expansions.

A state is (current node, set of visited nodes); g is the length walked so far. What is left,
from the current node through every unvisited one, is a Hamiltonian path over
{current} + unvisited, so its length is at least that set's minimum spanning tree: h is
admissible. It is also consistent (MST(U + {i}) <= d(i, j) + MST(U) for j in U), so a state
never needs reopening. All children of one expansion share the same set, so one MST per
expansion prices them all; MSTs are cached by set.

Exact search over 2^n sets cannot finish for a slide's ~100 nodes, so after
``max_expansions`` the deepest state expanded so far (lowest f among equals) is finished by
stepping to the nearest unvisited node. Within the budget, a popped goal is optimal.
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np
from pydantic import Field

from labflow_planners.base import PlannerParams, check_cost
from labflow_planners.trees import mst_weight


class AStarPlanner:
    """Best-first search on g + MST(remaining), falling back to greedy completion."""

    class Params(PlannerParams):
        max_expansions: int = Field(2000, ge=1, description="states expanded before giving up")

    max_nodes = 2_000

    def __init__(self, max_expansions: int = 2000) -> None:
        self.params = self.Params(max_expansions=max_expansions)

    def plan(self, cost: np.ndarray) -> list[int]:
        c = check_cost(cost, self.max_nodes)
        size = c.shape[0]
        full = (1 << size) - 1
        mst_cache: dict[int, float] = {}
        # A state: (f, -depth, tie, g, node, visited mask, parent id); parents kept by id.
        parents: list[tuple[int, int]] = [(-1, 0)]  # (parent id, node) for path rebuilding
        tie = itertools.count()
        heap = [(0.0, 0, next(tie), 0.0, 0, 1, 0)]
        best_g: dict[tuple[int, int], float] = {}
        deepest = (0, 0.0, 0, 1, 0)  # (depth, f, node, mask, id)
        expansions = 0
        while heap and expansions < self.params.max_expansions:
            f, neg_depth, _, g, node, mask, sid = heapq.heappop(heap)
            if mask == full:
                return self._rebuild(parents, sid)
            if best_g.get((node, mask), np.inf) < g:
                continue  # a cheaper way here was expanded already
            expansions += 1
            depth = -neg_depth
            if (depth, -f) > (deepest[0], -deepest[1]):
                deepest = (depth, f, node, mask, sid)
            unvisited = np.array([v for v in range(size) if not mask >> v & 1])
            key = full & ~mask
            h = mst_cache.get(key)
            if h is None:
                h = mst_cache[key] = mst_weight(c, unvisited)
            for j in unvisited.tolist():
                g2 = g + c[node, j]
                state = (j, mask | 1 << j)
                if g2 < best_g.get(state, np.inf):
                    best_g[state] = g2
                    parents.append((sid, j))
                    heapq.heappush(heap, (g2 + h, neg_depth - 1, next(tie), g2, j, state[1],
                                          len(parents) - 1))
        _, _, node, mask, sid = deepest
        prefix = self._rebuild(parents, sid)
        return prefix + self._greedy_tail(c, node, mask)

    @staticmethod
    def _rebuild(parents: list[tuple[int, int]], sid: int) -> list[int]:
        path = []
        while sid > 0:
            sid, node = parents[sid]
            path.append(node - 1)
        return path[::-1]

    @staticmethod
    def _greedy_tail(c: np.ndarray, node: int, mask: int) -> list[int]:
        visited = np.array([bool(mask >> v & 1) for v in range(c.shape[0])])
        tail = []
        while not visited.all():
            row = np.where(visited, np.inf, c[node])
            node = int(row.argmin())
            visited[node] = True
            tail.append(node - 1)
        return tail
