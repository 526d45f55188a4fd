"""Runs as a user starts them, in subprocesses: kill -9, SIGINT, resume, time scales, export."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = (ROOT / "recipes" / "demo.yaml").read_text()


def demo_variant(tmp_path: Path, rows: int, cols: int, name: str = "demo.yaml") -> Path:
    """The demo recipe on a smaller grid (same devices, effector and stages)."""
    text = DEMO.replace("grid: {rows: 5, cols: 8,", f"grid: {{rows: {rows}, cols: {cols},")
    assert text != DEMO
    path = tmp_path / name
    path.write_text(text)
    return path


def labflow(*args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "labflow", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
        **kw,
    )


def committed(run_dir: Path, url: str | None = None) -> set[tuple[str, int]]:
    return set(measured(run_dir, url))


def measured(run_dir: Path, url: str | None = None) -> list[tuple[str, int]]:
    """Every committed (film, pose) row: in the run's SQLite file, or its PostgreSQL schema."""
    if url:
        import psycopg

        with psycopg.connect(url) as pg:
            table = f'"run:{run_dir.name}".measurements'
            exists = pg.execute("SELECT to_regclass(%s)", (table,)).fetchone()[0]
            return pg.execute(f"SELECT film, idx FROM {table}").fetchall() if exists else []
    db_path = run_dir / "store.sqlite"
    if not db_path.exists():
        return set()
    db = sqlite3.connect(db_path)
    try:
        rows = db.execute("SELECT film, idx FROM measurements").fetchall()
    except sqlite3.OperationalError:  # killed before the schema was written
        rows = []
    db.close()
    return [(f, i) for f, i in rows]


def wait_for_rows(proc: subprocess.Popen, run_dir: Path, at_least: int, timeout: float = 60,
                  url: str | None = None):
    deadline = time.monotonic() + timeout
    while len(committed(run_dir, url)) < at_least:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.stderr.read()}")
        assert time.monotonic() < deadline, "the run made no progress"
        time.sleep(0.05)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request) -> str | None:
    """None: the run's own SQLite file; else a fresh PostgreSQL database given with --db."""
    if request.param == "sqlite":
        return None
    return request.getfixturevalue("postgresql").new_database()


def test_kill_minus_nine_then_resume_measures_every_pose_exactly_once(tmp_path, store_url):
    recipe = demo_variant(tmp_path, 3, 4)  # 12 films x 6 poses
    db = ["--db", store_url] if store_url else []
    run_dir = tmp_path / "run"
    expected = {(f"{r}{c}", i) for r in "ABC" for c in range(1, 5) for i in range(6)}
    seen: set[tuple[str, int]] = set()
    # Kill at several moments: before anything is committed, then after growing counts.
    for rows_before_kill in [0, 5, 20, 41]:
        args = ["run", str(recipe), "--time-scale", "200", *db]
        # A run killed before it made its directory is started afresh, as a user would.
        args += ["--resume" if run_dir.exists() else "--out", str(run_dir)]
        proc = labflow(*args)
        if rows_before_kill:
            wait_for_rows(proc, run_dir, rows_before_kill, url=store_url)
        else:
            time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        now = committed(run_dir, store_url)
        assert seen <= now, "a committed measurement was lost"
        seen = now
    final = labflow("run", str(recipe), "--time-scale", "1000", "--resume", str(run_dir), *db)
    out, err = final.communicate(timeout=120)
    assert final.returncode == 0, err
    pairs = measured(run_dir, store_url)
    assert len(pairs) == len(expected) and set(pairs) == expected
    assert (run_dir / "store.sqlite").exists() == (store_url is None)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["measurements"] == 72 and summary["films"] == 12
    assert summary["state"] == "finished"


