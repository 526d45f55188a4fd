"""The four-point effector's closed-loop corrections on the simulated lab, through the real
transports (pyvisa-py to the Keithley simulator, the LED board and the Marlin on ptys), each
against the simulator's truth and each with its correction switched off as the control:

* the contact check: poor contacts (30 % of touchdowns here) are pressed further or re-seated
  before the sweeps, so no measurement is made through one unless it is flagged;
* the LED drift: the LEDs lose 10 %/h lit (the sweeps are made long so that they lose about
  7 % per contact), and the reference contact's re-measures correct G_ph for it.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import pytest
from sim_helpers import load, run, stored, uniform_truth

FILMS = ["A1", "A3", "A5", "A7", "B2", "B4", "B6", "C1", "C3", "C5", "C7", "D2"]
POOR_BENCH = {"preset": "ideal", "poor_contact_rate": 0.3, "contact_median_ohm": 2000.0}
PROBE = {"v_start": -40, "v_stop": 40, "points": 40}


def hand_run(tmp: Path, films: list[str], bench: dict, effector: dict, seed: int = 0,
             meter: dict | None = None):
    """probe-smoke.yaml on ``bench``, one hand-placed pose at the centre of each film."""
    poses = [{"film": f, "dx_mm": 0.0, "dy_mm": 0.0, "theta_deg": 10} for f in films]
    edits = {
        "devices.lab.params": {"seed": seed, "truth_maps": False, "bench": bench,
                               "truth_dir": str(tmp / "truth")},
        "devices.meter.params": {"resource": "${lab.keithley}", "mode": "buffered",
                                 **(meter or {})},
        "pipeline": [{"stage": "hand-poses", "devices": {"lab": "lab"},
                      "params": {"films": "sim-truth", "poses": poses}},
                     {"stage": "measure"}],
        "effector.params": {**PROBE, **effector},
    }
    outcome, engine = run(load("probe-smoke.yaml", tmp, **edits), tmp / "run")
    assert outcome.state.value == "finished", outcome.error
    truth = [json.loads(line) for line in (tmp / "truth" / "contacts.jsonl").open()]
    return outcome.summary, engine, stored(tmp / "run"), truth


def touchdowns_of(m, truth: list[dict]) -> list[dict]:
    """The truth's touchdowns meant for measurement ``m`` (at its intended pose), in order."""
    return [t for t in truth
            if math.hypot(t["intended"][0] - m.x_mm, t["intended"][1] - m.y_mm) < 0.05]


@pytest.fixture(scope="module")
def poor_runs(tmp_path_factory):
    """Lab seed 2 draws 5 poor contacts in the first 12 touchdowns."""
    out = {}
    for name, effector in (("on", {}), ("off", {"contact_check": False}),
                           ("reseat", {"press_mm": 0.0})):
        out[name] = hand_run(tmp_path_factory.mktemp(name), FILMS, POOR_BENCH, effector, seed=2)
    return out


def test_with_the_check_no_measurement_is_made_through_a_poor_contact(poor_runs):
    summary, _, ms, truth = poor_runs["on"]
    poor_at_first = 0
    for m in ms:
        touches = touchdowns_of(m, truth)
        assert touches, m.film
        poor_at_first += touches[0]["poor_at_touchdown"]
        if touches[-1]["poor"]:  # still poor when measured: it must say so
            assert m.status == "flagged" and "poor-contact" in m.fields["flags"], m.film
        else:
            assert m.valid, (m.film, m.reason)
    assert poor_at_first >= 3  # the bench did make poor contacts here
    assert summary["contacts_checked"] == len(ms)
    assert summary["pressed"] >= poor_at_first - summary["poor_contacts_left"]
    assert summary["valid"] == len(ms) - summary["poor_contacts_left"]


def test_without_the_check_poor_contacts_are_measured(poor_runs):
    summary, _, ms, truth = poor_runs["off"]
    through_poor = [m for m in ms if touchdowns_of(m, truth)[-1]["poor"]]
    assert through_poor  # the control: the same bench, the same touchdowns, no check
    assert summary["valid"] < len(ms)
    assert summary["contacts_checked"] == 0


def test_a_poor_contact_that_pressing_cannot_fix_is_reseated(poor_runs):
    summary, _, ms, truth = poor_runs["reseat"]  # press_mm 0: re-seating is all there is
    reseated = [m for m in ms if m.fields["contact_reseats"]]
    assert reseated and summary["reseated"] == len(reseated) and summary["pressed"] == 0
    for m in reseated:
        touches = touchdowns_of(m, truth)
        assert len(touches) == 1 + m.fields["contact_reseats"]  # lifted and touched again
        assert touches[0]["poor_at_touchdown"]
        assert m.valid == (not touches[-1]["poor"]), m.film
        assert m.fields["contact_check"] == ("poor" if touches[-1]["poor"] else "reseated")


def test_pressing_keeps_the_overtravel_limit(poor_runs):
    _, _, _, truth = poor_runs["on"]
    assert max(t["overtravel_mm"] for t in truth) <= 0.2 + 1e-6


@pytest.fixture(scope="module")
def drift_runs(tmp_path_factory):
    """LEDs losing 10 %/h lit, 20 s per sweep point: about 7 % lost per contact."""
    bench = {"preset": "ideal", "led_loss_pct_per_h": 10.0}
    films = ["A1", "A3", "A5", "B2", "B4", "C1"]
    out = {}
    for name, on in (("on", True), ("off", False)):
        out[name] = hand_run(tmp_path_factory.mktemp(f"drift-{name}"), films, bench,
                             {"drift_reference": on, "drift_every": 1},
                             meter={"source_delay_s": 20.0})
    return out


def g_ph_errors(run) -> list[float]:
    _, engine, ms, _ = run
    slide = engine.devices["lab"].unwrapped.slide
    return [abs(m.fields["g_ph_S"] / uniform_truth(slide, m.pose_)[0] - 1) for m in ms]


def test_led_drift_is_tracked_and_corrected_on_the_reference_contact(drift_runs):
    summary, _, ms, _ = drift_runs["on"]
    assert statistics.median(g_ph_errors(drift_runs["on"])) <= 0.02
    assert [m.fields["led_reference"] for m in ms].count(True) == 1
    assert summary["led_drift"]["beyond_2pct"] and summary["led_drift"]["reference_samples"] >= 4
    # What was measured is kept: the correction is the tracked intensity, nothing else.
    for m in ms:
        assert m.fields["g_ph_S"] == pytest.approx(m.fields["g_ph_raw_S"]
                                                   / m.fields["led_intensity"])


def test_without_tracking_the_led_drift_reaches_g_ph(drift_runs):
    summary, _, ms, _ = drift_runs["off"]
    assert statistics.median(g_ph_errors(drift_runs["off"])) > 0.02
    assert all(m.fields["led_intensity"] == 1.0 for m in ms)
    assert summary["led_drift"]["reference_samples"] == 0
