"""Versioned schema migrations, one folder per store backend: ``<backend>/NNNN_what.sql``.

A store records the newest version it has applied (SQLite: ``PRAGMA user_version``;
PostgreSQL: a ``schema_version`` table) and applies the rest in order, each in one transaction,
when it opens. A store at a version newer than any file here is refused: this labflow would
not know its tables. A new migration is a new file with the next number in every folder.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from importlib import resources

from labflow.storage import Execute, StoreError

_NAME = re.compile(r"(\d{4})_[\w-]+\.sql")


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    sql: str

    def statements(self) -> list[str]:
        """The script's statements, one each (a ``;`` ends a statement only at a line's end)."""
        body = "\n".join(line for line in self.sql.splitlines()
                         if not line.lstrip().startswith("--"))
        return [s.strip() for s in re.split(r";\s*\n", body + "\n") if s.strip()]


def migrations(backend: str) -> list[Migration]:
    """Every migration of ``backend`` ("sqlite" or "postgresql"), oldest first."""
    found = []
    for entry in resources.files(__package__).joinpath(backend).iterdir():
        match = _NAME.fullmatch(entry.name)
        if match:
            found.append(Migration(int(match.group(1)), entry.name, entry.read_text()))
    found.sort(key=lambda m: m.version)
    if [m.version for m in found] != list(range(1, len(found) + 1)):
        raise RuntimeError(f"labflow's {backend} migrations are not numbered 1, 2, 3...")
    return found


def upgrade(backend: str, where: str, transaction: Callable[[], AbstractContextManager[Execute]],
            version: Callable[[Execute], int], mark: Callable[[Execute, int], object]) -> None:
    """Bring a store to the newest version, in one transaction that holds the store's lock
    (so two stations opening one store at once migrate it once); refuse a newer store.

    ``version(run)`` reads the store's version and ``mark(run, n)`` records one.
    """
    known = migrations(backend)
    with transaction() as run:
        current = version(run)
        if current > len(known):
            raise StoreError(
                f"{where}: its store schema is version {current}, newer than this labflow "
                f"knows ({len(known)}); upgrade labflow to open it")
        for migration in known[current:]:
            for statement in migration.statements():
                run(statement, ())
            mark(run, migration.version)
