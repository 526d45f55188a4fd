"""Greedy planners: nearest-unvisited (the paper's "Dijkstra") and the paper's noisy Dijkstra.

The paper's "Dijkstra" grows one path from the start, always stepping to the nearest unvisited
node; it is open by nature (it never returns). Noisy Dijkstra runs that greedy walk many times
on edge lengths perturbed by eps_ij ~ U(-alpha d_ij, +alpha d_ij) and keeps the walk whose
*true* length is shortest. All generations walk in lock-step here, one numpy step per node.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from labflow_planners.base import PlannerParams, check_cost
from labflow_planners.costs import path_lengths


def greedy_walks(cost: np.ndarray, noise: float = 0.0, walks: int = 1,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """``walks`` greedy open paths from the start as a (walks, n) array of node indices.

    With ``noise`` > 0 each edge looked at is scaled by (1 + u), u ~ U(-noise, +noise). A walk
    looks at an undirected edge at most once (from whichever end it reaches first), so fresh
    noise per look is the same as one symmetric noise matrix per walk, drawn up front.
    """
    n = cost.shape[0] - 1
    rng = rng or np.random.default_rng()
    rows = np.arange(walks)
    visited = np.zeros((walks, n + 1), bool)
    visited[:, 0] = True
    current = np.zeros(walks, int)
    orders = np.empty((walks, n), int)
    for step in range(n):
        seen = cost[current]  # (walks, n + 1)
        if noise:
            u = rng.random(seen.shape, dtype=np.float32)
            seen = seen * (1.0 - noise + (2.0 * noise) * u)
        seen = np.where(visited, np.inf, seen)
        current = seen.argmin(axis=1)
        visited[rows, current] = True
        orders[:, step] = current - 1
    return orders


def greedy_path(cost: np.ndarray) -> list[int]:
    """The one noiseless greedy walk, as :func:`greedy_walks` gives it (same ties), but in
    a tenth of the time: one row's argmin per step on a copy whose visited columns are inf."""
    left = np.array(cost, float)  # a private copy, so visited columns can be blanked
    left[:, 0] = np.inf
    current, order = 0, []
    for _ in range(left.shape[0] - 1):
        current = int(left[current].argmin())
        left[:, current] = np.inf
        order.append(current - 1)
    return order


class NearestPlanner:
    """Step to the nearest unvisited node until none is left (the paper's "Dijkstra")."""

    class Params(PlannerParams):
        pass

    max_nodes = 20_000

    def plan(self, cost: np.ndarray) -> list[int]:
        return greedy_path(check_cost(cost, self.max_nodes))


class NoisyDijkstraPlanner:
    """The paper's planner: the best of ``generations`` greedy walks on noisy edge lengths."""

    class Params(PlannerParams):
        generations: int = Field(1000, ge=1, description="noisy greedy walks to try")
        alpha: float = Field(0.02, ge=0.0, lt=1.0, description="relative edge-length noise")
        seed: int | None = Field(None, description="random seed (None: fresh each plan)")

    max_nodes = 5_000

    def __init__(self, generations: int = 1000, alpha: float = 0.02, seed: int | None = None,
                 batch: int = 250) -> None:
        self.params = self.Params(generations=generations, alpha=alpha, seed=seed)
        self.batch = batch  # walks per lock-step batch, to bound memory on large graphs

    def plan(self, cost: np.ndarray) -> list[int]:
        c = check_cost(cost, self.max_nodes)
        p = self.params
        rng = np.random.default_rng(p.seed)
        # float32 halves the memory traffic of the per-step (walks, n) arrays; lengths are
        # judged on the float64 matrix.
        c32 = c.astype(np.float32)
        best, best_len = None, np.inf
        left = p.generations
        while left > 0:
            k = min(left, self.batch)
            orders = greedy_walks(c32, p.alpha, k, rng)
            lengths = path_lengths(c, orders)
            i = int(lengths.argmin())
            if lengths[i] < best_len:
                best, best_len = orders[i], lengths[i]
            left -= k
        return best.tolist()
