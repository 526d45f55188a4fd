"""The LED reference re-measure rides on the lit contact before it: the LEDs stay on (risen)
from that contact's lit sweep through the re-measure's, so the re-measure waits no settle of
its own, and every dark sweep is still taken in the dark. The simulated lab on the ideal bench
through the real transports, judged by its truth log."""

from __future__ import annotations

import json
import math

import pytest
from sim_helpers import load, run, stored

FILMS = ["A1", "A3", "A5", "B2", "B4", "C1"]


@pytest.fixture(scope="module")
def every_second(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lit")
    poses = [{"film": f, "dx_mm": 0.0, "dy_mm": 0.0, "theta_deg": 10} for f in FILMS]
    loaded = load(
        "probe-smoke.yaml", tmp,
        **{"devices.lab.params": {"seed": 0, "truth_maps": False, "bench": "ideal",
                                  "truth_dir": str(tmp / "truth")},
           "pipeline": [{"stage": "hand-poses", "devices": {"lab": "lab"},
                         "params": {"films": "sim-truth", "poses": poses}},
                        {"stage": "measure"}],
           "effector.params": {"touch": "onset", "drift_reference": True, "drift_every": 2}})
    outcome, engine = run(loaded, tmp / "run")
    assert outcome.state.value == "finished", outcome.error
    events = [json.loads(line) for line in (tmp / "truth" / "events.jsonl").open()]
    return outcome.summary, engine, stored(tmp / "run"), events


def test_the_leds_go_on_once_a_contact_and_the_re_measures_ride_on_them(every_second):
    summary, _, ms, events = every_second
    samples = summary["led_drift"]["reference_samples"]
    assert len(ms) == len(FILMS) and samples == 2  # after contacts 3 and 5 (the first is it)
    leds = [any(e["lit"]) for e in events if e["kind"] == "leds"]
    switched_on = sum(1 for a, b in zip(leds, leds[1:], strict=False) if b and not a)
    assert switched_on == len(ms)  # not len(ms) + samples: no re-measure lit the LEDs anew
    # The re-measures still read what the LEDs give: 1, as nothing is lost on this bench.
    sampled = [s for m in ms if isinstance(s := m.fields.get("led_sample"), float)
               and math.isfinite(s)]
    assert len(sampled) == samples and all(s == pytest.approx(1.0, abs=0.01) for s in sampled)


def test_every_dark_sweep_is_still_dark(every_second):
    """With the LEDs on, a dark sweep would read the film's G_ph: 70-300x its G_dark."""
    _, engine, ms, _ = every_second
    slide = engine.devices["lab"].unwrapped.slide
    for m in ms:
        a, b = m.pose_.endpoints(4.5)
        g_dark, g_ph = slide.conductance_along(a, b)[0], slide.conductance_along(a, b)[1]
        assert g_dark < 0.02 * g_ph
        assert m.fields["g_dark_S"] == pytest.approx(g_dark, rel=0.05, abs=2e-12), m.film
