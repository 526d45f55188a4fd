"""The lab soak (issue 22): 4 stations on one campaign of 12 slides in a real PostgreSQL,
SIGKILLed 10 times in all at seeded random moments, each restarted under its own name.

At the end every slide is done, every planned pose is exactly one row, every row committed
before a kill is still there with the same values, and ``campaign status`` agrees with the
rows. Tiny slides (3 films, one pose each, no bed calibration) and a 2 s lease keep it short.
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

psycopg = pytest.importorskip("psycopg")

from labflow.station import station_seed  # noqa: E402
from labflow_fourpoint.bench import stations as lab  # noqa: E402
from labflow_sim.realism import BenchConfig  # noqa: E402

SLIDES, NAMES, KILLS, LEASE_S = 12, [f"robot-{n}" for n in range(1, 5)], 10, 2.0
# Simulated seconds per wall second. Unpaced, a fast host measures a tiny slide's three poses
# in well under a second, and no kill lands between its commits; paced, a pose takes ~1 s.
TIME_SCALE = 20.0
# A measurement's every value, its arrays by digest: what "not rewritten" compares.
ROWS = ("SELECT m.id, m.batch, m.film, m.idx, m.x, m.y, m.yaw, m.status, m.valid, m.reason, "
        "m.fields, m.t_sim, m.session, (SELECT string_agg(a.name || ':' || md5(a.data), ',' "
        "ORDER BY a.name) FROM arrays a WHERE a.measurement = m.id) FROM measurements m")


def _query(url: str, cid: int, sql: str) -> list[tuple]:
    """``sql`` on the campaign's store run; no rows before a station has made its tables."""
    try:
        return lab.run_rows(url, cid, sql)
    except psycopg.errors.UndefinedTable:
        return []


def _rows(url: str, cid: int) -> set[tuple]:
    return set(_query(url, cid, ROWS))


def _held(conn, cid: int, station: str) -> set[tuple[int, int]]:
    """The (slide, claim number) of every slide claimed in ``station``'s name just now."""
    return set(conn.execute("SELECT slide, claims FROM labflow.slides WHERE campaign = %s AND "
                            "station = %s AND state = 'claimed'", (cid, station)).fetchall())


def _progress(url: str, cid: int, slide: int) -> tuple[int, int]:
    """(measured, planned) poses of ``slide`` so far."""
    got = _query(url, cid, f"SELECT (SELECT COUNT(*) FROM measurements WHERE batch = '{slide}'),"
                 f" (SELECT COUNT(*) FROM targets WHERE batch = '{slide}' AND status = 'planned')")
    return (int(got[0][0]), int(got[0][1])) if got else (0, 0)


def test_four_stations_killed_ten_times_finish_the_campaign_with_every_pose_once(
        postgresql, tmp_path):
    t0 = time.monotonic()
    url = postgresql.new_database()
    recipe = lab.write_recipe(tmp_path / "soak.yaml", calibrate=False)
    cid = lab.submit(recipe, url, SLIDES)
    out = tmp_path / "runs"

    def start(name: str):
        return lab.station(recipe, url, cid, name, out, time_scale=TIME_SCALE, lease_s=LEASE_S)

    procs = {name: start(name) for name in NAMES}
    rng = np.random.default_rng(22)
    # Each station is killed 2 or 3 times (10 in all), each a seeded moment after its process
    # claimed a slide: 0-6 s after the claim (starting, imaging, planning), or, for every
    # other kill, 0-0.5 s after the slide's first measurement is committed (measuring).
    kills = dict(zip(rng.permutation(NAMES), (3, 3, 2, 2), strict=True))
    measuring = iter(rng.permutation([True, False] * (KILLS // 2)))
    plan = {name: [(m, rng.uniform(0.0, 0.5 if m else 6.0)) for m in
                   (bool(next(measuring)) for _ in range(kills[name]))] for name in NAMES}
    before_kills: list[set[tuple]] = []
    at_kill: list[tuple[int, int]] = []
    conn = psycopg.connect(url, autocommit=True)
    stale = dict.fromkeys(NAMES, set())  # claims left by a killed process, not the new one's
    claimed: dict[str, tuple[float, int]] = {}  # station -> (since when, slide) it counts
    try:
        while any(plan.values()):
            for name, delays in plan.items():
                if not delays:
                    continue
                after_commit, delay = delays[0]
                if name not in claimed:
                    fresh = _held(conn, cid, name) - stale[name]
                    if fresh:
                        claimed[name] = (-1.0 if after_commit else time.monotonic(),
                                         min(fresh)[0])
                    continue
                since, slide = claimed[name]
                if since < 0 and _progress(url, cid, slide)[0] > 0:
                    claimed[name] = since, slide = time.monotonic(), slide
                if since < 0 or time.monotonic() - since < delay:
                    continue
                proc = procs[name]
                assert proc.poll() is None, f"{name} ended before its kill: {proc.communicate()}"
                at_kill.append(_progress(url, cid, slide))
                before_kills.append(_rows(url, cid))
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=30)
                stale[name] = _held(conn, cid, name)
                del claimed[name]
                procs[name] = start(name)  # the same robot, back under its own name
                delays.pop(0)
            time.sleep(0.1)
        results = {name: proc.communicate(timeout=240) for name, proc in procs.items()}
    finally:
        conn.close()
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    for name, (_out, err) in results.items():
        assert procs[name].returncode == 0, f"{name}: {err}"
    assert len(before_kills) == KILLS

    # Some kills land mid-slide, with part of a slide committed, for the soak to count.
    mid = [k for k in at_kill if 0 < k[0] < k[1]]
    assert len(mid) >= 2, at_kill

    # Every slide done; every planned pose exactly one row (the database refuses a twin).
    status = lab.status(url, cid)
    assert status["slides"] == {"pending": 0, "claimed": 0, "done": SLIDES}
    planned = lab.run_rows(url, cid, "SELECT batch, film, idx FROM targets "
                                     "WHERE status = 'planned'")
    measured = lab.run_rows(url, cid, "SELECT batch, film, idx FROM measurements")
    assert sorted(measured) == sorted(planned) and len(set(measured)) == len(measured)
    assert {b for b, _, _ in planned} == {str(n) for n in range(1, SLIDES + 1)}

    # Nothing measured before a kill is lost or rewritten: the same row, the same values.
    final = _rows(url, cid)
    for n, kept in enumerate(before_kills):
        assert kept <= final, f"kill {n + 1}: {len(kept - final)} rows lost or changed"
    assert len(before_kills[-1]) > 0

    # `campaign status` agrees with the rows and with who finished each slide.
    assert status["measurements"] == len(final)
    finished_by = dict(lab.run_rows(url, cid, "SELECT station, COUNT(*) FROM labflow.slides "
                                    f"WHERE campaign = {cid} GROUP BY station"))
    assert {n: s["slides_done"] for n, s in status["stations"].items() if s["slides_done"]} \
        == finished_by
    assert set(status["stations"]) == set(NAMES)

    # Each station was its own robot: its lab's bench errors are its seed's.
    benches = {}
    for name in finished_by:
        doc = json.loads((out / name / f"campaign-{cid}" / "sim-truth" / "bench.json")
                         .read_text())
        assert doc["errors"] == BenchConfig().draw(station_seed(name)).summary(), name
        benches[name] = json.dumps(doc["errors"], sort_keys=True)
    assert len(set(benches.values())) == len(benches)
    print(f"soak: {time.monotonic() - t0:.1f} s wall; at kill (measured, planned): {at_kill}")
