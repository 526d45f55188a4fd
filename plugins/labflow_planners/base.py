"""What every planner shares: checking the cost matrix it is given, and its size limit."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict


class PlannerParams(BaseModel):
    """Base of each planner's ``Params``: unknown keys are typos, so they are refused."""

    model_config = ConfigDict(extra="forbid")


def check_cost(cost: np.ndarray, max_nodes: int | None = None) -> np.ndarray:
    """Return ``cost`` as a float array after checking it is square, finite and non-negative.

    Raises ``ValueError`` with one line naming the problem.
    """
    c = np.asarray(cost, float)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 1:
        raise ValueError(f"cost must be a square (n+1)x(n+1) matrix, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("cost matrix holds NaN or infinite values")
    if (c < 0).any():
        raise ValueError("cost matrix holds negative values")
    n = c.shape[0] - 1
    if max_nodes is not None and n > max_nodes:
        raise ValueError(f"{n} nodes is more than this planner handles (at most {max_nodes})")
    return c


def check_symmetric(cost: np.ndarray) -> None:
    """Planners built on undirected edges (trees, matchings, TSP tours) need d_ij == d_ji."""
    if np.array_equal(cost, cost.T):  # the usual case, and a fraction of allclose's time
        return
    scale = max(float(np.abs(cost).max()), 1.0)
    if not np.allclose(cost, cost.T, rtol=0.0, atol=1e-9 * scale):
        raise ValueError("this planner needs a symmetric cost matrix (cost[i, j] == cost[j, i])")


def is_permutation(order: list[int], n: int) -> bool:
    return len(order) == n and sorted(order) == list(range(n))
