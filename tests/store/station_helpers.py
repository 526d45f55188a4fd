"""What the station tests share: stations run as subprocesses on a real PostgreSQL server, and
queries of their campaign (the tests are split over two files, so that two test workers share
their time; the fixtures are in conftest.py)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

psycopg = pytest.importorskip("psycopg")

from labflow.campaigns import run_name  # noqa: E402  (needs psycopg)
from labflow.storage.postgresql import schema_name  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCALE = "1000000"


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
