"""Cost matrices for planners, built from poses, and the lengths of open paths on them.

A planner sees only a square matrix whose row and column 0 are the start and 1..n the nodes.
Two metrics fill it:

* ``mm``: straight-line XY distance. Yaw does not enter; that is the paper's path length.
* ``time``: seconds per move from :class:`labflow.kinematics.MotionModel`, where the XY path
  and the yaw turn run together and the slowest axis sets the time.

With a :class:`labflow.kinematics.PivotArm`, both metrics use the *commanded* positions: the
contact point sits on an arm off the yaw axis, so turning moves it, and the XY the gantry
actually travels is between the commands, not between the contacts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from labflow.kinematics import MotionModel, PivotArm

Metric = Literal["mm", "time"]
METRICS: tuple[str, ...] = ("mm", "time")


@dataclass(frozen=True)
class CostModel:
    """How moves between poses are costed: the metric, the motion model and the head."""

    metric: Metric = "mm"
    motion: MotionModel = field(default_factory=MotionModel)
    pivot: PivotArm | None = None

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"unknown metric '{self.metric}' (choose from {', '.join(METRICS)})")

    def commands(self, poses: np.ndarray) -> np.ndarray:
        """The (n, 3) commanded x, y, yaw that put the contact point at each pose."""
        p = np.asarray(poses, float).reshape(-1, 3)
        return self.pivot.commands(p) if self.pivot else p

    def matrix(self, poses: np.ndarray) -> np.ndarray:
        """Pairwise costs between poses (start first) in this model's metric."""
        return self.matrix_for(poses, self.metric)

    def matrix_for(self, poses: np.ndarray, metric: Metric) -> np.ndarray:
        c = self.commands(poses)
        if metric == "time":
            return self.motion.time_matrix(c)
        return xy_distances(c)


def xy_distances(poses: np.ndarray) -> np.ndarray:
    """Euclidean distances between the XY of an (n, >=2) array (exactly symmetric)."""
    p = np.asarray(poses, float)
    # sqrt(dx^2 + dy^2) in place: within an ulp of np.hypot, at two to four times its speed.
    dx = np.subtract.outer(p[:, 0], p[:, 0])
    dy = np.subtract.outer(p[:, 1], p[:, 1])
    dx *= dx
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def path_length(cost: np.ndarray, order: Sequence[int]) -> float:
    """Cost of the open path start -> order[0] -> ... (``order`` indexes nodes 0..n-1)."""
    stops = np.concatenate([[0], np.asarray(order, int) + 1])
    return float(cost[stops[:-1], stops[1:]].sum())


def path_lengths(cost: np.ndarray, orders: np.ndarray) -> np.ndarray:
    """:func:`path_length` for each row of a (k, n) array of orders."""
    orders = np.asarray(orders, int)
    stops = np.concatenate([np.zeros((len(orders), 1), int), orders + 1], axis=1)
    return cost[stops[:, :-1], stops[:, 1:]].sum(axis=1)
