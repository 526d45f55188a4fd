"""Each station's simulated lab is a robot of its own (no database needed)."""

from __future__ import annotations

from pathlib import Path

from labflow import recipe as recipes
from labflow.station import for_slide, station_seed
from labflow_sim.lab import make_lab

CAMPAIGN = Path(__file__).resolve().parents[2] / "recipes" / "photoconductivity-campaign.yaml"


def _lab_params(slide: int, station: str) -> dict:
    loaded = recipes.load_checked(CAMPAIGN)
    for_slide(loaded, slide, station)
    return dict(loaded.recipe.devices["lab"].params)


def test_a_station_keeps_its_robot_from_slide_to_slide_and_stations_differ():
    a1, a2, b1 = _lab_params(1, "robot-a"), _lab_params(2, "robot-a"), _lab_params(1, "robot-b")
    assert (a1["seed"], a2["seed"], b1["seed"]) == (0, 1, 0)  # the campaign's slides, in turn
    assert a1["bench_seed"] == a2["bench_seed"] == station_seed("robot-a")
    assert b1["bench_seed"] == station_seed("robot-b") != a1["bench_seed"]
    assert a1["faults"]["seed"] == a1["bench_seed"]
    # The params are the device's: its lab is that robot.
    assert make_lab(**make_lab.Params.model_validate(a2).model_dump()).bench_seed \
        == station_seed("robot-a")
