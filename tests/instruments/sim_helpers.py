"""Running shipped recipes on the simulated lab for the instrument tests, and reading back
what they stored and what the truth says."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import yaml

from labflow import clock as clocks
from labflow import recipe as recipes
from labflow.engine import Engine, compile_recipe
from labflow.geometry import Pose, sample_bilinear
from labflow.store import Store

ROOT = Path(__file__).resolve().parents[2]


def load(name: str, tmp_path: Path, **edits) -> recipes.LoadedRecipe:
    """A shipped recipe, optionally edited (``devices.meter.params``-style dotted keys)."""
    doc = yaml.safe_load((ROOT / "recipes" / name).read_text())
    for dotted, value in edits.items():
        node = doc
        *parents, last = dotted.split(".")
        for key in parents:
            node = node[key]
        node[last] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return recipes.load_checked(path)


def run(loaded: recipes.LoadedRecipe, run_dir: Path, during=None):
    """Run to the end (or until ``during(engine)`` returns); returns (outcome, engine)."""
    clock = clocks.SimClock(math.inf)
    engine = Engine(compile_recipe(loaded), run_dir, clock)

    async def main():
        if during is None:
            return await engine.run()
        task = asyncio.ensure_future(engine.run())
        await during(engine)
        return await task

    return clock.run(main), engine


def stored(run_dir: Path) -> list[SimpleNamespace]:
    """The committed measurements, read back from the run's store."""
    store = Store(run_dir)
    try:
        rows = list(store.measurements(with_arrays=True))
    finally:
        store.close()
    return [SimpleNamespace(**r, pose_=Pose(r["x_mm"], r["y_mm"], r["yaw_deg"])) for r in rows]


def missing(value) -> bool:
    """No number stored: absent, null, or NaN."""
    return value is None or (isinstance(value, float) and math.isnan(value))


def uniform_truth(slide, pose: Pose, probe_mm: float = 4.5) -> tuple[float, float]:
    """Truth G_ph averaged along the contact, and its max/min ratio along the line."""
    a, b = pose.endpoints(probe_mm)
    pts = a + np.linspace(0, 1, 60)[:, None] * (b - a)
    g = sample_bilinear(slide.maps.g_ph_s, slide.maps.frame, pts)
    return float(slide.conductance_along(a, b)[1]), float(g.max() / g.min())
