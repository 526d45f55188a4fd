"""A two-slide campaign: slides exchanged by the load_slide stage, the next imaged early."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow.store import Store
from labflow_sim.truth import load_slide


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, small_slide_recipe, run_labflow):
    tmp = tmp_path_factory.mktemp("exchange")
    two_slides = small_slide_recipe("photoconductivity-campaign.yaml", tmp,
                                    {"params: {count: 29}": "params: {count: 2}",
                                     # exact placement: G_ph against the intended line
                                     "bench: realistic": "bench: ideal"})
    proc = run_labflow("run", two_slides, "--out", tmp / "run")
    assert proc.returncode == 0, proc.stderr
    store = Store(tmp / "run")
    rows = list(store.measurements())
    store.close()
    events = [json.loads(line) for line in (tmp / "truth" / "events.jsonl").open()]
    return rows, events, tmp / "truth"


def test_each_slide_is_measured_on_its_own_physics(campaign):
    rows, _, truth = campaign
    assert {r["batch"] for r in rows} == {"0", "1"}
    for batch in ("0", "1"):
        slide = load_slide(truth / "slides" / batch)
        valid = [r for r in rows if r["batch"] == batch and r["valid"]]
        assert len(valid) >= 8
        for r in valid:
            a, b = Pose(r["x_mm"], r["y_mm"], r["yaw_deg"]).endpoints(4.5)
            truth_g = float(slide.conductance_along(a, b)[1])
            assert abs(r["fields"]["g_ph_S"] / truth_g - 1) < 0.05, (batch, r["film"])
    # The two slides really differ, so agreeing with each is a real check.
    s0, s1 = (load_slide(truth / "slides" / b) for b in ("0", "1"))
    assert s0.config.seed != s1.config.seed


def test_the_next_slide_is_imaged_during_measurement_and_loaded_after_it(campaign):
    rows, events, _ = campaign
    t = {(e["kind"], e.get("batch")): e["t_sim"] for e in events
         if e["kind"] in ("slide_presented", "slide_loaded")}
    last_of_first = max(r["t_sim"] for r in rows if r["batch"] == "0")
    first_of_second = min(r["t_sim"] for r in rows if r["batch"] == "1")
    assert t["slide_presented", "1"] < last_of_first  # vision of slide 1 overlaps slide 0
    assert last_of_first < t["slide_loaded", "1"] < first_of_second
    # The exchange happened with the probe up: the swap falls between a lift and a touchdown.
    ups = [e["t_sim"] for e in events if e["kind"] == "lift"]
    downs = [e["t_sim"] for e in events if e["kind"] == "touchdown"]
    assert len(ups) == len(downs) >= 16
    swap = t["slide_loaded", "1"]
    assert not any(d <= swap <= u for d, u in zip(downs, ups, strict=True))


def test_each_touchdown_truth_names_its_slide(campaign):
    rows, events, truth = campaign
    lines = [json.loads(t) for t in (truth / "contacts.jsonl").read_text().splitlines()]
    assert len(lines) == sum(e["kind"] == "touchdown" for e in events)
    for batch in ("0", "1"):
        mine = [line for line in lines if line["slide"] == batch]
        films = [r["film"] for r in rows if r["batch"] == batch]
        # The slide's touch-off height map (4 touch-offs at measured poses) comes first.
        assert {m["film"] for m in mine[:4]} <= set(films)
        assert [m["film"] for m in mine[4:]] == films
    # Each slide was loaded onto the bed: an exchange each, at zero on an exact bench.
    exchanges = json.loads((truth / "bench.json").read_text())["exchanges"]
    assert [e["batch"] for e in exchanges] == ["0", "1"]
    assert all(e["dx_mm"] == e["dy_mm"] == e["rotation_deg"] == 0.0 for e in exchanges)


def test_a_slide_cannot_be_exchanged_with_the_probe_down():
    from labflow_sim.gantry import Gantry
    from labflow_sim.head import ProbeHead
    from labflow_sim.slide import Slide, SlideConfig

    slide = Slide.generate(SlideConfig(seed=0, rows=1, cols=1))
    gantry = Gantry(slide, ProbeHead(), log=None)
    x, y = slide.films[0].outline.center
    gantry.pos = np.array([x, y, -1.0, 0.0])  # pressed into the slide
    with pytest.raises(RuntimeError, match="probe down"):
        gantry.load(Slide.generate(SlideConfig(seed=1, rows=1, cols=1)))
    gantry.pos = np.array([x, y, 20.0, 0.0])
    other = Slide.generate(SlideConfig(seed=1, rows=1, cols=1))
    gantry.load(other)
    assert gantry.slide is other
