"""A station killed or stalled mid-slide: another one takes the slide over, and every pose is
measured once (stations as subprocesses on a real PostgreSQL server)."""

from __future__ import annotations

import signal

import pytest

pytest.importorskip("psycopg")

from station_helpers import (  # noqa: E402  (needs psycopg)
    every_planned_pose_once,
    export,
    finish,
    labflow,
    rows,
    station,
    submit,
    wait_for_measurements,
)

from labflow.campaigns import Queue  # noqa: E402  (needs psycopg)


def test_a_killed_stations_slide_is_reclaimed_and_every_pose_measured_once(url, recipe,
                                                                         tmp_path):
    cid = submit(recipe, url, slides=1)
    lease = {"LABFLOW_LEASE_S": "2"}
    # A slower clock for the first station, so that it is killed in the middle of the slide.
    first = labflow("station", recipe, "--db", url, "--campaign", str(cid), "--name", "killed",
                    "--out", tmp_path / "runs", "--time-scale", "2000", **lease)
    wait_for_measurements(url, cid, first)
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=30)
    kept = rows(url, cid, "SELECT id, batch, film, idx, t_sim FROM measurements")
    assert kept  # killed mid-slide, with poses measured
    planned = rows(url, cid, "SELECT COUNT(*) FROM targets WHERE status = 'planned'")[0][0]
    assert len(kept) < planned, "the station finished before it was killed"
    second = station(recipe, url, cid, "rescuer", tmp_path / "runs", **lease)
    rc, out, err = finish(second)
    assert rc == 0, err
    assert "slide 1 done" in out
    every_planned_pose_once(url, cid, 1)
    after = set(rows(url, cid, "SELECT id, batch, film, idx, t_sim FROM measurements"))
    assert set(kept) <= after  # what the killed station measured is kept, not rewritten
    queue = Queue(url)
    status = queue.status(cid)
    queue.close()
    assert status["slides"]["done"] == 1 and status["stations"]["rescuer"]["slides_done"] == 1
    stations = {r["station"] for r in export(url, cid, tmp_path / "campaign.csv")}
    assert stations == {"killed", "rescuer"}  # each pose traced to the station that measured it


def test_a_station_that_lost_its_lease_stops_and_leaves_the_slide_to_its_new_holder(
        url, recipe, tmp_path):
    cid = submit(recipe, url, slides=1)
    lease = {"LABFLOW_LEASE_S": "2"}
    stalled = labflow("station", recipe, "--db", url, "--campaign", str(cid), "--name",
                      "stalled", "--out", tmp_path / "runs", "--time-scale", "2000", **lease)
    wait_for_measurements(url, cid, stalled)
    stalled.send_signal(signal.SIGSTOP)  # alive, but silent past its lease
    try:
        rc, out, err = finish(station(recipe, url, cid, "rescuer", tmp_path / "runs", **lease))
        assert rc == 0 and "slide 1 done" in out, err
        final = sorted(rows(url, cid, "SELECT id, batch, film, idx, t_sim FROM measurements"))
    finally:
        stalled.send_signal(signal.SIGCONT)
    rc, out, err = finish(stalled)
    assert rc == 0, err
    assert "slide 1 passed to another station" in out, out
    every_planned_pose_once(url, cid, 1)
    assert sorted(rows(url, cid, "SELECT id, batch, film, idx, t_sim FROM measurements")) \
        == final  # the stalled station neither added nor rewrote a row once the slide was done
