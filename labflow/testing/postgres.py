"""A throwaway PostgreSQL server for tests: ``initdb`` into a temporary directory, then
``pg_ctl`` on a Unix socket in that directory (no TCP port, so nothing to collide with).

The server asks for a password (scram-sha-256), so a test can also try a wrong one. ``initdb``
refuses to run as root; as root (CI) the server runs as the ``postgres`` user via ``runuser``.
The binaries are found under ``/usr/lib/postgresql/<version>/bin`` (Debian's layout, the newest
version first), then on ``PATH``.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from urllib.parse import quote

import pytest

USER = "labflow"
PASSWORD = "test-secret-8d1f"  # a throwaway server's own password, never a real one
PORT = 5432  # only names the socket file; the server listens on no TCP port


def find_bindir() -> Path | None:
    """The folder holding ``initdb`` and ``pg_ctl``, or None where there is none."""
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                      key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0)
    for bindir in reversed(versions):
        if (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file():
            return bindir
    found = shutil.which("pg_ctl")
    if found and (Path(found).resolve().parent / "initdb").is_file():
        return Path(found).resolve().parent
    return None


class PostgresServer:
    """One server in its own temporary directory; ``url`` reaches it with the password."""

    def __init__(self, bindir: Path, root: Path, as_user: str | None) -> None:
        self.bindir, self.root, self.as_user = bindir, root, as_user
        self.data, self.socket_dir = root / "data", root / "sock"
        self.log = root / "server.log"
        self._databases = 0

    def _run(self, *args: str) -> None:
        cmd = [str(self.bindir / args[0]), *args[1:]]
        if self.as_user:
            cmd = ["runuser", "-u", self.as_user, "--", *cmd]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            log = self.log.read_text() if self.log.exists() else ""
            raise RuntimeError(f"{args[0]} failed: {proc.stderr.strip()}\n{log}")

    def start(self) -> None:
        self.socket_dir.mkdir()
        pwfile = self.root / "pw"
        pwfile.write_text(PASSWORD + "\n")
        if self.as_user:
            entry = pwd.getpwnam(self.as_user)
            for path in (self.root, self.socket_dir, pwfile):
                os.chown(path, entry.pw_uid, entry.pw_gid)
        self._run("initdb", "-D", str(self.data), "-U", USER, f"--pwfile={pwfile}",
                  "--auth=scram-sha-256", "-E", "UTF8", "--no-sync", "--locale=C")
        pwfile.unlink()
        options = (f"-k {self.socket_dir} -p {PORT} -c listen_addresses='' "
                   "-c max_connections=40 -c shared_buffers=16MB")
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options,
                  "-w", "-t", "60", "start")

    def stop(self) -> None:
        if (self.data / "postmaster.pid").exists():
            self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")

    def url(self, database: str = "postgres", password: str | None = PASSWORD) -> str:
        """A ``postgresql://`` URL of ``database`` (a wrong ``password`` for bad-input tests)."""
        auth = USER if password is None else f"{USER}:{quote(password, safe='')}"
        return (f"postgresql://{auth}@/{database}"
                f"?host={quote(str(self.socket_dir), safe='')}&port={PORT}")

    def env(self, database: str = "postgres") -> dict[str, str]:
        """The ``PG*`` variables that reach ``database`` with no credentials in a URL."""
        return {"PGHOST": str(self.socket_dir), "PGPORT": str(PORT), "PGUSER": USER,
                "PGPASSWORD": PASSWORD, "PGDATABASE": database}

    def new_database(self) -> str:
        """A fresh, empty database; returns its URL."""
        import psycopg

        self._databases += 1
        name = f"test_{self._databases}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


class Unavailable(Exception):
    """No throwaway server can start here; the message says why (a test skips with it)."""


def _server_user() -> str | None:
    """None to run the server as ourselves; 'postgres' as root (initdb refuses root)."""
    if os.geteuid() != 0:
        return None
    try:
        pwd.getpwnam("postgres")
    except KeyError:
        raise Unavailable("running as root, and there is no 'postgres' user to run a test "
                          "server as") from None
    return "postgres"


@contextmanager
def throwaway_server() -> Iterator[PostgresServer]:
    """A started throwaway server, stopped and deleted on exit (tests and benchmarks);
    :class:`Unavailable` where psycopg or the server binaries are missing."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        raise Unavailable("psycopg is not installed (labflow[postgresql])") from None
    bindir = find_bindir()
    if bindir is None:
        raise Unavailable("PostgreSQL server binaries (initdb, pg_ctl) not found in "
                          "/usr/lib/postgresql/*/bin or on PATH; apt-get install postgresql")
    user = _server_user()
    root = Path(tempfile.mkdtemp(prefix="labflow-pg-"))
    server = PostgresServer(bindir, root, user)
    try:
        server.start()
        yield server
    finally:
        try:
            server.stop()
        finally:
            shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgresql() -> Iterator[PostgresServer]:
    """A throwaway PostgreSQL server for the whole test session (started once, then stopped).

    ``.url(database)`` / ``.env()`` reach it; ``.new_database()`` makes an empty database.
    Skips, saying why, where the server binaries or psycopg are not installed.
    """
    with ExitStack() as stack:
        try:
            server = stack.enter_context(throwaway_server())
        except Unavailable as exc:
            pytest.skip(str(exc))
        yield server
