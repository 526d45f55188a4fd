"""The default planner's dummy-node construction, checked exactly against brute force."""

from __future__ import annotations

import fast_tsp
import numpy as np
import pytest

from labflow_planners import tsp
from labflow_planners.costs import CostModel, path_length
from labflow_planners.exact import solve_open_path
from labflow_planners.layouts import make_graph
from labflow_planners.tsp import (
    UINT16_MAX,
    TspPlanner,
    dummy_constant,
    open_path_from_tour,
    scale_to_uint16,
    with_dummy,
)


def exact_open_path(scaled: np.ndarray, c: int) -> list[int] | None:
    """Solve the augmented tour exactly (Held-Karp in fast-tsp) and cut it at the dummy."""
    tour = fast_tsp.solve_tsp_exact(with_dummy(scaled, c).tolist())
    return open_path_from_tour(tour, scaled.shape[0])


def random_symmetric(seed: int, size: int) -> np.ndarray:
    """Integer distances with no triangle inequality at all: the proof must not need it."""
    rng = np.random.default_rng(seed)
    m = rng.integers(1, 1000, (size, size))
    m = np.triu(m, 1)
    return m + m.T


@pytest.mark.parametrize("seed", range(6))
def test_dummy_node_tour_is_the_optimal_open_path_on_8_nodes(
    seed: int, random_cost, brute_force
) -> None:
    cost = random_cost(seed, 8)
    scaled, _ = scale_to_uint16(cost)
    best, _ = brute_force(scaled.astype(float))
    order = exact_open_path(scaled, dummy_constant(scaled))
    assert order is not None
    assert path_length(scaled, order) == best  # integers: exactly equal


@pytest.mark.parametrize("seed", range(6))
def test_construction_holds_without_the_triangle_inequality(seed: int, brute_force) -> None:
    scaled = random_symmetric(seed, 9)
    best, _ = brute_force(scaled.astype(float))
    for c in (dummy_constant(scaled), int(scaled.max()) + 1,
              int(path_length(scaled, list(range(8)))) + 1):  # each bound in the proof
        order = exact_open_path(scaled, c)
        assert order is not None and path_length(scaled, order) == best


def test_too_small_a_constant_breaks_the_construction(brute_force) -> None:
    # The check above can fail: with C = 0 the dummy joins any two ends, so the start need
    # not be an end of the optimal free path and the cut tour is not an open path from it.
    broken = 0
    for seed in range(10):
        scaled = random_symmetric(seed, 9)
        best, _ = brute_force(scaled.astype(float))
        order = exact_open_path(scaled, 0)
        broken += order is None or path_length(scaled, order) != best
    assert broken > 0


def test_scaling_fills_but_never_exceeds_uint16() -> None:
    cost = CostModel("mm").matrix(make_graph(2, films=35).poses)
    scaled, scale = scale_to_uint16(cost)
    c = dummy_constant(scaled)
    assert scaled.max() == UINT16_MAX - 1
    assert c <= UINT16_MAX and with_dummy(scaled, c).max() == c
    assert (scaled == scaled.T).all() and (np.diag(scaled) == 0).all()
    assert np.abs(scaled / scale - cost).max() <= 0.5 / scale + 1e-12


@pytest.mark.parametrize("seed", range(3))
def test_planner_is_exact_on_8_nodes(seed: int, random_cost, brute_force) -> None:
    cost = random_cost(20 + seed, 8)
    best, _ = brute_force(cost)
    assert path_length(cost, TspPlanner().plan(cost)) == pytest.approx(best, rel=1e-4)


def test_planner_matches_the_milp_on_a_slide() -> None:
    cost = CostModel("mm").matrix(make_graph(8, films=12).poses)  # 37 nodes: local search
    optimum = solve_open_path(cost, time_limit_s=60).length
    assert path_length(cost, TspPlanner().plan(cost)) <= optimum * 1.001



def test_budget_is_capped_for_small_graphs_and_unchanged_from_119_nodes() -> None:
    planner = TspPlanner()
    budgets = [planner.budget(n) for n in range(1, 2001)]
    assert all(a <= b for a, b in zip(budgets, budgets[1:], strict=False))  # never shrinks
    assert planner.budget(105) == pytest.approx(0.018)  # 35 x 3: inside a 30 ms plan
    assert planner.budget(118) < 0.020 * 1.18**1.5  # still capped
    assert planner.budget(30) == 0.010  # the floor
    for n in (119, 288, 1152):  # larger graphs keep 20 ms x (n / 100)^1.5
        assert planner.budget(n) == pytest.approx(0.020 * (n / 100) ** 1.5)
    assert TspPlanner(time_limit_s=0.5).budget(105) == 0.5


class FindTourSpy:
    """fast-tsp's real solver, counting its calls."""

    def __init__(self) -> None:
        self.calls, self.real = 0, fast_tsp.find_tour

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.real(*args, **kwargs)


@pytest.mark.parametrize(("cpu_per_read_s", "calls"), [(0.0, 2), (1.0, 1)])
def test_a_starved_search_runs_once_more(monkeypatch, cpu_per_read_s: float, calls: int) -> None:
    # The thread's CPU clock says how much of the budget the solver got: none (starved by a
    # busy machine) asks for a second call, a whole second of it for one call only.
    reads = iter(range(100))
    monkeypatch.setattr(tsp.time, "thread_time", lambda: next(reads) * cpu_per_read_s)
    spy = FindTourSpy()
    monkeypatch.setattr(fast_tsp, "find_tour", spy)
    cost = CostModel("mm").matrix(make_graph(3, films=10).poses)
    order = TspPlanner(time_limit_s=0.01).plan(cost)
    assert spy.calls == calls
    assert sorted(order) == list(range(30))
