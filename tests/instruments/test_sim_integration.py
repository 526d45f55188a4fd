"""The instruments and effectors against the simulated lab, through the real engine.

Every run goes through the real transports (pyvisa-py on a socket, pyserial-asyncio on ptys,
the Marlin driver) and is scored against the simulator's truth: its slide maps and its truth
log of what the devices physically did.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from sim_helpers import load, missing, run, stored, uniform_truth


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("smoke")
    outcome, engine = run(load("probe-smoke.yaml", tmp), tmp / "run")
    return outcome, engine, stored(tmp / "run")


def test_smoke_recipe_results(smoke):
    outcome, _, ms = smoke
    assert outcome.state.value == "finished", outcome.error
    s = outcome.summary
    # 4 planned: 3 touched (all valid) and 1 skipped; measurements count touched contacts.
    assert (s["planned"], s["measurements"], s["valid"], s["skipped"], s["films"]) == (
        4, 3, 3, 1, 3)
    off = [m for m in ms if m.status == "skipped"]
    assert len(off) == 1 and off[0].film == "E7" and "leaves the film" in off[0].reason
    assert missing(off[0].fields.get("g_ph_S"))  # never a G_ph for a pose never touched
    on = [m for m in ms if m.valid]
    g = {m.film: m.fields["g_ph_S"] for m in on}
    assert g["A1"] < g["C4"] < g["E7"]  # rises with iodide fraction, as the bandgap falls


def test_g_ph_within_3_percent_of_truth_on_uniform_regions(smoke):
    _, engine, ms = smoke
    slide = engine.devices["lab"].unwrapped.slide
    compared = 0
    for m in (m for m in ms if m.valid):
        truth, spread = uniform_truth(slide, m.pose_)
        if spread > 1.15:  # a defect or a steep gradient under the line: not a uniform region
            continue
        assert m.fields["g_ph_S"] == pytest.approx(truth, rel=0.03), m.film
        compared += 1
    assert compared >= 2


def test_make_safe_order_after_each_contact_in_the_truth_log(smoke):
    _, engine, _ = smoke
    events = engine.devices["lab"].unwrapped.truth.events
    lifts = [i for i, e in enumerate(events) if e["kind"] == "lift"]
    assert len(lifts) == 3
    for lift in lifts:
        before = events[:lift]
        off = max(i for i, e in enumerate(before) if e["kind"] == "source" and not e["output"])
        dark = max(i for i, e in enumerate(before) if e["kind"] == "leds" and not any(e["lit"]))
        lit = max(i for i, e in enumerate(before) if e["kind"] == "leds" and any(e["lit"]))
        assert lit < off < dark < lift  # source off, then LEDs off, then the probe lifts
        ramp = [e["level"] for e in before[lit:off] if e["kind"] == "source"]
        assert max(np.abs(np.diff(ramp[-9:]))) <= 5.0 + 1e-9  # ramped down, not dropped


def test_stop_mid_contact_makes_safe_in_order(tmp_path):
    loaded = load("probe-smoke.yaml", tmp_path)

    async def stop_when_lit(engine):
        while not engine.devices.get("lab"):
            await asyncio.sleep(0.01)
        truth = engine.devices["lab"].unwrapped.truth
        while not any(e["kind"] == "leds" and any(e["lit"]) for e in truth.events):
            await asyncio.sleep(0.01)
        engine.stop_now()  # what SIGINT does without a terminal

    outcome, engine = run(loaded, tmp_path / "run", stop_when_lit)
    assert outcome.state.value == "stopped"
    events = engine.devices["lab"].unwrapped.truth.events
    lit = max(i for i, e in enumerate(events) if e["kind"] == "leds" and any(e["lit"]))
    after = events[lit:]
    off = next(i for i, e in enumerate(after) if e["kind"] == "source" and not e["output"])
    dark = next(i for i, e in enumerate(after) if e["kind"] == "leds" and not any(e["lit"]))
    lift = next(i for i, e in enumerate(after) if e["kind"] == "lift")
    assert off < dark < lift
    assert stored(tmp_path / "run") == []  # the interrupted contact left no half result


def test_a_one_off_instrument_timeout_is_retried(tmp_path):
    loaded = load(
        "probe-smoke.yaml",
        tmp_path,
        **{
            "devices.lab.params.faults": {
                "events": [{"device": "keithley", "kind": "timeout", "on_command": 40}]
            },
            "devices.meter.params.timeout_s": 0.5,
        },
    )
    outcome, engine = run(loaded, tmp_path / "run")
    assert outcome.state.value == "finished", outcome.error
    assert outcome.summary["valid"] == 3
    faults = [e for e in engine.devices["lab"].unwrapped.truth.events if e["kind"] == "fault"]
    assert [f["fault"] for f in faults] == ["timeout"]
    assert engine.devices["meter"].unwrapped.retried == 1


def test_compliance_is_flagged_never_a_g_ph(tmp_path):
    # 5 uA of compliance: the brightest film's lit current (~8 uA at 40 V) runs into it.
    loaded = load("probe-smoke.yaml", tmp_path, **{"devices.meter.params.compliance_A": 5e-6})
    outcome, _ = run(loaded, tmp_path / "run")
    assert outcome.state.value == "finished", outcome.error
    by_film = {m.film: m for m in stored(tmp_path / "run") if m.status != "skipped"}
    e7 = by_film["E7"]
    assert e7.status == "flagged" and not e7.valid
    assert "compliance" in e7.fields["flags"] and missing(e7.fields["g_ph_S"])
    assert by_film["A1"].valid  # a dim film stays well inside the limit


def test_profilometry_recipe_against_the_thickness_map(tmp_path):
    # Exact placement: the scans are checked against the truth along the intended line.
    outcome, engine = run(load("profilometry.yaml", tmp_path,
                               **{"devices.lab.params.bench": "ideal"}), tmp_path / "run")
    assert outcome.state.value == "finished", outcome.error
    assert (outcome.summary["valid"], outcome.summary["skipped"]) == (3, 1)
    slide = engine.devices["lab"].unwrapped.slide
    for m in stored(tmp_path / "run"):
        if m.status == "skipped":
            assert "leaves the film" in m.reason and "thickness_mean_um" not in m.fields
            continue
        a, b = m.pose_.endpoints(4.5)
        truth = slide.thickness_along(a, b, len(m.arrays["thickness_um"]))
        assert m.fields["thickness_mean_um"] == pytest.approx(float(truth.mean()), abs=1.0)
        assert np.abs(m.arrays["thickness_um"] - truth).max() < 3.0


def test_sigint_mid_contact_makes_safe_in_order(tmp_path):
    """`labflow run` in a subprocess, interrupted while the LEDs are on (no terminal: stop)."""
    truth = tmp_path / "truth"
    loaded = load(
        "probe-smoke.yaml",
        tmp_path,
        **{"devices.lab.params.truth_dir": str(truth), "clock.time_scale": 5},
    )
    events_file = truth / "events.jsonl"
    cmd = [sys.executable, "-m", "labflow", "run", loaded.source, "--out", str(tmp_path / "r")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def events() -> list[dict]:
        if not events_file.exists():
            return []
        return [json.loads(line) for line in events_file.read_text().splitlines() if line]

    deadline = time.monotonic() + 30
    while not any(e["kind"] == "leds" and any(e["lit"]) for e in events()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err  # stopped safely
    log = events()
    lit = max(i for i, e in enumerate(log) if e["kind"] == "leds" and any(e["lit"]))
    after = log[lit:]
    off = next(i for i, e in enumerate(after) if e["kind"] == "source" and not e["output"])
    dark = next(i for i, e in enumerate(after) if e["kind"] == "leds" and not any(e["lit"]))
    lift = next(i for i, e in enumerate(after) if e["kind"] == "lift")
    assert off < dark < lift
