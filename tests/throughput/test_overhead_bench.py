"""``labflow bench measure --recipe``: a whole recipe's overhead per contact, by phase."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from labflow_fourpoint.bench import overhead

ROOT = Path(__file__).resolve().parents[2]


def test_the_breakdown_adds_up_to_the_runs_modelled_time(tmp_path):
    b = overhead.run_recipe(ROOT / "recipes" / "probe-smoke.yaml", tmp_path, bench="ideal")
    assert b.contacts == 3 and b.physics_s == pytest.approx(23.8, abs=0.01)
    rows = dict(b.rows())
    assert sum(rows.values()) == pytest.approx(b.overhead_s, abs=1e-9)
    assert b.sim_s == pytest.approx(b.contacts * (b.physics_s + b.overhead_s))
    # Each contact's own phases, and no height map (the smoke recipe has none).
    assert rows["contact: touchdown"] > 0 and rows["contact: contact_settle"] == pytest.approx(0.3)
    assert b.between.get("height_map", 0.0) == 0.0
    assert 0 < b.overhead_s < 5 and b.per_hour == pytest.approx(3600 * 3 / b.sim_s)


def test_a_missing_recipe_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "labflow", "bench", "measure", "--recipe",
                           "no-such.yaml"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert len(proc.stderr.strip().splitlines()) == 1 and "no-such.yaml" in proc.stderr
