"""A run kept in a real PostgreSQL server, as a user starts it; and the bad input around it."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from labflow.migrations import migrations
from labflow.store import Store, StoreError
from labflow.testing.postgres import PASSWORD

psycopg = pytest.importorskip("psycopg")

ROOT = Path(__file__).resolve().parents[2]


def small_demo(tmp_path: Path, store: str | None = None) -> Path:
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    text = text.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 1, cols: 2,")
    if store:
        assert "output:\n  dir: runs\n" in text
        text = text.replace("output:\n", f"output:\n  store: {json.dumps(store)}\n")
    path = tmp_path / "demo.yaml"
    path.write_text(text)
    return path


def labflow(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labflow", *args], capture_output=True,
                          text=True, timeout=120, env={**os.environ, **(env or {})})


def test_a_recipe_keeps_its_run_in_postgresql_with_credentials_from_pg_variables(
        tmp_path, postgresql):
    url = postgresql.new_database()
    name = url.split("/")[3].split("?")[0]
    env = postgresql.env(name)  # host, user and password only in PG* variables
    recipe = small_demo(tmp_path, store=f"postgresql:///{name}")
    run_dir = tmp_path / "station-1"
    done = labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6", env=env)
    assert done.returncode == 0, done.stderr
    assert not (run_dir / "store.sqlite").exists()
    with psycopg.connect(url) as db:
        rows = db.execute('SELECT film, idx FROM "run:station-1".measurements').fetchall()
        version = db.execute('SELECT max(version) FROM "run:station-1".schema_version')
        assert version.fetchone() == (len(migrations("postgresql")),)  # every one applied
    assert sorted(rows) == [(f, i) for f in ("A1", "A2") for i in range(6)]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["measurements"] == 12 and summary["state"] == "finished"
    # Export reads it back from the database; a resume of the finished run changes nothing.
    out = tmp_path / "out.csv"
    exported = labflow("export", str(run_dir), "--db", url, "--out", str(out))
    assert exported.returncode == 0, exported.stderr
    assert len(list(csv.DictReader(out.open()))) == 12
    again = labflow("run", str(recipe), "--resume", str(run_dir), env=env)
    assert again.returncode == 0 and "already finished (12 measurements)" in again.stdout


def test_a_resume_without_the_url_is_refused_not_started_afresh(tmp_path, postgresql):
    url = postgresql.new_database()
    recipe = small_demo(tmp_path)
    run_dir = tmp_path / "run"
    assert labflow("run", str(recipe), "--out", str(run_dir), "--db", url,
                   "--time-scale", "1e6").returncode == 0
    proc = labflow("run", str(recipe), "--resume", str(run_dir))
    assert proc.returncode == 1 and "give its URL with --db" in proc.stderr, proc.stderr
    assert PASSWORD not in proc.stderr and "***" in proc.stderr
    assert not (run_dir / "store.sqlite").exists()


def _one_line_without_the_password(proc: subprocess.CompletedProcess, secret: str) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == 1, proc
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert secret not in err and secret not in proc.stdout, err
    assert "Error" not in err and "psycopg" not in err, err  # no class or module names
    return err


def test_a_wrong_password_is_one_line_naming_it_and_never_printed(tmp_path, postgresql):
    wrong = "not-the-Secret-42"
    url = postgresql.url(password=wrong)
    proc = labflow("run", str(small_demo(tmp_path)), "--out", str(tmp_path / "r"), "--db", url)
    err = _one_line_without_the_password(proc, wrong)
    assert "password authentication failed" in err and "labflow:***@" in err, err


def test_an_unreachable_database_is_one_line_naming_it(tmp_path, postgresql):
    secret = "hunter2-xyz"
    cases = {  # nothing listens on this socket folder, nor on 127.0.0.1's port 9
        f"postgresql://labflow:{secret}@/postgres?host={tmp_path}": "No such file",
        f"postgresql://labflow:{secret}@127.0.0.1:9/postgres": "Connection refused",
    }
    for url, why in cases.items():
        proc = labflow("run", str(small_demo(tmp_path)), "--out", str(tmp_path / "r"),
                       "--db", url)
        err = _one_line_without_the_password(proc, secret)
        assert "cannot open the store at" in err and why in err, err


def test_a_password_in_a_recipe_is_refused_in_one_line(tmp_path):
    recipe = small_demo(tmp_path, store="postgresql://lab:s3cret-pw@db.example/labflow")
    for args in (["check", str(recipe)], ["run", str(recipe), "--dry-run"]):
        proc = labflow(*args)
        assert proc.returncode == 1, proc
        assert "password does not belong in a recipe" in proc.stderr, proc.stderr
        assert "s3cret-pw" not in proc.stderr and "Traceback" not in proc.stderr


def test_a_postgresql_store_newer_than_this_labflow_is_refused(tmp_path, postgresql):
    url = postgresql.new_database()
    Store(tmp_path / "run", url=url).close()
    with psycopg.connect(url) as db:
        db.execute('INSERT INTO "run:run".schema_version VALUES (7)')
    with pytest.raises(StoreError, match="schema is version 7, newer than this labflow") as e:
        Store(tmp_path / "run", url=url)
    assert "\n" not in str(e.value) and PASSWORD not in str(e.value)


def test_two_runs_in_one_database_keep_their_rows_apart(tmp_path, postgresql):
    from labflow.geometry import Pose
    from labflow.protocols import Measurement

    url = postgresql.new_database()
    a, b = Store(tmp_path / "a", url=url), Store(tmp_path / "b", url=url)
    a.record("s", Measurement("A1", 0, Pose(0.0, 0.0, 0.0), "measured", True))
    b.record("s", Measurement("A1", 0, Pose(1.0, 0.0, 0.0), "measured", True))
    assert a.done("s") == b.done("s") == {("A1", 0)}
    assert [r["x_mm"] for r in a.measurements()] == [0.0]
    assert [r["x_mm"] for r in b.measurements()] == [1.0]
    a.close()
    b.close()


def test_a_db_url_on_the_command_line_overrides_the_recipes_store(tmp_path, postgresql):
    url = postgresql.new_database()
    recipe = small_demo(tmp_path, store=f"postgresql://labflow@/nowhere?host={tmp_path}")
    proc = labflow("run", str(recipe), "--out", str(tmp_path / "r"), "--time-scale", "1e6")
    assert proc.returncode == 1 and "cannot open the store" in proc.stderr  # the recipe's
    proc = labflow("run", str(recipe), "--out", str(tmp_path / "r"), "--time-scale", "1e6",
                   "--db", url)
    assert proc.returncode == 0, proc.stderr
    with psycopg.connect(url) as db:
        assert db.execute('SELECT count(*) FROM "run:r".measurements').fetchone() == (12,)


def test_a_sqlite_run_is_not_continued_in_postgresql(tmp_path, postgresql):
    recipe = small_demo(tmp_path)
    run_dir = tmp_path / "run"
    assert labflow("run", str(recipe), "--out", str(run_dir), "--time-scale", "1e6").returncode == 0
    proc = labflow("run", str(recipe), "--resume", str(run_dir), "--db", postgresql.url())
    assert proc.returncode == 1 and "kept in its store.sqlite, not in PostgreSQL" in proc.stderr
    assert PASSWORD not in proc.stderr
