"""Where a run's store lives: SQLite in the run directory (the default), or a lab's shared
PostgreSQL database (``output.store: postgresql://...`` or ``labflow run --db URL``).

:class:`labflow.store.Store` holds all of the store's SQL, written once for both. A backend
only connects, runs a statement, groups statements into one transaction, and applies its
migrations; the two dialects' differences live in the migration files and in
:meth:`Backend.sql` (the parameter style).

Credentials come from the URL or the usual ``PG*`` variables (``PGPASSWORD``, ``~/.pgpass``),
never from a recipe in plain text. Every URL shown to the user has its password masked.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from typing import Annotated, Any, Protocol
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from pydantic import AfterValidator

from labflow.errors import UsageError

Execute = Callable[[str, Sequence[Any]], list[tuple[Any, ...]]]
SCHEMES = ("postgresql", "postgres")


class StoreError(UsageError):
    """The store cannot be used as asked (the message says what to do)."""


class Backend(Protocol):
    """What the store needs of a database."""

    where: str  # for messages: a path, or a masked URL and the run's name

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        """Run one statement on its own and return its rows (none for a write)."""
        ...

    def transaction(self) -> AbstractContextManager[Execute]:
        """``with backend.transaction() as run: run(sql, params)``: all or nothing."""
        ...

    def close(self) -> None: ...


def is_postgresql(url: str | None) -> bool:
    return bool(url) and urlsplit(str(url)).scheme in SCHEMES


def password_in(url: str) -> str | None:
    """The password that ``url`` carries (in its user part or as ``?password=``), if any."""
    parts = urlsplit(url)
    if parts.password:
        return parts.password
    return next((v for k, v in parse_qsl(parts.query) if k == "password"), None)


def mask(url: str) -> str:
    """``url`` with its password shown as ``***``: the only form of a URL that is ever shown."""
    parts = urlsplit(url)
    netloc = parts.netloc
    if parts.password is not None:
        user, _, host = netloc.rpartition("@")
        netloc = f"{user.split(':', 1)[0]}:***@{host}"
    query = [(k, "***" if k == "password" else v) for k, v in parse_qsl(parts.query)]
    return urlunsplit(parts._replace(netloc=netloc, query=urlencode(query, safe="/")))


def scrub(text: str, url: str) -> str:
    """``text`` (a driver's message) with ``url``'s password, should it appear, masked."""
    secret = password_in(url)
    return text.replace(secret, "***") if secret else text


def recipe_store(value: str) -> str:
    """The ``output.store`` check: a PostgreSQL URL with no password in it."""
    if not is_postgresql(value):
        raise ValueError("must be a postgresql:// URL (leave it out for SQLite in the run "
                         "directory)")
    if password_in(value):
        raise ValueError("a password does not belong in a recipe: give it in PGPASSWORD or "
                         "~/.pgpass, or in a --db URL")
    return value


STORE_HELP = ("a lab's shared store, postgresql://USER@HOST/DB (no password here); "
              "default: SQLite in the run directory")
# The recipe's ``output.store``: checked as the recipe is read, like every other key.
StoreURL = Annotated[str, AfterValidator(recipe_store)]
