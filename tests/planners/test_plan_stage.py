"""The ``plan`` pipeline stage: FilmSet with poses in, Plan out."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from labflow.geometry import PolygonRegion, Pose
from labflow.kinematics import AxisLimits, MotionModel, PivotArm
from labflow.protocols import Film, FilmSet, Plan
from labflow_planners.costs import CostModel, path_length
from labflow_planners.layouts import make_graph
from labflow_planners.stage import PlanStage


class Ctx:
    """What the engine hands a stage, reduced to what this stage uses."""

    def __init__(self, devices: dict[str, Any] | None = None) -> None:
        self.devices = devices or {}
        self.events: list[tuple[str, dict]] = []

    def rng(self, salt: str = "") -> np.random.Generator:
        return np.random.default_rng(list(f"7:plan:{salt}".encode()))

    async def publish(self, kind: str, **data: Any) -> None:
        self.events.append((kind, data))


class Motion:
    def __init__(self, where: Pose, model: MotionModel, arm: PivotArm | None = None) -> None:
        self.where, self.motion_model = where, model
        if arm is not None:
            self.arm = arm

    async def position(self) -> Pose:
        return self.where


def film_set(films: int = 4, k: int = 3, batch: str = "b1") -> FilmSet:
    g = make_graph(21, films=films, k=k)
    square = np.array([[-4, -4], [4, -4], [4, 4], [-4, 4]], float)
    out, poses = [], {}
    for f in range(films):
        rows = g.nodes[f * k:(f + 1) * k]
        c = rows[:, :2].mean(axis=0)
        out.append(Film(f"F{f}", PolygonRegion(square + c), (float(c[0]), float(c[1]))))
        poses[f"F{f}"] = [Pose(*r) for r in rows]
    return FilmSet(out, poses=poses, batch=batch)


def run_stage(stage: PlanStage, ctx: Ctx, items: list[Any]) -> list[Any]:
    out: list[Any] = []

    async def inbox():
        for item in items:
            yield item

    async def emit(item: Any) -> None:
        out.append(item)

    asyncio.run(stage.run(ctx, inbox(), emit))
    return out


def test_stage_plans_every_pose_once_and_passes_other_items_on() -> None:
    fs = film_set()
    out = run_stage(PlanStage(metric="mm", start=(1.0, 2.0, 0.0)), Ctx(), ["other", fs])
    assert out[0] == "other"
    plan = out[1]
    assert isinstance(plan, Plan) and plan.batch == "b1" and plan.films == fs.films
    assert sorted((t.film, t.index) for t in plan.targets) == sorted(
        (f, i) for f, ps in fs.poses.items() for i in range(len(ps)))
    for t in plan.targets:
        assert fs.poses[t.film][t.index] == t.pose
    assert plan.start == Pose(1.0, 2.0, 0.0)
    poses = np.array([plan.start.as_list()] + [t.pose.as_list() for t in plan.targets])
    in_order = list(range(len(plan.targets)))
    assert plan.length_mm == pytest.approx(path_length(CostModel("mm").matrix(poses), in_order))


def test_stage_uses_the_motion_devices_position_and_model() -> None:
    slow = MotionModel(xy=AxisLimits(20.0, 100.0), yaw=AxisLimits(10.0, 50.0))
    device = Motion(Pose(5.0, 5.0, 30.0), slow)
    plan = run_stage(PlanStage(), Ctx({"motion": device}), [film_set()])[0]
    assert plan.start == device.where
    stops = [plan.start] + [t.pose for t in plan.targets]
    expect = sum(slow.move_time(a, b) for a, b in zip(stops, stops[1:], strict=False))
    assert plan.travel_s == pytest.approx(expect)


def test_stage_costs_the_commanded_moves_of_the_devices_arm() -> None:
    arm = PivotArm(25.0)
    device = Motion(Pose(5.0, 5.0, 0.0), MotionModel(), arm)
    plan = run_stage(PlanStage(), Ctx({"motion": device}), [film_set()])[0]
    stops = [arm.command_for(p) for p in [plan.start] + [t.pose for t in plan.targets]]
    expect = sum(MotionModel().move_time(a, b) for a, b in zip(stops, stops[1:], strict=False))
    assert plan.travel_s == pytest.approx(expect)
    # pivot_mm set in the recipe wins over the device's arm (0: commands are the contacts).
    plan = run_stage(PlanStage(pivot_mm=0.0), Ctx({"motion": device}), [film_set()])[0]
    stops = [plan.start] + [t.pose for t in plan.targets]
    expect = sum(MotionModel().move_time(a, b) for a, b in zip(stops, stops[1:], strict=False))
    assert plan.travel_s == pytest.approx(expect)


def test_stage_is_reproducible_for_stochastic_planners() -> None:
    def once() -> list:
        stage = PlanStage(planner="noisy-dijkstra", planner_params={"generations": 30})
        return run_stage(stage, Ctx(), [film_set(6)])[0].targets

    assert once() == once()


def test_stage_rejects_bad_settings_and_poses() -> None:
    with pytest.raises(ValueError, match="unknown planner"):
        PlanStage(planner="nope")
    with pytest.raises(ValueError):
        PlanStage(metric="furlongs")
    fs = film_set(2)
    fs.poses["F0"][1] = Pose(float("nan"), 0.0, 0.0)
    with pytest.raises(ValueError, match="film 'F0' pose 1 is not finite"):
        run_stage(PlanStage(), Ctx(), [fs])


def test_films_without_poses_give_an_empty_plan() -> None:
    fs = film_set(2)
    fs.poses = {}
    plan = run_stage(PlanStage(), Ctx(), [fs])[0]
    assert plan.targets == [] and plan.length_mm == 0.0
