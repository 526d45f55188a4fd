"""The ``plan`` pipeline stage: a :class:`FilmSet` with poses in, a :class:`Plan` out.

Every predicted pose of every film becomes a node; the start is the robot's position (from
the stage's ``motion`` device when one is bound, else the ``start`` parameter). The cost model
is the motion device's own :class:`~labflow.kinematics.MotionModel` when it exposes one as
``motion_model``, and its :class:`~labflow.kinematics.PivotArm` as ``arm`` (unless
``pivot_mm`` is set), so that planner and robot agree; otherwise the parameters decide.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from functools import partial
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from labflow.checks import PluginRef
from labflow.errors import UsageError
from labflow.geometry import Pose
from labflow.kinematics import AxisLimits, MotionModel, PivotArm
from labflow.protocols import FilmSet, Plan, Target
from labflow_planners.base import PlannerParams
from labflow_planners.command import DEFAULT_METRIC, DEFAULT_PLANNER, make_planner
from labflow_planners.costs import CostModel, Metric, path_length

_M = MotionModel()


class PlanStage:
    """Orders each film set's contact poses into a path from the robot's position."""

    class Params(PlannerParams):
        planner: Annotated[str, PluginRef("planner")] = Field(
            DEFAULT_PLANNER, description="registered planner")
        planner_params: dict[str, Any] = Field(default_factory=dict)
        metric: Metric = Field(DEFAULT_METRIC, description="plan on 'mm' or modelled 'time'")
        xy_speed: float = Field(_M.xy.speed, gt=0, description="mm/s, without a motion model")
        xy_accel: float = Field(_M.xy.accel, gt=0, description="mm/s^2")
        yaw_speed: float = Field(_M.yaw.speed, gt=0, description="deg/s")
        yaw_accel: float = Field(_M.yaw.accel, gt=0, description="deg/s^2")
        pivot_mm: float | None = Field(
            None, ge=0, description="contact arm off the yaw axis (None: the device's, if any)")
        start: tuple[float, float, float] = Field(
            (0.0, 0.0, 0.0), description="x, y, yaw when no motion device is bound")

        @model_validator(mode="after")
        def _planner_exists(self) -> PlanStage.Params:
            """So that `labflow check` catches a planner typo, not only the run."""
            try:
                make_planner(self.planner, self.planner_params)
            except (UsageError, LookupError) as exc:
                raise ValueError(str(exc)) from None
            return self

    def __init__(self, **params: Any) -> None:
        self.params = p = self.Params(**params)
        self.planner = make_planner(p.planner, p.planner_params)
        self.motion = MotionModel(xy=AxisLimits(p.xy_speed, p.xy_accel),
                                  yaw=AxisLimits(p.yaw_speed, p.yaw_accel))
        self.pivot = PivotArm(p.pivot_mm) if p.pivot_mm is not None else None

    def describe(self, graph: Any) -> str:
        return f"{self.params.planner} on {self.params.metric}"

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None,
                  emit: Callable[[Any], Awaitable[None]]) -> None:
        if inbox is None:
            raise ValueError("the plan stage needs an upstream stage that predicts poses")
        self._seed_from_recipe(ctx)
        device = ctx.devices.get("motion")
        device_arm = getattr(device, "arm", None)
        model = CostModel(
            self.params.metric,
            getattr(device, "motion_model", None) or self.motion,
            self.pivot or (device_arm if isinstance(device_arm, PivotArm) else None),
        )
        async for item in inbox:
            if not isinstance(item, FilmSet):
                await emit(item)  # not ours to plan; pass it on
                continue
            start = await device.position() if device is not None else Pose(*self.params.start)
            plan = await asyncio.to_thread(self.plan, item, start, model)
            plan.replan = partial(self.replan, model)  # for contacts added on the way
            await ctx.publish("plan", batch=item.batch, targets=plan.targets,
                              length_mm=plan.length_mm, travel_s=plan.travel_s, stage="plan")
            await emit(plan)

    def _seed_from_recipe(self, ctx: Any) -> None:
        """Stochastic planners draw from the recipe's seed unless given one: reruns agree."""
        p = self.params
        fields = getattr(type(self.planner), "Params", PlannerParams).model_fields
        if "seed" in fields and "seed" not in p.planner_params:
            seed = int(ctx.rng("planner").integers(2**31))
            self.planner = make_planner(p.planner, {**p.planner_params, "seed": seed})

    def plan(self, films: FilmSet, start: Pose, model: CostModel) -> Plan:
        """The plan for one film set (synchronous: runs on a worker thread)."""
        targets = [Target(f.id, i, pose) for f in films.films
                   for i, pose in enumerate(films.poses.get(f.id, []))]
        for t in targets:
            if not t.pose.is_finite():
                raise ValueError(f"film '{t.film}' pose {t.index} is not finite: {t.pose}")
        if not math.isfinite(start.x + start.y + start.theta_deg):
            raise ValueError(f"the robot's start position is not finite: {start}")
        t0 = time.perf_counter()
        poses = np.array([start.as_list()] + [t.pose.as_list() for t in targets])
        cost = model.matrix(poses)
        order = self.planner.plan(cost) if targets else []
        compute = time.perf_counter() - t0

        def length(metric: Metric) -> float:  # the planned-on metric's matrix is at hand
            return path_length(cost if metric == model.metric else
                               model.matrix_for(poses, metric), order)

        return Plan(
            [targets[i] for i in order], start, length_mm=length("mm"),
            travel_s=length("time"), compute_s=compute, films=films.films, batch=films.batch,
        )

    def replan(self, model: CostModel, here: Pose, targets: Sequence[Target]) -> list[Target]:
        """``targets`` in the order to visit them from ``here``, by this stage's planner and
        cost model (the measure stage re-plans the rest of a path when a contact policy adds
        contacts on the way)."""
        for t in targets:
            if not t.pose.is_finite():
                raise ValueError(f"film '{t.film}' pose {t.index} is not finite: {t.pose}")
        if not targets:
            return []
        poses = np.array([here.as_list()] + [t.pose.as_list() for t in targets])
        return [targets[i] for i in self.planner.plan(model.matrix(poses))]
