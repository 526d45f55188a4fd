"""The adaptive sweep on the simulated lab, through the real engine and transports.

The same eight contacts (one per film, slide seed 0) measured with the paper's full sweep and
with the adaptive sweep, on a lab where a share of the films is nonlinear or hysteretic; the
simulator's truth says which film is which, and only the tests read it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from sim_helpers import run, stored

from labflow import recipe as recipes
from labflow.cli import main
from labflow_fourpoint.bench.simrecipe import write_hand_poses_recipe

FILMS = ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "B1"]
IV = {"nonlinear_share": 0.3, "hysteretic_share": 0.3}


def _recipe(path: Path, sweep: dict | None, *, seed: int = 0, bench: str = "realistic",
            iv: dict | None = None, offsets=None) -> Path:
    offsets = offsets or [(f, 0.0, 0.0, 10.0) for f in FILMS]
    params = {"sweep": sweep} if sweep is not None else None
    write_hand_poses_recipe(path, path.stem, offsets, seed=seed, effector_params=params)
    doc = yaml.safe_load(path.read_text())
    doc["devices"]["lab"]["params"]["bench"] = bench
    if iv:
        doc["devices"]["lab"]["params"]["iv"] = iv
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """(full, adaptive) runs: each (summary, rows by film), and each film's true kind."""
    tmp = tmp_path_factory.mktemp("adaptive")
    out = {}
    for mode in ("full", "adaptive"):
        path = _recipe(tmp / f"{mode}.yaml", {"mode": mode}, iv=IV)
        outcome, engine = run(recipes.load_checked(path), tmp / mode)
        assert outcome.error is None, outcome.error
        lab = engine.devices["lab"].unwrapped
        kinds = {f.id: lab.iv.kind(k) for k, f in enumerate(lab.slide.films)}
        out[mode] = (outcome.summary, {m.film: m for m in stored(tmp / mode)})
    return out["full"], out["adaptive"], kinds


def test_the_eight_films_hold_every_kind(both):
    *_, kinds = both
    seen = {kinds[f] for f in FILMS}
    assert {(False, False), (True, False), (False, True)} <= seen


def test_a_linear_contact_stops_early_within_tolerance_of_the_full_sweep(both):
    (_, full), (_, adaptive), kinds = both
    ohmic = [f for f in FILMS if kinds[f] == (False, False)]
    for film in ohmic:
        a, f = adaptive[film], full[film]
        assert a.valid and f.valid, film
        fields = a.fields
        assert not fields["sweep_fell_back"] and fields["sweep_reason"] == "", film
        assert fields["sweep_points"] == 8 and fields["sweep_taken"] == 16
        assert len(a.arrays["voltage"]) == 8 and "adaptive_voltage" not in a.arrays
        assert fields["g_ph_ci_rel"] <= 0.01
        assert fields["g_ph_S"] == pytest.approx(f.fields["g_ph_S"], rel=0.01), film


def test_a_nonlinear_or_hysteretic_contact_falls_back_and_keeps_what_it_took(both):
    (_, full), (_, adaptive), kinds = both
    for film in (f for f in FILMS if kinds[f] != (False, False)):
        fields, arrays = adaptive[film].fields, adaptive[film].arrays
        assert fields["sweep_fell_back"], film
        nonlinear, hysteretic = kinds[film]
        word = fields["sweep_reason"].split()[0]
        assert word in (["nonlinear"] if nonlinear else []) + (
            ["hysteretic"] if hysteretic else []), (film, fields["sweep_reason"])
        # the stored sweep is the paper's full one, the adaptive points beside it
        assert fields["sweep_points"] == 40 and len(arrays["voltage"]) == 40
        taken = len(arrays["adaptive_voltage"])
        assert taken == 8 and np.isfinite(arrays["adaptive_i_dark"]).all()
        lit = int(np.isfinite(arrays["adaptive_i_light"]).sum())
        assert fields["sweep_taken"] == 8 + lit + 80
        # a full sweep after the adaptive points reads what the full run read
        assert fields["g_ph_S"] == pytest.approx(full[film].fields["g_ph_S"], rel=0.003), film


def test_the_adaptive_run_is_faster_in_modelled_time(both):
    (full, _), (adaptive, _), _ = both
    assert adaptive["per_hour"] > 1.2 * full["per_hour"]


# The G_ph of these three contacts on an ideal bench, slide seed 3, the default recipe's sweep:
# the default must not move by a bit. Pinned at 2dbdf2b, before the adaptive sweep, and pinned
# again once the overhead work (sweep transfers off the critical path, quick onset readings)
# moved the readings against the LEDs' decay by parts in 10^5, and again when the lit sweep's
# query went out in the LEDs' last 30 ms of settle (its first reading 30 ms earlier on the
# light's rise: -2.2e-5).
TODAY = {"A1": 5.439256712200869e-09, "C4": 3.467149325810392e-08,
         "E7": 1.6357990672996372e-07}
TODAY_OFFSETS = [("A1", 0.0, 0.0, 10.0), ("C4", 0.3, -0.2, 20.0), ("E7", 0.0, 0.5, 5.0)]


def test_the_default_is_still_the_full_sweep_bit_for_bit(tmp_path):
    path = _recipe(tmp_path / "default.yaml", None, seed=3, bench="ideal",
                   offsets=TODAY_OFFSETS)
    outcome, _ = run(recipes.load_checked(path), tmp_path / "run")
    assert outcome.error is None
    ms = stored(tmp_path / "run")
    assert {m.film: m.fields["g_ph_S"] for m in ms} == TODAY
    for m in ms:
        assert len(m.arrays["voltage"]) == 40
        assert not any(k.startswith("sweep_") for k in m.fields)
        assert not any(k.startswith("adaptive_") for k in m.arrays)


@pytest.mark.parametrize(("sweep", "says"), [
    ({"mode": "fast"}, "sweep.mode"),
    ({"mode": "adaptive", "tolerance": 0}, "sweep.tolerance"),
    ({"mode": "adaptive", "max_points": 40}, "sweep.max_points (40) must be below points (40)"),
    ({"mode": "adaptive", "min_points": 30}, "min_points (30) is more than max_points (20)"),
    ({"mode": "adaptive", "stop": 1}, "sweep: unknown key 'stop'"),
])
def test_a_bad_sweep_param_gets_one_clear_line(tmp_path, capsys, sweep, says):
    path = _recipe(tmp_path / "bad.yaml", sweep)
    assert main(["check", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert "Traceback" not in err and "ValidationError" not in err
