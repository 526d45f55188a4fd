"""Shared helpers for the planner tests, as fixtures: small graphs and a brute-force optimum."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest

from labflow_planners.costs import path_lengths


def _random_points(seed: int, n: int, size_mm: float = 50.0) -> np.ndarray:
    """Start plus n nodes as (n + 1, 3): XY uniform over a square, yaw in [0, 44]."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, size_mm, (n + 1, 2)), rng.uniform(0, 44, n + 1)])


def _euclid(points: np.ndarray) -> np.ndarray:
    d = points[:, None, :2] - points[None, :, :2]
    return np.sqrt((d**2).sum(-1))


def _brute_force(cost: np.ndarray) -> tuple[float, list[int]]:
    """The optimal open path from node 0 over every order of the others."""
    n = cost.shape[0] - 1
    orders = np.array(list(itertools.permutations(range(n))))
    lengths = path_lengths(cost, orders)
    i = int(lengths.argmin())
    return float(lengths[i]), orders[i].tolist()


@pytest.fixture
def random_cost() -> Callable[[int, int], np.ndarray]:
    """``random_cost(seed, n)``: Euclidean costs of a start and n random nodes."""
    return lambda seed, n: _euclid(_random_points(seed, n))


@pytest.fixture
def brute_force() -> Callable[[np.ndarray], tuple[float, list[int]]]:
    return _brute_force