def test_sigint_without_a_terminal_makes_safe_and_stops_resumably(tmp_path):
    recipe = demo_variant(tmp_path, 2, 4)
    run_dir = tmp_path / "run"
    safe_log = tmp_path / "safe.log"
    env = {"LABFLOW_TEST_SAFE_LOG": str(safe_log)}
    proc = labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "100", env=env)
    wait_for_rows(proc, run_dir, 3)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    assert "stopped safely" in err and "--resume" in err
    assert safe_log.read_text().split() == ["stopped"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["state"] == "stopped" and 3 <= summary["measurements"] < 48
    resumed = labflow("run", str(recipe), "--resume", str(run_dir), "--time-scale", "1000", env=env)
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err
    assert json.loads((run_dir / "summary.json").read_text())["measurements"] == 48
    assert safe_log.read_text().split() == ["stopped", "finished"]


def test_simulated_duration_is_the_same_at_time_scales_10_and_1000(tmp_path):
    recipe = demo_variant(tmp_path, 2, 2)  # 24 contacts, ~50 simulated seconds
    sims = []
    for scale in ("10", "1000"):
        run_dir = tmp_path / f"run{scale}"
        proc = labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", scale)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        sims.append(json.loads((run_dir / "summary.json").read_text())["sim_s"])
    assert sims[0] > 30
    assert sims[1] == pytest.approx(sims[0], rel=0.01)


def test_resume_refuses_a_changed_recipe_unless_forced(tmp_path):
    recipe = demo_variant(tmp_path, 1, 2)
    run_dir = tmp_path / "run"
    proc = labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6")
    assert proc.wait(timeout=60) == 0
    changed = demo_variant(tmp_path, 1, 2, "changed.yaml")
    changed.write_text(changed.read_text().replace("seed: 1", "seed: 2"))
    proc = labflow("run", str(changed), "--resume", str(run_dir))
    _, err = proc.communicate(timeout=60)
    # It says what changed and how to go on, with no Python class name.
    assert proc.returncode == 1 and "recipe changed" in err, err
    assert "-seed: 1" in err and "+seed: 2" in err and "--force" in err, err
    assert "StopRunSetup" not in err and "Error" not in err, err
    assert len(err.strip().splitlines()) <= 6, err
    proc = labflow("run", str(changed), "--resume", str(run_dir), "--force")
    assert proc.wait(timeout=60) == 0


def test_export_writes_one_row_per_measurement_with_metadata_and_fields(tmp_path):
    recipe = demo_variant(tmp_path, 1, 3)
    run_dir = tmp_path / "run"
    assert labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6").wait(60) == 0
    out_csv = tmp_path / "out.csv"
    proc = labflow("export", str(run_dir), "--out", str(out_csv))
    assert proc.wait(timeout=60) == 0
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 18
    for col in ("film", "pose", "x_mm", "y_mm", "yaw_deg", "valid", "composition", "reading"):
        assert col in rows[0]
    assert {r["composition"] for r in rows} == {"0.0", "0.5", "1.0"}
    assert all(0.4 < float(r["reading"]) < 1.6 for r in rows)
    bad = labflow("export", str(tmp_path / "nothing"), "--out", str(out_csv))
    _, err = bad.communicate(timeout=60)
    assert bad.returncode == 1 and "no labflow run here" in err


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}


def test_resuming_a_finished_run_changes_nothing(tmp_path):
    recipe = demo_variant(tmp_path, 1, 2)
    run_dir = tmp_path / "run"
    assert labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6").wait(60) == 0
    before = _snapshot(run_dir)
    assert "summary.json" in before and "store.sqlite" in before
    proc = labflow("run", str(recipe), "--resume", str(run_dir), "--time-scale", "1e6")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "already finished" in out and "12 measurements" in out, out
    assert _snapshot(run_dir) == before  # no session, no run-2.rrd, the same summary
    db = sqlite3.connect(run_dir / "store.sqlite")
    assert db.execute("SELECT COUNT(*) FROM sessions").fetchone()[0] == 1


def test_a_damaged_store_is_named_with_how_to_recover_it(tmp_path):
    recipe = demo_variant(tmp_path, 1, 2)
    run_dir = tmp_path / "run"
    proc = labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6")
    proc.wait(60)
    db = sqlite3.connect(run_dir / "store.sqlite")
    db.execute("UPDATE sessions SET outcome = 'stopped'")  # as if stopped: there is work left
    db.commit()
    db.close()
    store = run_dir / "store.sqlite"
    data = bytearray(store.read_bytes())
    page = int.from_bytes(data[16:18], "big")
    data[100:page] = bytes(range(256)) * ((page - 100) // 256) + bytes((page - 100) % 256)
    store.write_bytes(bytes(data))  # the schema page is garbage; the header is intact
    proc = labflow("run", str(recipe), "--resume", str(run_dir))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert str(store) in err and f"sqlite3 {store} .recover" in err, err
    assert "DatabaseError" not in err and "Error:" not in err, err
    assert len(err.strip().splitlines()) == 1, err
