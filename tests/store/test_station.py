"""`labflow station` on a real PostgreSQL server: stations as subprocesses sharing one queue."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labflow.testing.postgres import PASSWORD

psycopg = pytest.importorskip("psycopg")

from labflow.campaigns import Queue, run_name  # noqa: E402  (needs psycopg)
from labflow.storage.postgresql import schema_name  # noqa: E402
from labflow_fourpoint.bench.stations import write_recipe  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCALE = "1000000"


@pytest.fixture
def url(postgresql) -> str:
    return postgresql.new_database()


# The campaign recipe as the station bench writes it: no viewer and, as `calibration:
# simulated-bench` allows, no per-slide bed-camera calibration (these tests are about the
# queue: claims, leases, kills; calibration has its own tests in tests/vision/).
SLIDE = {"rows": 2, "cols": 4, "k": 3, "points": 40}  # 24 contacts: a kill lands mid-slide


@pytest.fixture
def recipe(tmp_path) -> Path:
    return write_recipe(tmp_path / "station.yaml", **SLIDE, calibrate=False)


@pytest.fixture
def tiny_slides(tmp_path) -> Path:
    """Three films and one contact each, on 10-point sweeps: enough to see who measured what."""
    return write_recipe(tmp_path / "tiny.yaml", rows=1, cols=3, k=1, points=10,
                        calibrate=False)


def labflow(*args: str, **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "labflow", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **env})


def station(recipe: Path, url: str, cid: int, name: str, out: Path, **env: str):
    return labflow("station", recipe, "--db", url, "--campaign", str(cid), "--name", name,
                   "--out", out, "--time-scale", SCALE, **env)


def submit(recipe: Path, url: str, slides: int) -> int:
    done = subprocess.run([sys.executable, "-m", "labflow", "campaign", "submit", str(recipe),
                           "--db", url, "--slides", str(slides)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return int(done.stdout)


def rows(url: str, cid: int, sql: str) -> list[tuple]:
    with psycopg.connect(url) as conn:
        conn.execute(f'SET search_path TO "{schema_name(run_name(cid))}"')
        return conn.execute(sql).fetchall()


def every_planned_pose_once(url: str, cid: int, slides: int) -> None:
    planned = rows(url, cid, "SELECT batch, film, idx FROM targets WHERE status = 'planned'")
    measured = rows(url, cid, "SELECT batch, film, idx FROM measurements")
    assert len(measured) == len(set(measured))  # (the database refuses a twin anyway)
    assert sorted(measured) == sorted(planned)
    assert {b for b, _, _ in planned} == {str(n) for n in range(1, slides + 1)}


def export(url: str, cid: int, out: Path) -> list[dict[str, str]]:
    done = subprocess.run([sys.executable, "-m", "labflow", "export", "--db", url, "--campaign",
                           str(cid), "--out", str(out)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    with open(out, newline="") as fh:
        return list(csv.DictReader(fh))


def wait_for_measurements(url: str, cid: int, proc: subprocess.Popen, n: int = 2) -> None:
    """Until the station ``proc`` has committed ``n`` measurements of the campaign."""
    table = f'"{schema_name(run_name(cid))}".measurements'
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        with psycopg.connect(url) as conn:
            there = conn.execute("SELECT to_regclass(%s)", (table,)).fetchone()[0]
            if there and conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] >= n:
                return
        assert proc.poll() is None, proc.communicate()[1]
        time.sleep(0.1)
    raise AssertionError(f"no {n} measurements within 120 s")


def finish(proc: subprocess.Popen, timeout: float = 240) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def test_two_stations_share_a_campaign_each_slide_by_one(url, tiny_slides, tmp_path):
    recipe = tiny_slides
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


def test_a_station_with_another_recipe_is_refused_in_one_line(url, recipe, tmp_path):
    cid = submit(recipe, url, slides=1)
    text = recipe.read_text()
    assert text.count("slide_exchange_s: 30") == 1
    other = tmp_path / "other.yaml"
    other.write_text(text.replace("slide_exchange_s: 30", "slide_exchange_s: 31"))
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


def test_a_recipe_without_slides_to_capture_is_refused_before_it_claims(url, tmp_path):
    demo = ROOT / "recipes" / "demo.yaml"
    cid = submit(demo, url, slides=1)
    rc, out, err = finish(station(demo, url, cid, "demo", tmp_path / "runs"), timeout=120)
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert "needs a capture stage" in err
    queue = Queue(url)
    assert queue.status(cid)["slides"]["pending"] == 1
    queue.close()
