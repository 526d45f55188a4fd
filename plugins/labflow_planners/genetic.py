"""A genetic algorithm with the paper's settings: 1,000 generations, 10 individuals, 80% mutation.

The paper used scikit-opt's TSP GA; this follows the same scheme, written here: a chromosome
is the node order (the start is fixed in front, and the path is left open, so fitness is the
open path's length); parents are picked by 3-way tournaments; children come from order
crossover; each child is mutated with probability ``mutation`` by reversing a random segment
(a 2-opt move); and parents and children compete together for the next generation's places.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from labflow_planners.base import PlannerParams, check_cost
from labflow_planners.costs import path_lengths

TOURNAMENT = 3


def order_crossover(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Keep a random slice of ``a`` in place; fill the rest with ``b``'s genes in b's order."""
    n = len(a)
    i, j = np.sort(rng.choice(n + 1, 2, replace=False))
    kept = np.zeros(n, bool)
    kept[a[i:j]] = True
    rest = b[~kept[b]]
    return np.concatenate([rest[:i], a[i:j], rest[i:]])


def reverse_segment(order: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    i, j = np.sort(rng.choice(len(order) + 1, 2, replace=False))
    out = order.copy()
    out[i:j] = out[i:j][::-1]
    return out


class GeneticPlanner:
    """Evolves node orders; returns the shortest open path seen."""

    class Params(PlannerParams):
        generations: int = Field(1000, ge=1)
        population: int = Field(10, ge=2)
        mutation: float = Field(0.8, ge=0.0, le=1.0, description="chance a child is mutated")
        seed: int | None = None

    max_nodes = 5_000

    def __init__(self, generations: int = 1000, population: int = 10, mutation: float = 0.8,
                 seed: int | None = None) -> None:
        self.params = self.Params(generations=generations, population=population,
                                  mutation=mutation, seed=seed)

    def plan(self, cost: np.ndarray) -> list[int]:
        c = check_cost(cost, self.max_nodes)
        n = c.shape[0] - 1
        if n < 2:
            return list(range(n))
        p = self.params
        rng = np.random.default_rng(p.seed)
        pop = np.array([rng.permutation(n) for _ in range(p.population)])
        fit = path_lengths(c, pop)
        for _ in range(p.generations):
            contenders = rng.integers(0, p.population, (2 * p.population, TOURNAMENT))
            winners = contenders[np.arange(len(contenders)), fit[contenders].argmin(axis=1)]
            children = np.empty_like(pop)
            for k in range(p.population):
                child = order_crossover(pop[winners[2 * k]], pop[winners[2 * k + 1]], rng)
                if rng.random() < p.mutation:
                    child = reverse_segment(child, rng)
                children[k] = child
            merged = np.concatenate([pop, children])
            merged_fit = np.concatenate([fit, path_lengths(c, children)])
            keep = np.argsort(merged_fit, kind="stable")[: p.population]
            pop, fit = merged[keep], merged_fit[keep]
        return pop[0].tolist()
