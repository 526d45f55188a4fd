"""Each planner against what it promises: a valid order, and where it is exact, the optimum."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import minimum_spanning_tree

import labflow_planners
from labflow_planners.astar import AStarPlanner
from labflow_planners.christofides import ChristofidesPlanner, min_weight_perfect_matching
from labflow_planners.costs import CostModel, path_length
from labflow_planners.exact import solve_open_path
from labflow_planners.genetic import GeneticPlanner
from labflow_planners.greedy import (
    NearestPlanner,
    NoisyDijkstraPlanner,
    greedy_path,
    greedy_walks,
)
from labflow_planners.layouts import make_graph
from labflow_planners.trees import prim

# Reduced generations keep the stochastic planners quick; the structure is what is tested.
QUICK = {"noisy-dijkstra": {"generations": 50, "seed": 1},
         "genetic": {"generations": 50, "seed": 1},
         "astar": {"max_expansions": 200}}


def make(name: str):
    return labflow_planners.planners()[name](**QUICK.get(name, {}))


@pytest.fixture(scope="module")
def slide_cost() -> np.ndarray:
    return CostModel("mm").matrix(make_graph(3, films=8, k=3).poses)


@pytest.mark.parametrize("name", sorted(labflow_planners.planners()))
def test_every_planner_returns_a_permutation(name: str, slide_cost: np.ndarray) -> None:
    planner = make(name)
    n = slide_cost.shape[0] - 1
    order = planner.plan(slide_cost)
    assert sorted(order) == list(range(n))
    for tiny in (1, 2):  # the edge cases a recipe with one or two contacts produces
        assert sorted(planner.plan(slide_cost[: tiny + 1, : tiny + 1])) == list(range(tiny))


@pytest.mark.parametrize("name", sorted(labflow_planners.planners()))
def test_no_planner_beats_the_optimum(name: str, random_cost, brute_force) -> None:
    cost = random_cost(11, 7)
    best, _ = brute_force(cost)
    assert path_length(cost, make(name).plan(cost)) >= best - 1e-9


def test_noiseless_walks_are_the_nearest_neighbour_path(random_cost) -> None:
    cost = random_cost(2, 30)
    walks = greedy_walks(cost, noise=0.0, walks=4)
    assert (walks == walks[0]).all()
    # An independent nearest-neighbour walk, one step at a time.
    here, left, expect = 0, set(range(1, 31)), []
    while left:
        here = min(left, key=lambda j: cost[here, j])
        left.remove(here)
        expect.append(here - 1)
    assert NearestPlanner().plan(cost) == expect == walks[0].tolist()


@pytest.mark.parametrize("seed", range(4))
def test_greedy_path_is_the_noiseless_walk_ties_included(seed: int) -> None:
    # Distances 1..3 on 25 nodes tie everywhere: both must take the lowest index among equals.
    rng = np.random.default_rng(seed)
    cost = rng.integers(1, 4, (26, 26)).astype(float)
    assert greedy_path(cost) == greedy_walks(cost)[0].tolist()
    asymmetric = CostModel().matrix(make_graph(seed, films=8).poses) + rng.random((25, 25))
    assert greedy_path(asymmetric) == greedy_walks(asymmetric)[0].tolist()


def test_noisy_dijkstra_keeps_its_best_walk_and_is_reproducible() -> None:
    cost = CostModel().matrix(make_graph(5, films=12).poses)
    a = NoisyDijkstraPlanner(generations=200, seed=4).plan(cost)
    assert a == NoisyDijkstraPlanner(generations=200, seed=4).plan(cost)
    # The kept walk is the one of least *true* length among those drawn: redraw and compare.
    walks = greedy_walks(cost.astype(np.float32), 0.02, 200, np.random.default_rng(4))
    lengths = [path_length(cost, w) for w in walks]
    assert len({tuple(w) for w in walks.tolist()}) > 1  # the noise does change the walks
    assert a == walks[int(np.argmin(lengths))].tolist()


def test_astar_with_room_to_finish_is_exact(random_cost, brute_force) -> None:
    for seed in range(3):
        cost = random_cost(seed, 7)
        best, _ = brute_force(cost)
        order = AStarPlanner(max_expansions=100_000).plan(cost)
        assert path_length(cost, order) == pytest.approx(best)


def test_christofides_open_path_is_within_five_thirds_of_optimal(
    random_cost, brute_force
) -> None:
    ratios = []
    for seed in range(8):
        cost = random_cost(100 + seed, 8)
        best, _ = brute_force(cost)
        ratios.append(path_length(cost, ChristofidesPlanner().plan(cost)) / best)
    assert max(ratios) <= 5 / 3 + 1e-9


def test_matching_is_the_minimum_perfect_matching(random_cost) -> None:
    cost = random_cost(7, 5)  # six points
    pairs = min_weight_perfect_matching(cost)
    assert sorted(v for p in pairs for v in p) == list(range(6))

    def all_matchings(rest):
        if not rest:
            yield []
            return
        a = rest[0]
        for b in rest[1:]:
            for m in all_matchings([v for v in rest if v not in (a, b)]):
                yield [(a, b), *m]

    best = min(sum(cost[a, b] for a, b in m) for m in all_matchings(list(range(6))))
    assert sum(cost[a, b] for a, b in pairs) == pytest.approx(best)


def test_prim_matches_scipy_mst_weight(random_cost) -> None:
    cost = random_cost(9, 40)
    parent, weight = prim(cost)
    assert weight == pytest.approx(minimum_spanning_tree(cost).sum())
    assert (parent == -1).sum() == 1
    assert weight == pytest.approx(sum(cost[v, p] for v, p in enumerate(parent) if p >= 0))


def test_genetic_improves_on_its_random_start() -> None:
    cost = CostModel().matrix(make_graph(1, films=10).poses)
    rng = np.random.default_rng(0)
    random_len = np.median([path_length(cost, rng.permutation(30)) for _ in range(50)])
    ga = GeneticPlanner(generations=300, seed=0).plan(cost)
    assert path_length(cost, ga) < 0.8 * random_len


def test_milp_best_known_is_the_brute_force_optimum(random_cost, brute_force) -> None:
    for seed in range(3):
        cost = random_cost(40 + seed, 8)
        best, _ = brute_force(cost)
        result = solve_open_path(cost, time_limit_s=30)
        assert result.length == pytest.approx(best)
        assert path_length(cost, result.order) == pytest.approx(best)


def test_planners_refuse_bad_matrices() -> None:
    planner = make("tsp")
    with pytest.raises(ValueError, match="square"):
        planner.plan(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="NaN"):
        planner.plan(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="symmetric"):
        planner.plan(np.array([[0, 1, 2], [5, 0, 1], [2, 1, 0]], float))
