"""The default planner: fast-tsp (MIT, Rust local search) on the open path via a dummy node.

fast-tsp solves closed tours on symmetric integer distances of at most 65535, so each
instance is rescaled to that range and the open path is turned into a tour.

The dummy-node construction, and why it is exact
------------------------------------------------
Let D be the scaled, rounded, symmetric (n+1)x(n+1) matrix of the start (0) and the nodes.
Add a dummy node z with d(z, 0) = 0 and d(z, v) = C for every node v >= 1.

* A tour that uses the edge z-0 is z, 0, v1, ..., vn, z: its cost is P + C, where P is the
  cost of the open path 0, v1, ..., vn. So among such tours the cheapest is the optimal open
  path, P* + C, and every open path maps to one (and back, by dropping z).
* A tour that does not use z-0 enters and leaves z through two nodes a, b >= 1, costing
  2C + Q, where Q >= 0 is a Hamiltonian path from a to b over the other nodes, start included.
  It can never beat the best tour through z-0 when C is large enough, by either of two bounds:

  (a) C > P* (for instance C = G + 1, with G the cost of any open path, such as the greedy
      one, in the same scaled units, since G >= P*): then 2C + Q >= 2C > C + P*.
  (b) C > max(D): write Q's path as a ... s ... b with s the start and s' the node after s.
      Reversing the part a ... s and jumping from a to s' gives an open path from s of cost
      Q - D(s, s') + D(a, s') <= Q + max(D), so P* <= Q + max(D), and
      2C + Q >= 2C + P* - max(D) > C + P*.

  Neither bound needs the triangle inequality, so rounding cannot break them. We use
  C = min(G, max(D)) + 1: the smaller C leaves more of the 65535 range to the real distances
  (max(D) is one long hop, G a whole path, so (b) usually wins by several times).

Hence every optimal tour of the augmented matrix uses z-0, and cutting it there gives an
optimal open path on D. A heuristic tour that avoided z-0 would cost over P* + C; we still
guard against it and keep the better of the solver's path and the greedy one.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from labflow_planners.base import PlannerParams, check_cost, check_symmetric
from labflow_planners.costs import path_length
from labflow_planners.greedy import greedy_path

UINT16_MAX = 65535


def scale_to_uint16(cost: np.ndarray) -> tuple[np.ndarray, float]:
    """Integer distances whose largest is UINT16_MAX - 1 (leaving room for C), and the scale."""
    top = float(cost.max())
    scale = (UINT16_MAX - 1) / top if top > 0 else 1.0
    scaled = np.rint(cost * scale).astype(np.int64)
    # The solvers need d_ij == d_ji exactly; symmetrise after rounding so ties cannot differ.
    scaled = np.minimum(scaled, scaled.T)
    np.fill_diagonal(scaled, 0)
    return scaled, scale


def dummy_constant(scaled: np.ndarray, path: list[int] | None = None) -> int:
    """C for the dummy node: one more than the smaller of an open path's cost and the longest
    hop. Any path bounds P* from above; the greedy one on ``scaled`` is used unless given."""
    g = int(round(path_length(scaled, greedy_path(scaled) if path is None else path)))
    return min(g, int(scaled.max())) + 1


def with_dummy(scaled: np.ndarray, c: int) -> np.ndarray:
    """The (n+2)-square tour matrix: the nodes, then the dummy tied to start (0) and at C to all."""
    if max(c, int(scaled.max())) > UINT16_MAX:
        raise ValueError(f"dummy constant {c} exceeds fast-tsp's limit of {UINT16_MAX}")
    size = scaled.shape[0]
    tour = np.zeros((size + 1, size + 1), np.uint16)  # fast-tsp reads integer arrays as they are
    tour[:size, :size] = scaled
    tour[size, 1:size] = tour[1:size, size] = c
    return tour


def open_path_from_tour(tour: list[int], dummy: int) -> list[int] | None:
    """Node order (0-based) of the tour cut at the dummy-start edge, or None if it lacks it."""
    k = tour.index(dummy)
    ring = tour[k:] + tour[:k]  # dummy first
    if ring[1] != 0:
        ring = [ring[0], *ring[:0:-1]]  # the other direction round the ring
    if ring[1] != 0:
        return None
    return [v - 1 for v in ring[2:]]


# The budget: 20 ms x (n / 100)^1.5, at least 10 ms, and for small graphs at most
# 18 ms x (n / 105)^3. The cap meets the main curve at 119 nodes, so larger graphs keep it.
BUDGET_S, BUDGET_FLOOR_S = 0.020, 0.010
SMALL_BUDGET_S, SMALL_NODES = 0.018, 105
# fast-tsp's budget is wall-clock time. On a busy machine the thread can be off the CPU for
# nearly all of it, and the solver then returns little more than its starting tour: a call
# that got less than this share of its budget in CPU time is run once more.
STARVED_SHARE = 0.1


class TspPlanner:
    """Near-optimal open paths from fast-tsp's local search (exact up to 18 nodes)."""

    class Params(PlannerParams):
        time_limit_s: float | None = Field(
            None, gt=0, description="solver budget per plan; None: 20 ms x (n / 100)^1.5, "
            "at least 10 ms, at most 18 ms x (n / 105)^3")

    max_nodes = 5_000

    def __init__(self, time_limit_s: float | None = None) -> None:
        self.params = self.Params(time_limit_s=time_limit_s)

    def budget(self, n: int) -> float:
        """Seconds of search. Local search needs more than linear time to settle as n grows
        (~0.8 s for 384 x 3), but on 35 x 3 it gains little past 15 ms of CPU
        (docs/benchmarks.md), so small graphs are capped: 18 ms at 35 x 3, which leaves a
        plan room within 30 ms for a busy machine's delays."""
        if self.params.time_limit_s:
            return self.params.time_limit_s
        grown = BUDGET_S * (n / 100) ** 1.5
        capped = SMALL_BUDGET_S * (n / SMALL_NODES) ** 3
        return max(BUDGET_FLOOR_S, min(grown, capped))

    def plan(self, cost: np.ndarray) -> list[int]:
        c = check_cost(cost, self.max_nodes)
        check_symmetric(c)
        n = c.shape[0] - 1
        if n <= 2:
            return _best_small(c)
        scaled, _ = scale_to_uint16(c)  # which also evens out the tolerated asymmetry
        greedy = greedy_path(c)  # the fallback, and its scaled cost bounds C
        tour_matrix = with_dummy(scaled, dummy_constant(scaled, greedy))
        orders = [*self.search(tour_matrix, self.budget(n)), greedy]
        return min(orders, key=lambda o: path_length(c, o))  # the first wins a tie

    def search(self, tour_matrix: np.ndarray, budget_s: float) -> list[list[int]]:
        """The open paths of fast-tsp's tours: one, or two if the first call was starved."""
        import fast_tsp

        dummy = tour_matrix.shape[0] - 1
        found = []
        for _ in range(2):
            cpu = time.thread_time()
            tour = fast_tsp.find_tour(tour_matrix, budget_s, 1, "auto", True)
            order = open_path_from_tour(tour, dummy)
            if order is not None:
                found.append(order)
            if time.thread_time() - cpu >= STARVED_SHARE * budget_s:
                break
        return found


def _best_small(c: np.ndarray) -> list[int]:
    """Up to two nodes, tried both ways."""
    n = c.shape[0] - 1
    orders = [list(range(n)), list(range(n))[::-1]]
    return min(orders, key=lambda o: path_length(c, o))
