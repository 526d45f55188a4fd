"""``sim-lab``'s ``bench_seed``: a robot of its own, whatever slide its lab opens with.

A lab without one draws its bench from the slide seed, exactly as before; a lab with one keeps
that robot's errors on every slide, with each slide's random events (exchanges, contacts)
still its own.
"""

from __future__ import annotations

import json

from labflow.clock import SimClock
from labflow_sim.config import SimConfig
from labflow_sim.lab import SimLab, make_lab
from labflow_sim.realism import BenchConfig


def _bench(tmp_path, slide_seed: int, bench_seed: int | None) -> dict:
    """Open a small lab on ``slide_seed`` (and ``bench_seed``); its ``bench.json``."""
    truth = tmp_path / f"s{slide_seed}-b{bench_seed}"
    config = SimConfig.model_validate({"slide": {"rows": 1, "cols": 3, "seed": slide_seed}})

    async def main() -> dict:
        async with SimLab(config, truth_dir=truth, truth_maps=False, bench_seed=bench_seed):
            return json.loads((truth / "bench.json").read_text())

    return SimClock(1e6).run(main)


def test_without_a_bench_seed_the_bench_is_the_slide_seeds_as_before(tmp_path):
    doc = _bench(tmp_path, 5, None)
    drawn = BenchConfig().draw(5)
    assert doc["errors"] == drawn.summary() and doc["seed"] == 5 == drawn.seed
    assert doc["bench_seed"] is None
    assert _bench(tmp_path, 6, None)["errors"] != doc["errors"]  # another slide, another bench


def test_a_bench_seed_is_one_robot_on_every_slide_and_another_seed_another_robot(tmp_path):
    first, second = _bench(tmp_path, 0, 17), _bench(tmp_path, 1, 17)
    assert first["errors"] == second["errors"] == BenchConfig().draw(17).summary()
    assert first["bench_seed"] == 17
    # Each slide still draws its own events (exchanges, contacts), not the robot's stream.
    assert first["seed"] != second["seed"] and 17 not in (first["seed"], second["seed"])
    other = _bench(tmp_path, 0, 18)
    assert other["errors"] != first["errors"]
    assert other["seed"] != first["seed"]


def test_the_device_takes_its_bench_seed_from_the_recipe_params():
    lab = make_lab(**make_lab.Params.model_validate({"bench_seed": 9}).model_dump())
    assert lab.bench_seed == 9
    assert make_lab().bench_seed is None
