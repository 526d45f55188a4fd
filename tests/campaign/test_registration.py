"""Per-slide registration on the bed: a second look after each exchange moves the plan.

A two-slide campaign on an otherwise exact bench whose exchanges shift each slide by up to
0.4 mm and turn it by up to 1 deg: with the ``register`` stage the motion it measures is the
truth's exchange, and the contacts land on the slide where they were planned; without it they
land off by the exchange. The truth (``bench.json``, ``contacts.jsonl``) is read only here.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from labflow.store import Store
from labflow_sim.realism import Exchange

EXCHANGE = "bench: {preset: ideal, exchange_shift_mm: 0.4, exchange_rotation_deg: 1.0}"
REGISTER = ("  - {stage: register, devices: {camera: bed_camera}, "
            "params: {calibration: auto}}\n")
EDITS = {"params: {count: 29}": "params: {count: 2}", "bench: realistic": EXCHANGE,
         "points: 40,": "points: 4,"}


# Three independent campaigns, each in its own folder (the third one's slide 1 is refused
# below), started together: one run keeps about one core busy, so two cores run them side by
# side instead of one after another.
CAMPAIGNS = {
    "registered": {},
    "unregistered": {REGISTER: ""},
    # Slide 1's exchange turns it by 0.93 deg (slide 0's by 0.22): beyond a 0.5 deg limit.
    "refused": {REGISTER: REGISTER.replace("calibration: auto",
                                           "calibration: auto, max_rotation_deg: 0.5")},
}


def _results(tmp, started):
    proc = started.finish()
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp / "run" / "summary.json").read_text())
    store = Store(tmp / "run")
    rows = list(store.measurements())
    store.close()
    truth = tmp / "truth"
    exchanges = {e["batch"]: e for e in json.loads((truth / "bench.json").read_text())
                 ["exchanges"]}
    contacts = [json.loads(line) for line in (truth / "contacts.jsonl").read_text().splitlines()]
    return summary, rows, exchanges, contacts, proc.stderr


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory, small_slide_recipe, start_labflow):
    started = {}
    for name, edits in CAMPAIGNS.items():
        tmp = tmp_path_factory.mktemp(name)
        recipe = small_slide_recipe("photoconductivity-campaign.yaml", tmp, {**EDITS, **edits})
        started[name] = tmp, start_labflow("run", recipe, "--out", tmp / "run")
    try:
        return {name: _results(tmp, run) for name, (tmp, run) in started.items()}
    finally:
        for _, run in started.values():
            run.stop()


@pytest.fixture(scope="module")
def registered(campaigns):
    return campaigns["registered"]


@pytest.fixture(scope="module")
def unregistered(campaigns):
    return campaigns["unregistered"]


@pytest.fixture(scope="module")
def refused(campaigns):
    return campaigns["refused"]


def _true_motion(exchange: dict, at: list[float]) -> tuple[float, float, float]:
    """The truth's exchange as (dx, dy) of the point ``at`` and the rotation."""
    e = Exchange(exchange["dx_mm"], exchange["dy_mm"], exchange["rotation_deg"],
                 tuple(exchange["center_mm"]))
    moved = e.to_bed(np.array([at]))[0]
    return float(moved[0] - at[0]), float(moved[1] - at[1]), e.rotation_deg


def _by_contact(contacts: list[dict], key: str) -> dict[tuple, list[float]]:
    """(slide, film, pose) -> a touchdown's ``key`` pose (the last, if it was re-seated)."""
    return {(c["slide"], c["film"], c["pose"]): c[key] for c in contacts if c["pose"] is not None}


def _landing_errors(landed: dict, planned: dict) -> list[float]:
    """How far (mm) each contact landed on the slide (the truth's ``actual``, on the slide as
    imaged) from where the station's plan put it on the slide."""
    both = sorted(set(landed) & set(planned))
    assert len(both) >= 0.9 * max(len(landed), len(planned)), (len(both), len(planned))
    return [math.dist(landed[k][:2], planned[k][:2]) for k in both]


def test_the_measured_motion_is_the_exchange(registered):
    summary, _, exchanges, _, _ = registered
    reg = summary["registration"]
    assert set(reg) == {"0", "1"}
    assert any(math.hypot(e["dx_mm"], e["dy_mm"]) > 0.15 for e in exchanges.values())
    for batch, r in reg.items():
        dx, dy, rot = _true_motion(exchanges[batch], r["center_mm"])
        assert abs(r["dx_mm"] - dx) < 0.02 and abs(r["dy_mm"] - dy) < 0.02, (batch, r, dx, dy)
        assert abs(r["rotation_deg"] - rot) < 0.05, (batch, r, rot)
        assert r["films_matched"] == r["films_imaged"] == 8 and r["residual_mm"] < 0.03


def test_with_registration_contacts_land_where_planned(registered, unregistered):
    summary, _, _, contacts, _ = registered
    assert summary["state"] == "finished" and summary["measurements"] >= 16
    # The same slides, images and poses: without registration the plan is the station's.
    planned = _by_contact(unregistered[3], "intended")
    errors = _landing_errors(_by_contact(contacts, "actual"), planned)
    assert max(errors) < 0.03, sorted(errors)[-5:]


def test_without_registration_contacts_land_off_by_the_exchange(unregistered):
    summary, _, exchanges, contacts, _ = unregistered
    assert "registration" not in summary
    errors = _landing_errors(_by_contact(contacts, "actual"), _by_contact(contacts, "intended"))
    biggest = max(math.hypot(e["dx_mm"], e["dy_mm"]) for e in exchanges.values())
    assert max(errors) > 0.5 * biggest > 0.07


def test_a_slide_that_cannot_be_registered_is_not_measured_blind(refused):
    summary, rows, exchanges, contacts, stderr = refused
    assert abs(exchanges["1"]["rotation_deg"]) > 0.5 > abs(exchanges["0"]["rotation_deg"])
    assert summary["state"] == "finished"
    reg = summary["registration"]
    assert "refused" not in reg["0"] and "beyond 0.5 deg" in reg["1"]["refused"]
    # Every contact of slide 1 is kept, skipped with the reason; none was touched.
    ones = [r for r in rows if r["batch"] == "1"]
    assert ones and all(r["status"] == "skipped" for r in ones)
    assert all(r["reason"].startswith("slide not registered on the bed: a rotation of")
               for r in ones)
    assert contacts and {c["slide"] for c in contacts} == {"0"}  # slide 1 never touched
    s = summary
    assert s["planned"] == s["measurements"] + s["skipped"] + s["unplaced"]
    assert any(k.startswith("skipped: slide not registered") for k in s["reasons"])
    said = [line for line in stderr.splitlines() if "slide 1 is not measured" in line]
    assert len(said) == 1 and "Traceback" not in stderr, stderr
