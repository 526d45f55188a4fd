"""Path planners for contact poses: open-path TSP.

Planners (``plan(cost) -> order``): ``tsp`` (the default: fast-tsp through a dummy node),
and the paper's five for comparison: ``nearest``, ``noisy-dijkstra``, ``christofides``,
``genetic``, ``astar``. Also the ``plan`` pipeline stage, the ``labflow plan`` command and
``labflow bench planners``. See docs/planners.md.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


def planners() -> dict[str, Any]:
    from labflow_planners.astar import AStarPlanner
    from labflow_planners.christofides import ChristofidesPlanner
    from labflow_planners.genetic import GeneticPlanner
    from labflow_planners.greedy import NearestPlanner, NoisyDijkstraPlanner
    from labflow_planners.tsp import TspPlanner

    return {
        "tsp": TspPlanner,
        "nearest": NearestPlanner,
        "noisy-dijkstra": NoisyDijkstraPlanner,
        "christofides": ChristofidesPlanner,
        "genetic": GeneticPlanner,
        "astar": AStarPlanner,
    }


@hookimpl
def labflow_register_planners() -> dict[str, Any]:
    return planners()


@hookimpl
def labflow_register_stages() -> dict[str, Any]:
    from labflow_planners.stage import PlanStage

    return {"plan": PlanStage}


@hookimpl
def labflow_register_commands() -> dict[str, Any]:
    from labflow_planners.command import PlanCommand

    return {"plan": PlanCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict[str, Any]:
    from labflow_planners.bench import benchmarks

    return benchmarks()
