"""recipes/photoconductivity-faults.yaml on a small slide: it completes through the faults, and
every pose is accounted for, with its reason, in the store and in summary.json."""

from __future__ import annotations

import json
import sqlite3

import pytest


@pytest.fixture(scope="module")
def run(tmp_path_factory, small_slide_recipe, run_labflow):
    tmp = tmp_path_factory.mktemp("faults")
    # This recipe spells the lab's params as a block: keep its truth in tmp, on 8 films.
    lab = f'      truth_maps: false\n      truth_dir: "{tmp / "truth"}"\n'
    lab += "      slide: {rows: 2, cols: 4}\n"
    recipe = small_slide_recipe("photoconductivity-faults.yaml", tmp,
                                {"      truth_maps: false\n": lab})
    proc = run_labflow("run", recipe, "--out", tmp / "run")
    assert proc.returncode == 0, proc.stderr
    db = sqlite3.connect(tmp / "run" / "store.sqlite")
    targets = set(db.execute("SELECT batch, film, idx FROM targets").fetchall())
    rows = db.execute("SELECT batch, film, idx, status, reason, fields FROM measurements")
    rows = [(b, f, i, s, r, json.loads(fields)) for b, f, i, s, r, fields in rows]
    db.close()
    events = [json.loads(line) for line in (tmp / "truth" / "events.jsonl").open()]
    summary = json.loads((tmp / "run" / "summary.json").read_text())
    return summary, targets, rows, events


def test_every_fault_kind_asked_for_acted(run):
    _, _, _, events = run
    acted = {(e["device"], e["fault"]) for e in events if e["kind"] == "fault"}
    assert {("marlin", "corrupt"), ("keithley", "timeout"), ("marlin", "disconnect"),
            ("keithley", "compliance")} <= acted
    timeouts = [e for e in events if e["kind"] == "fault" and e["fault"] == "timeout"]
    assert len(timeouts) == 1  # one lost answer, recovered by the driver's retry


def test_every_pose_is_measured_flagged_or_skipped_with_its_reason(run):
    summary, targets, rows, _ = run
    assert summary["state"] == "finished"
    assert {(b, f, i) for b, f, i, *_ in rows} == targets and len(rows) == len(targets)
    by_status: dict[str, int] = {}
    for *_, status, reason, _fields in rows:
        assert status in ("measured", "flagged", "skipped")
        assert (status == "measured") == (not reason), (status, reason)
        by_status[status] = by_status.get(status, 0) + 1
    assert summary["measurements"] + summary["skipped"] == len(targets) == summary["planned"]
    for status in ("flagged", "skipped"):
        assert summary[status] == by_status.get(status, 0)
    assert sum(summary["reasons"].values()) == len(rows) - by_status.get("measured", 0)


def test_the_shorted_contact_is_flagged_for_compliance(run):
    summary, _, rows, _ = run
    flagged = [(r, fields) for *_, status, r, fields in rows if status == "flagged"]
    assert any("compliance" in fields["flags"] for _, fields in flagged)
    assert any("compliance" in key for key in summary["reasons"])
    # The fault shorts one reading run only: the contacts after it measure normally.
    assert sum(1 for *_, status, _r, _f in rows if status == "measured") >= len(rows) - 3
