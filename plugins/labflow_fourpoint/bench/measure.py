"""`labflow bench measure`: modelled time per contact, point-by-point against buffered sweeps.

Both runs use the simulated lab at its default timing, through the full stack (the engine,
the Marlin, Keithley and LED drivers on their real transports), on simulated time: the
figures are modelled device seconds, the same on any machine. The effector times each phase
of every contact; the table gives the mean per contact and the ratio of the two modes.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from labflow.tables import format_table

PHASES = [
    ("move", "move"),
    ("touchdown (with current verify)", "touchdown"),
    ("contact settle", "contact_settle"),
    ("LED decay left to wait", "dark_wait"),
    ("contact check (a burst of readings)", "contact_check"),
    ("dark sweep", "dark_sweep"),
    ("LED settle", "led_settle"),
    ("lit sweep", "lit_sweep"),
    ("make safe (ramp, off, LEDs off)", "safe"),
    ("lit readings back; lift, move on meanwhile", "lit_transfer"),
    ("lift", "lift"),
]


def _offsets(contacts: int, seed: int) -> list[tuple[str, float, float, float]]:
    """Two parallel contacts per film, 1.4 mm apart, on films where both are valid."""
    from labflow.geometry import DEFAULT_RULES, Pose, check_contacts
    from labflow_sim.slide import Slide

    out: list[tuple[str, float, float, float]] = []
    for film in Slide.generate(seed=seed).film_set().films:
        cx, cy = film.centroid
        offsets = [(-0.7, 0.0), (0.7, 10.0)]
        poses = [Pose(cx, cy + dy, yaw) for dy, yaw in offsets]
        if all(check_contacts(poses, film.region, DEFAULT_RULES)):
            out += [(film.id, 0.0, dy, yaw) for dy, yaw in offsets]
        if len(out) >= contacts:
            break
    return out[:contacts]


def _run(mode: str, contacts: int, seed: int, out: Path) -> tuple[list[dict[str, float]], Any]:
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow_fourpoint.bench.simrecipe import write_hand_poses_recipe

    path = write_hand_poses_recipe(out / f"{mode}.yaml", "bench-measure",
                                   _offsets(contacts, seed), seed=seed, mode=mode)
    clock = clocks.SimClock(math.inf)
    engine = Engine(compile_recipe(recipes.load_checked(path)), out / mode, clock)
    outcome = clock.run(engine.run)
    return list(engine.effector.history), outcome


def run(args: argparse.Namespace) -> int:
    """``labflow bench measure``: print the table (with ``--recipe``, that recipe's
    overhead breakdown instead)."""
    from labflow.errors import UsageError

    if getattr(args, "recipe", None):
        from labflow_fourpoint.bench.overhead import run as run_recipe

        return run_recipe(args)
    if not 2 <= args.contacts <= 14:
        raise UsageError("--contacts must be between 2 and 14")
    means: dict[str, dict[str, float]] = {}
    valid: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("point", "buffered"):
            history, outcome = _run(mode, args.contacts, args.seed, Path(tmp))
            if outcome.error or not history:
                raise UsageError(f"bench measure ({mode}): {outcome.error or 'no contacts'}")
            # The first contact also homes and travels from the origin: leave it out.
            steady = history[1:] or history
            means[mode] = {
                k: float(np.mean([h.get(k, 0.0) for h in steady])) for _, k in PHASES
            }
            valid[mode] = outcome.summary["valid"]
    rows = []
    for label, key in PHASES:
        p, b = means["point"][key], means["buffered"][key]
        rows.append((label, p, b, b / p if p > 0 else ""))
    tp, tb = (sum(means[m].values()) for m in ("point", "buffered"))
    rows.append(("total per contact", tp, tb, tb / tp))
    rows.append(("contacts per hour", 3600 / tp, 3600 / tb, tp / tb))
    print(
        f"{args.contacts} contacts per mode (first left out), slide seed {args.seed}, "
        "simulator default timing, modelled seconds; 40-point -40..40 V sweeps"
    )
    print(f"valid contacts: point {valid['point']}, buffered {valid['buffered']}")
    print(format_table(("phase", "point-by-point s", "buffered s", "buffered/point"), rows))
    return 0
