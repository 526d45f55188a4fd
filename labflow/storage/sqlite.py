"""The embedded backend: one SQLite file per run directory, in WAL mode.

``synchronous=NORMAL`` (default) survives a killed process: a committed transaction is in the
WAL before ``commit`` returns. ``synchronous=FULL`` also fsyncs the WAL on every commit, so it
survives power loss, at a cost measured by ``labflow bench engine``.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from labflow.migrations import migrations, upgrade
from labflow.storage import Execute, StoreError

# SQLite's codes for a file whose pages are not a sound database.
_DAMAGED = ("SQLITE_CORRUPT", "SQLITE_NOTADB")


def damaged(path: Path, exc: sqlite3.DatabaseError) -> StoreError | None:
    """The error to show for a store that SQLite finds damaged; None for any other error."""
    if getattr(exc, "sqlite_errorname", "") not in _DAMAGED:
        return None
    return StoreError(
        f"{path} is damaged ({exc}); recover what it holds into a new file with: "
        f"sqlite3 {path} .recover | sqlite3 {path.with_name('recovered.sqlite')}"
    )


class SQLiteBackend:
    def __init__(self, path: Path, level: str) -> None:
        self.path, self.where = path, str(path)
        self.db = sqlite3.connect(path, isolation_level=None)
        try:
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute(f"PRAGMA synchronous={level}")
            self._migrate()
        except sqlite3.DatabaseError as exc:
            self.db.close()
            raise damaged(self.path, exc) or exc from None

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        return self.db.execute(sql, params).fetchall()

    @contextmanager
    def transaction(self) -> Iterator[Execute]:
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.rows
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    def close(self) -> None:
        self.db.close()

    def _migrate(self) -> None:
        if self.rows("PRAGMA user_version")[0][0] == len(migrations("sqlite")):
            return  # up to date: no write lock needed (a reader of a running run never waits)
        upgrade("sqlite", self.where, self.transaction,
                lambda run: int(run("PRAGMA user_version", ())[0][0]),
                lambda run, version: run(f"PRAGMA user_version = {version}", ()))
