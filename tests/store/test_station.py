"""`labflow station` on a real PostgreSQL server: stations as subprocesses sharing one queue."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("psycopg")

from station_helpers import (  # noqa: E402  (needs psycopg)
    ROOT,
    every_planned_pose_once,
    export,
    finish,
    rows,
    station,
    submit,
)

from labflow.campaigns import Queue  # noqa: E402  (needs psycopg)
from labflow.testing.postgres import PASSWORD  # noqa: E402


def test_two_stations_share_a_campaign_each_slide_by_one(url, recipe, tmp_path):
    cid = submit(recipe, url, slides=3)
    procs = [station(recipe, url, cid, f"robot-{n}", tmp_path / "runs") for n in (1, 2)]
    results = [finish(p) for p in procs]
    for rc, _out, err in results:
        assert rc == 0, err
    done = [line for _, out, _ in results for line in out.splitlines() if line.endswith("done")]
    slides = sorted(int(line.split("slide ")[1].split()[0]) for line in done)
    assert slides == [1, 2, 3], done  # every slide, each by exactly one station
    queue = Queue(url)
    status = queue.status(cid)
    queue.close()
    assert status["slides"] == {"pending": 0, "claimed": 0, "done": 3}
    assert sum(s["slides_done"] for s in status["stations"].values()) == 3
    # Each station's simulated time is its sessions' (one a slide), summed from the store.
    sessions = rows(url, cid, "SELECT sim_s FROM sessions")
    assert len(sessions) == 3 and all(s > 0 for s, in sessions)
    assert sum(s["sim_s"] for s in status["stations"].values()) == pytest.approx(
        sum(s for s, in sessions), abs=0.01)
    every_planned_pose_once(url, cid, 3)
    assert status["measurements"] == len(rows(url, cid, "SELECT id FROM measurements"))
    exported = export(url, cid, tmp_path / "campaign.csv")
    by_slide = {line.split("slide ")[1].split()[0]: line.split()[1].rstrip(":")
                for line in done}  # "station NAME: slide N done"
    assert len(exported) == status["measurements"]
    assert {(r["slide"], r["station"]) for r in exported} == set(by_slide.items())
    assert all(r["slide"] == r["batch"] for r in exported)


def test_a_station_with_another_recipe_is_refused_in_one_line(url, recipe, small_slide_recipe,
                                                              tmp_path):
    cid = submit(recipe, url, slides=1)
    (tmp_path / "other").mkdir()
    other = small_slide_recipe("photoconductivity-campaign.yaml", tmp_path / "other",
                               {"slide_exchange_s: 30": "slide_exchange_s: 31"})
    rc, out, err = finish(station(other, url, cid, "wrong", tmp_path / "runs"), timeout=120)
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert f"not the recipe of campaign {cid}" in err and PASSWORD not in err
    queue = Queue(url)
    assert queue.status(cid)["slides"]["pending"] == 1  # it claimed nothing
    queue.close()


def test_exporting_a_campaign_that_does_not_exist_is_one_line(url, recipe, tmp_path):
    cid = submit(recipe, url, slides=1)
    done = subprocess.run([sys.executable, "-m", "labflow", "export", "--db", url, "--campaign",
                           str(cid + 1), "--out", str(tmp_path / "x.csv")], capture_output=True,
                          text=True, timeout=120)
    err = done.stderr.strip()
    assert done.returncode == 1 and len(err.splitlines()) == 1, err
    assert f"campaign {cid + 1} does not exist" in err and PASSWORD not in err


def test_a_recipe_without_slides_to_capture_is_refused_before_it_claims(url, tmp_path):
    demo = ROOT / "recipes" / "demo.yaml"
    cid = submit(demo, url, slides=1)
    rc, out, err = finish(station(demo, url, cid, "demo", tmp_path / "runs"), timeout=120)
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert "needs a capture stage" in err
    queue = Queue(url)
    assert queue.status(cid)["slides"]["pending"] == 1
    queue.close()
