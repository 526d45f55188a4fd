"""The throwaway PostgreSQL server that the store's tests run against."""

from __future__ import annotations

import pytest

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
