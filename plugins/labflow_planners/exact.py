"""Best-known open paths for the benchmark: a proven optimum from a MILP, else long searches.

The open path from the start becomes a tour by a dummy node tied to the start by a forced edge
and to every other node at cost 0 (the path's free end returns to the start through it).
Variables are the undirected edges, each node has degree 2, and subtour cuts
x(delta(S)) >= 2 are added for every connected component of each integer solution until one
tour remains; that tour is optimal. Solved by HiGHS through ``scipy.optimize.milp`` at a
relative gap of 1e-9, far below the figures it judges (HiGHS' default, 1e-4, is not).

Where the MILP runs out of time, :func:`search_open_path` takes the best of a long fast-tsp
run and an OR-Tools guided-local-search run: good tours, but not proven ones.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse.csgraph import connected_components

from labflow_planners.costs import path_length
from labflow_planners.tsp import TspPlanner

MIP_GAP = 1e-9


@dataclass(frozen=True)
class ExactResult:
    order: list[int] | None  # None when the time limit struck first
    length: float
    rounds: int
    seconds: float


def solve_open_path(cost: np.ndarray, time_limit_s: float = 120.0) -> ExactResult:
    """The optimal open path on a symmetric ``cost`` (start first), or None past the limit."""
    t0 = time.perf_counter()
    c = np.asarray(cost, float)
    n_real = c.shape[0]
    dummy = n_real
    size = n_real + 1
    iu, ju = np.triu_indices(size, 1)
    weights = np.where(ju == dummy, 0.0, c[iu, np.minimum(ju, n_real - 1)])
    edges = len(iu)
    lower = np.zeros(edges)
    lower[(iu == 0) & (ju == dummy)] = 1.0  # the forced start-dummy edge
    incidence = sparse.csr_matrix(
        (np.ones(2 * edges), (np.concatenate([iu, ju]), np.tile(np.arange(edges), 2))),
        shape=(size, edges),
    )
    constraints = [LinearConstraint(incidence, 2.0, 2.0)]
    rounds = 0
    while True:
        left = time_limit_s - (time.perf_counter() - t0)
        if left <= 0:
            return ExactResult(None, float("nan"), rounds, time.perf_counter() - t0)
        res = milp(weights, constraints=constraints, integrality=np.ones(edges),
                   bounds=Bounds(lower, 1.0), options={"time_limit": left, "mip_rel_gap": MIP_GAP})
        rounds += 1
        if res.x is None or res.status != 0:
            return ExactResult(None, float("nan"), rounds, time.perf_counter() - t0)
        chosen = res.x > 0.5
        graph = sparse.coo_matrix((np.ones(chosen.sum()), (iu[chosen], ju[chosen])),
                                  shape=(size, size))
        count, labels = connected_components(graph, directed=False)
        if count == 1:
            order = _walk(iu[chosen], ju[chosen], size, dummy)
            return ExactResult(order, float(res.fun), rounds, time.perf_counter() - t0)
        cuts = []
        for comp in range(count):
            inside = labels == comp
            cuts.append((inside[iu] != inside[ju]).astype(float))
        constraints.append(LinearConstraint(np.array(cuts), 2.0, np.inf))


def _walk(a: np.ndarray, b: np.ndarray, size: int, dummy: int) -> list[int]:
    """Node order (0-based, start excluded) of the tour start -> ... -> dummy."""
    nbrs: list[list[int]] = [[] for _ in range(size)]
    for u, v in zip(a.tolist(), b.tolist(), strict=True):
        nbrs[u].append(v)
        nbrs[v].append(u)
    prev, cur, order = dummy, 0, []
    while True:
        nxt = nbrs[cur][0] if nbrs[cur][0] != prev else nbrs[cur][1]
        if nxt == dummy:
            return order
        order.append(nxt - 1)
        prev, cur = cur, nxt


def ortools_open_path(cost: np.ndarray, seconds: float) -> list[int]:
    """OR-Tools routing with guided local search: one vehicle from the start to a free end."""
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    size = cost.shape[0]
    dummy = size  # the vehicle's end: free (cost 0) from every node
    scale = 1e6 / max(float(cost.max()), 1e-12)  # integer arcs with six digits of resolution
    arcs = np.zeros((size + 1, size + 1), np.int64)
    arcs[:size, :size] = np.rint(cost * scale)
    manager = pywrapcp.RoutingIndexManager(size + 1, 1, [0], [dummy])
    routing = pywrapcp.RoutingModel(manager)
    arc_list = arcs.tolist()

    def transit(i: int, j: int) -> int:
        return arc_list[manager.IndexToNode(i)][manager.IndexToNode(j)]

    routing.SetArcCostEvaluatorOfAllVehicles(routing.RegisterTransitCallback(transit))
    search = pywrapcp.DefaultRoutingSearchParameters()
    search.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    search.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH)
    search.time_limit.FromMilliseconds(int(seconds * 1000))
    solution = routing.SolveWithParameters(search)
    if solution is None:
        raise RuntimeError("OR-Tools found no route")
    order, index = [], routing.Start(0)
    while not routing.IsEnd(index):
        node = manager.IndexToNode(index)
        if node:
            order.append(node - 1)
        index = solution.Value(routing.NextVar(index))
    return order


def search_open_path(cost: np.ndarray, seconds: float) -> list[int]:
    """The better of fast-tsp and OR-Tools, each given ``seconds``."""
    candidates = [TspPlanner(time_limit_s=seconds).plan(cost)]
    with contextlib.suppress(ImportError):  # OR-Tools is a benchmark extra
        candidates.append(ortools_open_path(cost, seconds))
    return min(candidates, key=lambda o: path_length(cost, o))
