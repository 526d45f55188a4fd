"""The lab's backend: one PostgreSQL database shared by every station, one schema per run.

Each run's tables live in a schema named after its run directory (``run:NAME``), so the
store's SQL is the same as on SQLite and runs never see each other's rows. Connections come
from a small pool (psycopg_pool) whose connections are set to that schema. Every commit is
durable when it returns (PostgreSQL's ``synchronous_commit`` stays on), which is what both of
the recipe's ``synchronous`` levels ask for.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from labflow.migrations import upgrade
from labflow.storage import Execute, StoreError, mask, scrub

CONNECT_TIMEOUT_S = 10
_MAX_IDENTIFIER = 63  # bytes: PostgreSQL's limit on a schema's name


def schema_name(run: str) -> str:
    """The schema that holds run ``run``'s tables (a long name is cut and made unique)."""
    name = f"run:{run}"
    if len(name.encode()) <= _MAX_IDENTIFIER:
        return name
    digest = hashlib.sha256(run.encode()).hexdigest()[:10]
    return f"{name.encode()[:_MAX_IDENTIFIER - 11].decode(errors='ignore')}~{digest}"


def _reason(exc: Exception, url: str) -> str:
    """A driver's error as one line (what failed, then libpq's hint), its password masked."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()] or ["no reason given"]
    text = lines[0].rsplit("failed: ", 1)[-1].removeprefix("FATAL:").strip()
    hints = [ln[0].lower() + ln[1:] for ln in lines[1:] if ln.endswith("?")]
    return scrub("; ".join([text, *hints]), url)


def connect(url: str, **options: Any) -> Any:
    """A psycopg connection to ``url``, or a one-line :class:`StoreError` saying why not."""
    try:
        import psycopg
    except ImportError:
        raise StoreError("a postgresql:// store needs psycopg: "
                         "pip install 'labflow[postgresql]'") from None
    try:
        return psycopg.connect(url, connect_timeout=CONNECT_TIMEOUT_S, **options)
    except psycopg.Error as exc:
        raise StoreError(f"cannot open the store at {mask(url)}: {_reason(exc, url)}") from None


class PostgresBackend:
    def __init__(self, url: str, run: str) -> None:
        connect(url).close()  # reachable, and the password is right: else one clear line
        import psycopg
        from psycopg import sql
        from psycopg_pool import ConnectionPool

        self.url, self.schema = url, schema_name(run)
        self.where = f"{mask(url)} (run {run})"
        self._psycopg = psycopg
        self._search_path = sql.SQL("SET search_path TO {}").format(sql.Identifier(self.schema))
        self.pool = ConnectionPool(
            url, min_size=1, max_size=4, open=False, configure=self._configure,
            kwargs={"connect_timeout": CONNECT_TIMEOUT_S}, name=f"labflow {self.schema}")
        try:
            self.pool.open(wait=True, timeout=CONNECT_TIMEOUT_S * 2)
            self._migrate()
        except BaseException:
            self.pool.close()
            raise

    def _configure(self, conn: Any) -> None:
        conn.execute(self._search_path)
        conn.commit()

    @staticmethod
    def sql(statement: str) -> str:
        """The store writes ``?`` parameters (SQLite's style); psycopg's are ``%s``."""
        return statement.replace("?", "%s")

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self.transaction() as run:
            return run(sql, params)

    @contextmanager
    def transaction(self) -> Iterator[Execute]:
        # The pool commits a connection's transaction when the block ends, or rolls it back.
        with self.pool.connection() as conn:
            try:
                yield self._executor(conn)
            except self._psycopg.OperationalError as exc:
                raise StoreError(f"the store at {mask(self.url)} failed: "
                                 f"{_reason(exc, self.url)}") from None

    def _executor(self, conn: Any) -> Execute:
        def run(sql: str, params: Sequence[Any]) -> list[tuple[Any, ...]]:
            cur = conn.execute(self.sql(sql), params or None)
            return cur.fetchall() if cur.description else []

        return run

    def close(self) -> None:
        self.pool.close()

    def _migrate(self) -> None:
        from psycopg import sql

        @contextmanager
        def locked() -> Iterator[Execute]:
            with self.pool.connection() as conn:
                # One opener at a time creates and upgrades a run's schema.
                conn.execute("SELECT pg_advisory_xact_lock(hashtext(%s))", (self.schema,))
                conn.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(
                    sql.Identifier(self.schema)))
                conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER)")
                yield self._executor(conn)

        upgrade("postgresql", self.where, locked,
                lambda run: int(run("SELECT COALESCE(MAX(version), 0) FROM schema_version",
                                    ())[0][0]),
                lambda run, version: run("INSERT INTO schema_version VALUES (?)",
                                         (version,)))
