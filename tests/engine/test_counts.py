"""summary.json's counts add up: planned = measurements + skipped + unplaced (+ pending).

The runs use the simulated lab on its ``small-drops`` preset, whose films are often too small
for three contacts, so unplaced contacts really occur (on the default slide they are rare).
"""

from __future__ import annotations

import json
import sqlite3

import pytest

from labflow.engine import State
from labflow.protocols import Unplaced
from labflow.store import Store

# Slide seed 1 on small drops: four of its eight films are under 5.5 mm, too small for three.
SMALL_DROPS = {"slide: {rows: 2, cols: 4}": "slide: {rows: 2, cols: 4, preset: small-drops}",
               "params: {seed: 0,": "params: {seed: 1,", "time_scale: 1000": "time_scale: 1000000"}
K = 3  # the recipes' contacts per film


def add_up(s: dict) -> bool:
    return s["measurements"] + s["skipped"] + s["unplaced"] + s["pending"] == s["planned"]


def unplaced_reasons(s: dict) -> int:
    return sum(n for key, n in s["reasons"].items() if key.startswith("unplaced"))


def test_a_stopped_then_resumed_run_counts_every_contact_asked_for_once(
        tmp_path, small_slide_recipe, run_recipe, stop_after):
    text = small_slide_recipe("photoconductivity.yaml", tmp_path, SMALL_DROPS).read_text()
    run_dir = tmp_path / "run"
    stopper = stop_after(4)
    stopped, _ = run_recipe(text, extra=[stopper], run_dir=run_dir,
                            setup=lambda e: setattr(stopper, "engine", e))
    s = stopped.summary
    assert stopped.state is State.STOPPED and s["measurements"] == 4
    assert s["planned"] == K * s["films"] == K * 8 and add_up(s)
    assert s["unplaced"] > 0 and s["pending"] > 0
    assert unplaced_reasons(s) == s["unplaced"]

    resumed, engine = run_recipe(text, run_dir=run_dir, resume=True)
    r = resumed.summary
    # --dry-run's estimate counts the same contacts the run asked for.
    assert engine.graph.planned_contacts == r["planned"]
    assert f"planned contacts: {r['planned']}" in engine.graph.describe()
    assert resumed.state is State.FINISHED
    assert (r["planned"], r["unplaced"]) == (s["planned"], s["unplaced"])  # kept, not redone
    assert r["pending"] == 0 and r["measurements"] + r["skipped"] + r["unplaced"] == r["planned"]
    assert r["reasons"].get("unplaced: no room on film", 0) > 0
    assert r["flagged"] == r["flagged_contacts"] and isinstance(r["flagged_films"], int)
    # Durable: one targets row per contact asked for, each film's indices 0..k-1 once.
    db = sqlite3.connect(run_dir / "store.sqlite")
    rows = db.execute("SELECT film, idx, status FROM targets").fetchall()
    db.close()
    assert len(rows) == r["planned"]
    assert sorted((f, i) for f, i, _ in rows) == sorted(
        (f, i) for f in {f for f, _, _ in rows} for i in range(K))


def test_the_cli_prints_the_same_counts_for_a_campaign(tmp_path, small_slide_recipe,
                                                      run_labflow):
    two = small_slide_recipe("photoconductivity-campaign.yaml", tmp_path,
                             {**SMALL_DROPS, "params: {count: 29}": "params: {count: 2}"})
    proc = run_labflow("run", two, "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["films"] == 16 and s["planned"] == K * 16 and s["unplaced"] > 0
    assert s["pending"] == 0 and s["measurements"] + s["skipped"] + s["unplaced"] == s["planned"]
    store = Store(tmp_path / "run")
    by_batch = {u.batch for u in store.unplaced()}
    store.close()
    assert by_batch <= {"0", "1"} and by_batch
    line = next(ln for ln in proc.stdout.splitlines() if " planned: " in ln)
    assert line.startswith(f"{s['planned']} planned: {s['measurements']} measured "
                           f"({s['valid']} valid")
    assert f"{s['unplaced']} unplaced (no room on film" in line


def test_the_store_keeps_unplaced_contacts_with_the_first_plan(tmp_path):
    from labflow.geometry import Pose
    from labflow.protocols import Target

    store = Store(tmp_path)
    first = [Target("A1", 0, Pose(1.0, 2.0, 10.0))]
    store.record_targets("0", first, [Unplaced("A1", (1, 2), "no room on film"),
                                      Unplaced("A2", (0, 1, 2), "film has no crop")])
    # A resumed run re-predicts and may find other poses: the first plan stands.
    again = store.record_targets("0", [Target("A1", 0, Pose(5.0, 5.0, 0.0))],
                                 [Unplaced("A1", (1,), "no room on film")])
    assert again == first
    c = store.counts()
    assert (c["planned"], c["unplaced"], c["pending"], c["measurements"]) == (6, 5, 1, 0)
    assert store.reasons() == {"unplaced: film has no crop": 3, "unplaced: no room on film": 2}
    assert [u.indices for u in store.unplaced("0")] == [(1, 2), (0, 1, 2)]
    store.close()


def test_a_store_from_before_target_status_opens_and_counts(tmp_path):
    db = sqlite3.connect(tmp_path / "store.sqlite")
    db.execute("CREATE TABLE targets (batch TEXT NOT NULL, seq INTEGER NOT NULL, film TEXT "
               "NOT NULL, idx INTEGER NOT NULL, x REAL NOT NULL, y REAL NOT NULL, yaw REAL NOT "
               "NULL, PRIMARY KEY (batch, seq), UNIQUE (batch, film, idx))")
    db.execute("INSERT INTO targets VALUES ('0', 0, 'A1', 0, 1, 2, 3)")
    db.commit()
    db.close()
    store = Store(tmp_path)
    assert [t.film for t in store.targets("0")] == ["A1"]
    assert (store.counts()["planned"], store.counts()["unplaced"]) == (1, 0)
    store.close()


@pytest.mark.parametrize("summary, line", [
    ({"planned": 105, "measurements": 101, "valid": 101, "skipped": 0, "unplaced": 4,
      "pending": 0, "films": 35, "flagged_contacts": 0, "flagged_films": 0,
      "reasons": {"unplaced: no room on film": 4}},
     "105 planned: 101 measured (101 valid), 4 unplaced (no room on film); 35 films"),
    ({"planned": 12, "measurements": 6, "valid": 5, "skipped": 1, "unplaced": 0,
      "pending": 5, "films": 4, "flagged_contacts": 1, "flagged_films": 1,
      "reasons": {"skipped: too close to the edge (# mm)": 1, "flagged: open circuit": 1}},
     "12 planned: 6 measured (5 valid, 1 flagged), 1 skipped (too close to the edge (# mm)), "
     "5 not reached; 4 films, 1 flagged"),
])
def test_the_count_line_reads_as_the_issue_asks(summary, line):
    from labflow.runner import count_line

    assert count_line(summary) == line
