"""The hardware timing model, end to end: one film's contacts on the simulated lab.

Each phase the effector times must come out of the model's numbers (docs/simulator.md), read
from the simulator's and the drivers' own defaults; the two procedures of
``labflow bench campaign`` must meet the issue's targets; simulated time must not depend on
the time scale.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from labflow.kinematics import MotionModel
from labflow_fourpoint.bench import throughput as tp
from labflow_keithley.driver import KeithleyParams
from labflow_leds.board import LedParams
from labflow_marlin.driver import MarlinParams
from labflow_sim.keithley import KeithleyConfig

SIM = KeithleyConfig()
SOURCE_DELAY = KeithleyParams.model_fields["source_delay_s"].default
SETTLE = LedParams.model_fields["settle_s"].default
DECAY = LedParams.model_fields["decay_s"].default
READING = SOURCE_DELAY + 2 / 60 + SIM.reading_overhead_s  # autozero doubles the conversion


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both procedures on the same three contacts of one film, one path."""
    out = tmp_path_factory.mktemp("timing")
    targets = tp.contact_poses(0, films=1)
    assert len(targets) == 3
    procs = tp.procedures()
    order, _ = tp.plan(procs["labflow"], targets)
    return {name: tp.run_procedure(p, targets, 0, out / name, order=order, plan_s=0.0)
            for name, p in procs.items()}


def _steady(result, phase):
    return np.array([h[phase] for h in result.history[1:]])


def test_the_model_numbers_are_the_defaults():
    assert SOURCE_DELAY == 0.25 and SETTLE == DECAY == 1.0
    assert 2 / 60 + SIM.reading_overhead_s == pytest.approx(0.035, abs=5e-4)
    assert SIM.round_trip_s == 0.030 and 40 * SIM.reading_transfer_s == pytest.approx(0.2)
    m = MarlinParams(port="x")
    assert (m.xy_speed_mm_s, m.xy_accel_mm_s2, m.z_speed_mm_s, m.yaw_speed_deg_s) == (
        100, 500, 10, 90)
    assert m.travel_z_mm - 1.0 == pytest.approx(2.0) and m.z_slow_mm_s == 1.0


def test_sweeps_cost_their_readings_and_their_bus_time(runs):
    buffered = _steady(runs["labflow"], "dark_sweep")
    point = _steady(runs["paper"], "dark_sweep")
    # One message and its round trip; the readings stay in the trace buffer ...
    assert buffered == pytest.approx(40 * READING + SIM.round_trip_s, abs=0.01)
    # ... and come back (a round trip and the 0.2 s transfer) while the LEDs settle (dark)
    # or the probe lifts (lit): the settle stays the model's, the lift is hidden.
    fetch = SIM.round_trip_s + 40 * SIM.reading_transfer_s
    lift = MotionModel().z_time(MarlinParams(port="x").travel_z_mm - 0.95)
    assert _steady(runs["labflow"], "led_settle") == pytest.approx(SETTLE, abs=0.01)
    # The last contact has no next pose to move on to: its lift alone, which hides the fetch;
    # the one before it moves on as well (its successor's own move is then nothing).
    transfer, moves = _steady(runs["labflow"], "lit_transfer"), _steady(runs["labflow"], "move")
    assert transfer[-1] == pytest.approx(max(fetch, lift), abs=0.01)
    assert transfer[0] > lift + 0.05 and moves[-1] == pytest.approx(0.0, abs=1e-3)
    # Point by point: one round trip (and a level-setting message) per reading.
    ideal_point = 40 * (READING + SIM.round_trip_s + SIM.message_s)
    assert point == pytest.approx(ideal_point, abs=0.05)
    assert np.all(point - buffered > 40 * SIM.round_trip_s - 0.3)


def test_waits_are_the_models(runs):
    # Lift: Z from the pressed contact to the travel height, 2 mm above the surface.
    lift = MotionModel().z_time(MarlinParams(port="x").travel_z_mm - 0.95)
    for result in runs.values():
        assert _steady(result, "led_settle") == pytest.approx(SETTLE, abs=0.02)
        assert _steady(result, "contact_settle") == pytest.approx(0.3, abs=1e-6)
    # The paper's procedure lifts after the decay; labflow's while the lit readings come
    # back, so that nothing is left of the lift after the contact.
    assert _steady(runs["paper"], "lift") == pytest.approx(lift, abs=0.01)
    assert _steady(runs["labflow"], "lift") == pytest.approx(0.0, abs=1e-6)
    assert _steady(runs["paper"], "decay_in_contact") == pytest.approx(DECAY, abs=1e-6)
    # Overlapped, the decay is over by the time the next contact is made.
    assert "decay_in_contact" not in runs["labflow"].history[1]
    assert _steady(runs["labflow"], "dark_wait") == pytest.approx(0.0, abs=1e-6)


def test_labflow_halves_the_overhead_and_measures_faster(runs):
    physics = tp.physics_s()
    assert physics == pytest.approx(80 * READING + SETTLE)

    def overhead(result):
        return np.mean([sum(h.values()) for h in result.history[1:]]) - physics

    ours, paper = overhead(runs["labflow"]), overhead(runs["paper"])
    assert 0 < ours <= 0.5 * paper
    assert runs["labflow"].per_hour > runs["paper"].per_hour
    assert all(r.valid == r.contacts == 3 for r in runs.values())


def test_simulated_time_is_the_same_at_two_time_scales(tmp_path):
    proc = tp.procedures()["labflow"]
    targets = tp.contact_poses(0, films=1)[:2]
    order, _ = tp.plan(proc, targets)
    sims = [tp.run_procedure(proc, targets, 0, tmp_path / str(s), time_scale=s, order=order,
                             plan_s=0.0).sim_s for s in (300.0, math.inf)]
    assert sims[0] > 50
    assert sims[0] == pytest.approx(sims[1], rel=0.01)


def test_bench_refuses_bad_options_in_one_line():
    proc = subprocess.run([sys.executable, "-m", "labflow", "bench", "campaign", "--films", "0"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert len(proc.stderr.strip().splitlines()) == 1 and "--films" in proc.stderr
