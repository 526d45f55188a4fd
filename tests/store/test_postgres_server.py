"""The throwaway PostgreSQL server that the store's tests run against."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from labflow.testing.postgres import find_bindir

psycopg = pytest.importorskip("psycopg")


def test_the_server_answers_with_its_password_and_refuses_a_wrong_one(postgresql):
    with psycopg.connect(postgresql.url(), connect_timeout=10) as conn:
        assert conn.execute("SELECT current_user").fetchone() == ("labflow",)
    with pytest.raises(psycopg.OperationalError, match="password authentication failed"):
        psycopg.connect(postgresql.url(password="wrong"), connect_timeout=10)


def test_a_new_database_is_empty_and_reachable_from_pg_variables(postgresql, monkeypatch):
    url = postgresql.new_database()
    name = url.split("/")[3].split("?")[0]
    for key, value in postgresql.env(name).items():
        monkeypatch.setenv(key, value)
    with psycopg.connect("", connect_timeout=10) as conn:
        assert conn.execute("SELECT current_database()").fetchone() == (name,)
        tables = conn.execute("SELECT count(*) FROM pg_tables WHERE schemaname = 'public'")
        assert tables.fetchone() == (0,)


@pytest.mark.skipif(not Path("/usr/lib/postgresql").is_dir(), reason="no Debian PostgreSQL")
def test_debians_server_binaries_are_found_without_path(monkeypatch):
    monkeypatch.setenv("PATH", "")
    bindir = find_bindir()
    assert bindir is not None and bindir.parent.parent == Path("/usr/lib/postgresql")
    assert (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file()


def test_without_server_binaries_a_test_is_skipped_saying_why(tmp_path):
    (tmp_path / "conftest.py").write_text(
        "import labflow.testing.postgres as pg\npg.find_bindir = lambda: None\n")
    (tmp_path / "test_uses_it.py").write_text("def test_it(postgresql):\n    pass\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-rs", "-p", "no:cacheprovider",
                           str(tmp_path)], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout
    assert "1 skipped" in proc.stdout
    assert "PostgreSQL server binaries (initdb, pg_ctl) not found" in proc.stdout, proc.stdout
