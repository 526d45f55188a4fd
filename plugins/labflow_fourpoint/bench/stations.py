"""``labflow bench stations``: one lab's campaign on 1 station, then on N, in simulated time.

Each station is a ``labflow station`` process with its own simulated robot, all sharing one
PostgreSQL queue and store: the throwaway server the tests use (``initdb`` and ``pg_ctl``),
or ``--db URL``. A station's robot runs its slides one after another, so the campaign's
simulated makespan is the longest station's: the sum of its sessions' simulated time, read
from the store. Used by ``tests/soak/test_station_soak.py`` too (the recipe, the stations).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

CAMPAIGN = Path(__file__).resolve().parents[3] / "recipes" / "photoconductivity-campaign.yaml"
SLIDE_CENTRE_MM = (60.0, 45.0)


def write_recipe(path: Path, rows: int = 1, cols: int = 3, k: int = 1, points: int = 10,
                 sightings: int = 8, calibrate: bool = True) -> Path:
    """The campaign recipe on small slides (``rows`` x ``cols`` films, ``k`` poses each,
    ``points``-point sweeps, ``sightings`` calibration sightings, no viewer), at ``path``.

    ``calibrate=False`` drops the bed camera's calibration of every slide (half a small
    slide's host time): the camera and the arm are then taken as the simulated bench's
    nominal ones, as ``calibration: simulated-bench`` says."""
    doc = yaml.safe_load(CAMPAIGN.read_text())
    lab = doc["devices"]["lab"]["params"]
    lab["slide"] = {"rows": rows, "cols": cols}
    grid = doc["layout"]["grid"]
    pitch = grid["pitch_mm"]
    grid.update(rows=rows, cols=cols, origin_mm=[SLIDE_CENTRE_MM[0] - (cols - 1) * pitch / 2,
                                                 SLIDE_CENTRE_MM[1] - (rows - 1) * pitch / 2])
    doc["effector"]["params"]["points"] = points
    stages = {s["stage"]: s for s in doc["pipeline"]}
    stages["predict_poses"]["params"]["k"] = k
    stages["calibrate"].setdefault("params", {})["sightings"] = sightings
    if not calibrate:
        doc["pipeline"].remove(stages["calibrate"])
        for name in ("rectify", "register"):
            stages[name]["params"]["calibration"] = "simulated-bench"
    doc["stream"]["sinks"] = []
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def labflow(*args: Any, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``labflow ARGS`` in a child process, as a user starts it."""
    return subprocess.Popen([sys.executable, "-m", "labflow", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


def submit(recipe: Path, url: str, slides: int) -> int:
    """``labflow campaign submit``: the new campaign's id."""
    done = subprocess.run([sys.executable, "-m", "labflow", "campaign", "submit", str(recipe),
                           "--db", url, "--slides", str(slides)], capture_output=True,
                          text=True, timeout=300)
    if done.returncode != 0:
        raise RuntimeError(f"campaign submit failed: {done.stderr.strip()}")
    return int(done.stdout)


def station(recipe: Path, url: str, campaign: int, name: str, out: Path,
            time_scale: float = 1e6, lease_s: float | None = None) -> subprocess.Popen:
    """``labflow station`` for ``campaign``, as station ``name`` (its robot)."""
    env = {"LABFLOW_LEASE_S": str(lease_s)} if lease_s is not None else None
    return labflow("station", recipe, "--db", url, "--campaign", campaign, "--name", name,
                   "--out", out, "--time-scale", time_scale, env=env)


def run_rows(url: str, campaign: int, sql: str) -> list[tuple[Any, ...]]:
    """``sql`` on the campaign's store run (its tables unqualified)."""
    import psycopg

    from labflow.campaigns import run_name
    from labflow.storage.postgresql import schema_name

    with psycopg.connect(url) as conn:
        conn.execute(f'SET search_path TO "{schema_name(run_name(campaign))}"')
        return conn.execute(sql).fetchall()


def status(url: str, campaign: int) -> dict[str, Any]:
    """``labflow campaign status``'s document."""
    from labflow.campaigns import Queue

    queue = Queue(url)
    try:
        return queue.status(campaign)
    finally:
        queue.close()


def run_campaign(recipe: Path, url: str, stations: int, slides: int, out: Path,
                 time_scale: float) -> dict[str, Any]:
    """Submit a campaign, run ``stations`` stations on it to the end; its figures."""
    import time

    cid = submit(recipe, url, slides)
    t0 = time.perf_counter()
    procs = {f"robot-{n}": station(recipe, url, cid, f"robot-{n}", out / f"c{cid}", time_scale)
             for n in range(1, stations + 1)}
    for name, proc in procs.items():
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"station {name} failed ({proc.returncode}): "
                               f"{err.strip().splitlines()[-1] if err.strip() else ''}")
    wall = time.perf_counter() - t0
    doc = status(url, cid)
    per_station = {name: {"slides": s["slides_done"], "sim_s": s["sim_s"]}
                   for name, s in doc["stations"].items()}
    return {"campaign": cid, "stations": stations, "slides": doc["slides"]["done"],
            "measurements": doc["measurements"], "wall_s": round(wall, 1),
            "makespan_sim_s": max(s["sim_s"] for s in per_station.values()),
            "robot_sim_s": round(sum(s["sim_s"] for s in per_station.values()), 3),
            "per_station": per_station}


TARGET = 0.3  # issue 22: N stations in at most 0.3x one station's simulated time


def run(args: Any) -> int:
    """``labflow bench stations``: 1 station, then ``--stations`` stations, side by side."""
    import json
    import tempfile

    from labflow.errors import UsageError
    from labflow.storage import is_postgresql, mask
    from labflow.tables import format_table

    if args.stations < 2 or args.slides < args.stations:
        raise UsageError("--stations must be 2 or more and --slides at least --stations")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise UsageError(f"{args.json}: its folder does not exist")
    if args.db and not is_postgresql(args.db):
        raise UsageError(f"--db must be a postgresql:// URL, not {mask(args.db)!r}")
    with tempfile.TemporaryDirectory() as tmp:
        recipe = write_recipe(Path(tmp) / "stations.yaml", args.rows, args.cols, args.k)
        if args.db:
            columns = [run_campaign(recipe, args.db, n, args.slides, Path(tmp), args.time_scale)
                       for n in (1, args.stations)]
        else:
            from labflow.testing.postgres import Unavailable, throwaway_server

            try:
                with throwaway_server() as server:
                    url = server.new_database()
                    columns = [run_campaign(recipe, url, n, args.slides, Path(tmp),
                                            args.time_scale) for n in (1, args.stations)]
            except Unavailable as exc:
                raise UsageError(f"bench stations needs --db URL here: {exc}") from None
    one, many = columns
    ratio = many["makespan_sim_s"] / one["makespan_sim_s"]
    print(f"{args.slides} slides of {args.rows} x {args.cols} films, k = {args.k}; simulated "
          f"makespan = the busiest station's simulated time; target <= {TARGET}x")
    print(format_table(
        ("stations", "slides", "measurements", "makespan sim s", "x one", "robots' sim s",
         "wall s", "slides per station"),
        [(c["stations"], c["slides"], c["measurements"], c["makespan_sim_s"],
          round(c["makespan_sim_s"] / one["makespan_sim_s"], 3), c["robot_sim_s"], c["wall_s"],
          " ".join(str(s["slides"]) for s in c["per_station"].values())) for c in columns]))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"one": one, "many": many, "ratio": round(ratio, 3), "target": TARGET}, indent=1))
    return 0
