"""``labflow plan``: order a graph's nodes into a path from its start (DESIGN.md section 5)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labflow.errors import UsageError, first_problem
from labflow.kinematics import AxisLimits, MotionModel, PivotArm
from labflow_planners.costs import METRICS, CostModel, path_length
from labflow_planners.graph import Graph, load_graph

DEFAULT_PLANNER = "tsp"
DEFAULT_METRIC = "time"


@dataclass(frozen=True)
class PlanResult:
    order: list[int]
    length_mm: float
    travel_s: float
    seconds: float

    def as_json(self) -> dict[str, Any]:
        return {"order": self.order, "length_mm": self.length_mm, "travel_s": self.travel_s,
                "seconds": self.seconds}


def make_planner(name: str, params: dict[str, Any] | None = None) -> Any:
    """A registered planner by name, its params checked by its ``Params`` model."""
    from pydantic import ValidationError

    from labflow.plugins import get_registry

    factory = get_registry().get("planner", name)
    params = params or {}
    model = getattr(factory, "Params", None)
    try:
        if model is not None:
            model.model_validate(params)  # names the bad key, unlike a TypeError
        return factory(**params)
    except ValidationError as exc:
        raise UsageError(f"planner '{name}': {first_problem(exc, where='params')}") from None
    except TypeError as exc:
        raise UsageError(f"planner '{name}': {exc}") from None


def plan_graph(graph: Graph, planner: Any, model: CostModel, name: str = "planner") -> PlanResult:
    """Plan ``graph`` on ``model``'s metric; report its XY length and modelled travel time."""
    max_nodes = getattr(planner, "max_nodes", None)
    n = len(graph.nodes)
    if max_nodes is not None and n > max_nodes:
        raise UsageError(f"{n} nodes is more than planner '{name}' handles (at most {max_nodes})")
    t0 = time.perf_counter()
    cost = model.matrix(graph.poses)
    try:
        order = [int(i) for i in planner.plan(cost)]
    except ValueError as exc:
        raise UsageError(f"planner '{name}': {exc}") from None
    seconds = time.perf_counter() - t0
    if sorted(order) != list(range(n)):
        raise UsageError(f"planner '{name}' returned an order that does not visit each node once")
    length = path_length(model.matrix_for(graph.poses, "mm"), order)
    travel = path_length(model.matrix_for(graph.poses, "time"), order)
    return PlanResult(order, length, travel, seconds)


def add_motion_options(parser: argparse.ArgumentParser, metric: bool = True) -> None:
    """Options for the cost model, shared by ``plan`` and the benchmark."""
    m = MotionModel()
    if metric:
        parser.add_argument("--metric", choices=METRICS, default=DEFAULT_METRIC,
                            help=f"plan on XY millimetres or modelled seconds (default "
                                 f"{DEFAULT_METRIC})")
    parser.add_argument("--xy-speed", type=float, default=m.xy.speed, metavar="MM_S")
    parser.add_argument("--xy-accel", type=float, default=m.xy.accel, metavar="MM_S2")
    parser.add_argument("--yaw-speed", type=float, default=m.yaw.speed, metavar="DEG_S")
    parser.add_argument("--yaw-accel", type=float, default=m.yaw.accel, metavar="DEG_S2")
    parser.add_argument("--pivot-mm", type=float, default=None, metavar="R0",
                        help="contact point on an arm R0 from the yaw axis: cost the XY "
                             "between commanded positions (default: no arm)")


def cost_model(args: argparse.Namespace) -> CostModel:
    try:
        motion = MotionModel(xy=AxisLimits(args.xy_speed, args.xy_accel),
                             yaw=AxisLimits(args.yaw_speed, args.yaw_accel))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.pivot_mm is not None and not (np.isfinite(args.pivot_mm) and args.pivot_mm >= 0):
        raise UsageError(f"--pivot-mm must be a length >= 0, got {args.pivot_mm}")
    pivot = PivotArm(args.pivot_mm) if args.pivot_mm else None
    return CostModel(args.metric, motion, pivot)


def parse_params(items: list[str]) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--param expects KEY=VALUE, got '{item}'")
        try:
            params[key] = json.loads(raw)
        except json.JSONDecodeError:
            params[key] = raw
    return params


class PlanCommand:
    help = "order contact poses into a path from the start (GRAPH.json -> PLAN.json)"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--planner", default=DEFAULT_PLANNER,
                            help=f"registered planner (default {DEFAULT_PLANNER})")
        parser.add_argument("--input", required=True, metavar="GRAPH.json")
        parser.add_argument("--out", required=True, metavar="PLAN.json")
        parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                            help="planner parameter, e.g. generations=200 (repeatable)")
        add_motion_options(parser)

    def run(self, args: argparse.Namespace) -> int:
        graph = load_graph(args.input)
        model = cost_model(args)
        planner = make_planner(args.planner, parse_params(args.param))
        result = plan_graph(graph, planner, model, args.planner)
        out = Path(args.out)
        try:
            out.write_text(json.dumps(result.as_json()) + "\n", encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"{out}: cannot write plan: {exc.strerror}") from None
        print(f"{args.planner} on {args.metric}: {len(result.order)} nodes, "
              f"{result.length_mm:.1f} mm, {result.travel_s:.2f} s travel, "
              f"planned in {result.seconds * 1000:.1f} ms -> {out}")
        return 0
