"""The cost metrics against the motion model they must agree with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow.kinematics import AxisLimits, MotionModel, PivotArm
from labflow_planners.costs import CostModel, path_length
from labflow_planners.layouts import make_graph


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    return make_graph(6, films=5).poses


def test_time_metric_is_the_motion_models_move_time(poses: np.ndarray) -> None:
    motion = MotionModel(xy=AxisLimits(80.0, 400.0), yaw=AxisLimits(60.0, 200.0))
    m = CostModel("time", motion).matrix(poses)
    p = [Pose(*row) for row in poses]
    expect = np.array([[motion.move_time(a, b) for b in p] for a in p])
    assert m == pytest.approx(expect, abs=1e-12)
    assert np.array_equal(m, m.T)  # fast-tsp needs d_ij == d_ji exactly


def test_time_metric_with_a_pivot_costs_the_commanded_moves(poses: np.ndarray) -> None:
    arm = PivotArm(15.0)
    motion = MotionModel()
    m = CostModel("time", motion, arm).matrix(poses)
    cmd = [arm.command_for(Pose(*row)) for row in poses]
    expect = np.array([[motion.move_time(a, b) for b in cmd] for a in cmd])
    assert m == pytest.approx(expect, abs=1e-12)
    assert np.array_equal(m, m.T)
    # Commanding a pose really lands the contact there, so these are the robot's moves.
    back = arm.contact_for(cmd[1])
    assert (back.x, back.y) == pytest.approx(tuple(poses[1, :2]))


def test_slowest_axis_sets_the_time() -> None:
    """Hand-worked trapezoids at the default limits (XY 100 mm/s, 500 mm/s^2; yaw 90, 360)."""
    model = CostModel("time")
    # 50 mm, no turn: cruises (ramp distance 20 mm), 50/100 + 100/500 = 0.7 s.
    # 1 mm with a 44 deg turn: the yaw cruises too, 44/90 + 90/360 s, which beats XY's
    # triangle 2 sqrt(1/500) s.
    # 3 mm with a 2 deg turn: both triangles; XY 2 sqrt(3/500) > yaw 2 sqrt(2/360).
    m = model.matrix(np.array([[0, 0, 0], [50, 0, 0], [0, 1, 44], [3, 0, 2]], float))
    assert m[0, 1] == pytest.approx(0.7)
    assert m[0, 2] == pytest.approx(44 / 90 + 90 / 360)
    assert m[0, 3] == pytest.approx(2 * math.sqrt(3 / 500))


def test_mm_metric_is_xy_only_unless_there_is_an_arm() -> None:
    poses = np.array([[0, 0, 0], [3, 4, 40]], float)
    assert CostModel("mm").matrix(poses)[0, 1] == pytest.approx(5.0)
    arm = PivotArm(10.0)
    a, b = (arm.command_for(Pose(*p)) for p in poses)
    assert CostModel("mm", pivot=arm).matrix(poses)[0, 1] == pytest.approx(
        math.hypot(b.x - a.x, b.y - a.y))


def test_path_length_counts_from_the_start() -> None:
    cost = np.array([[0, 1, 5], [1, 0, 2], [5, 2, 0]], float)
    assert path_length(cost, [0, 1]) == 3.0
    assert path_length(cost, [1, 0]) == 7.0
