"""Throughput under the hardware timing model: the paper's procedure against labflow's.

Both procedures measure the same contact poses on the same simulated slide, through the full
stack (the engine, the Marlin, Keithley and LED drivers on their real transports, the
``fourpoint`` effector), on simulated time, so the figures are modelled device seconds:

* **paper**: strictly sequential. A noisy-Dijkstra path on XY millimetres, whose compute time
  (host seconds, measured here) stalls the robot before the first move; point-by-point sweeps
  (one round trip per reading); the LED-off decay waited out in contact before lifting.
* **labflow**: the default recipe's choices. The default planner on modelled travel time;
  buffered sweeps; the LED-off decay overlapping the lift and the next move.

A contact's time splits into **physics** (80 readings x (source delay + integration), plus
the LED on-settle: nothing can shorten these without changing the measurement) and
**overhead** (everything else). docs/simulator.md lists the timing model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labflow.geometry import DEFAULT_RULES, Pose, check_contacts

R0_MM = 25.0  # the simulated head's pivot arm (labflow_sim.config.HeadConfig)

@dataclass(frozen=True)
class Procedure:
    name: str
    planner: str
    planner_params: dict[str, Any]
    metric: str
    sweep: str
    led_decay: str


def procedures() -> dict[str, Procedure]:
    from labflow_planners.command import DEFAULT_METRIC, DEFAULT_PLANNER

    return {
        "paper": Procedure("paper", "noisy-dijkstra", {"seed": 0}, "mm", "point", "in_contact"),
        "labflow": Procedure("labflow", DEFAULT_PLANNER, {}, DEFAULT_METRIC, "buffered",
                             "overlapped"),
    }


@dataclass
class Result:
    """One procedure's run: modelled seconds, and the effector's phase times per contact."""

    procedure: Procedure
    contacts: int
    valid: int
    sim_s: float  # the run's modelled duration (opening, homing and every contact)
    plan_s: float  # host seconds computing the path (a stall before the first move)
    history: list[dict[str, float]] = field(default_factory=list)

    @property
    def total_s(self) -> float:
        return self.sim_s + self.plan_s

    @property
    def per_contact_s(self) -> float:
        return self.total_s / self.contacts

    @property
    def per_hour(self) -> float:
        return 3600.0 * self.contacts / self.total_s


def physics_s(points: int = 40) -> float:
    """The irreducible seconds of one contact under the timing model, from the defaults."""
    from labflow_keithley.driver import AUTOZERO_FACTOR, KeithleyParams
    from labflow_leds.board import LedParams
    from labflow_sim.keithley import KeithleyConfig

    meter = KeithleyParams.model_fields
    integration = (AUTOZERO_FACTOR * meter["nplc"].default / 60.0
                   + KeithleyConfig().reading_overhead_s)
    reading = meter["source_delay_s"].default + integration
    return 2 * points * reading + LedParams.model_fields["settle_s"].default


def contact_poses(seed: int, k: int = 3, films: int | None = None) -> list[tuple[str, Pose]]:
    """Up to ``k`` valid, parallel contacts per film, placed about its centroid.

    The same poses feed both procedures, so only the procedure differs. A film too small for
    ``k`` takes as many as fit (the default predictor does the same).
    """
    from labflow_sim.slide import Slide

    out: list[tuple[str, Pose]] = []
    for film in Slide.generate(seed=seed).film_set().films[:films]:
        cx, cy = film.centroid
        for n in range(k, 0, -1):
            poses = _fit(film.region, cx, cy, n)
            if poses:
                out += [(film.id, p) for p in poses]
                break
    return out


def _fit(region: Any, cx: float, cy: float, n: int) -> list[Pose] | None:
    for yaw in (0.0, 20.0, 40.0, 10.0, 30.0):
        t = math.radians(yaw)
        normal = (-math.sin(t), math.cos(t))  # across the contact line
        for gap in (1.2, 1.0, 0.8, 0.6):
            offsets = (np.arange(n) - (n - 1) / 2) * gap
            poses = [Pose(cx + o * normal[0], cy + o * normal[1], yaw) for o in offsets]
            if all(check_contacts(poses, region, DEFAULT_RULES)):
                return poses
    return None


def plan(proc: Procedure, targets: list[tuple[str, Pose]]) -> tuple[list[int], float]:
    """The procedure's visiting order from the homed robot, and its compute seconds."""
    from labflow.kinematics import MotionModel, PivotArm
    from labflow_planners.command import make_planner
    from labflow_planners.costs import CostModel

    arm = PivotArm(R0_MM)
    start = arm.contact_for(Pose(0.0, 0.0, 0.0))  # where homing leaves the contact point
    poses = np.array([start.as_list()] + [p.as_list() for _, p in targets])
    model = CostModel(proc.metric, MotionModel(), arm)  # type: ignore[arg-type]
    planner = make_planner(proc.planner, proc.planner_params)
    t0 = time.perf_counter()
    order = planner.plan(model.matrix(poses))
    return list(order), time.perf_counter() - t0


def run_procedure(proc: Procedure, targets: list[tuple[str, Pose]], seed: int, out: Path,
                  time_scale: float = math.inf, order: list[int] | None = None,
                  plan_s: float | None = None) -> Result:
    """Plan (unless given an order), then measure every target in order on a fresh lab."""
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow_fourpoint.bench.simrecipe import (
        SWEEP,
        offsets_from_centroids,
        write_hand_poses_recipe,
    )

    if order is None:
        order, plan_s = plan(proc, targets)
    out.mkdir(parents=True, exist_ok=True)
    path = write_hand_poses_recipe(
        out / f"{proc.name}.yaml", f"bench-campaign-{proc.name}",
        offsets_from_centroids([targets[i] for i in order], seed), seed=seed, mode=proc.sweep,
        home_on_open=True,
        effector_params={**SWEEP, "led_decay": proc.led_decay})
    clock = clocks.SimClock(time_scale)  # the recipe's clock section is not used here
    engine = Engine(compile_recipe(recipes.load_checked(path)), out / proc.name, clock)
    outcome = clock.run(engine.run)
    if outcome.error:
        raise RuntimeError(f"{proc.name} procedure: {outcome.error}")
    s = outcome.summary
    return Result(proc, s["measurements"], s["valid"], s["sim_s"], plan_s or 0.0,
                  list(engine.effector.history))
