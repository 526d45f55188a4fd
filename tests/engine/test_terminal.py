"""Ctrl-C in a terminal: the first pauses safely and asks; a second one stops at once."""

from __future__ import annotations

import contextlib
import json
import os
import pty
import select
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


class Terminal:
    """A labflow run whose stdin, stdout and stderr are a pseudo-terminal."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "labflow", *args],
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env={**os.environ, **env, "COLUMNS": "120"},
            start_new_session=True,
        )
        os.close(slave)
        self.screen = b""

    def read_until(self, text: str, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while text.encode() not in self.screen:
            assert time.monotonic() < deadline, f"never saw {text!r} in {self.screen[-500:]!r}"
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                try:
                    self.screen += os.read(self.master, 4096)
                except OSError:  # the child closed the terminal
                    break

    def type(self, text: str) -> None:
        os.write(self.master, text.encode())

    def interrupt(self) -> None:
        self.proc.send_signal(signal.SIGINT)  # what the terminal sends on Ctrl-C

    def finish(self, timeout: float = 60) -> int:
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None:
            assert time.monotonic() < deadline
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                with contextlib.suppress(OSError):
                    self.screen += os.read(self.master, 4096)
        os.close(self.master)
        return self.proc.returncode


def small_demo(tmp_path: Path) -> Path:
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    text = text.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 2, cols: 4,")
    path = tmp_path / "demo.yaml"
    path.write_text(text)
    return path


def rows(run_dir: Path) -> int:
    try:
        # Read-only: a poll must never create the store file before labflow does.
        db = sqlite3.connect(f"file:{run_dir / 'store.sqlite'}?mode=ro", uri=True)
        n = db.execute("SELECT COUNT(*) FROM measurements").fetchone()[0]
        db.close()
        return n
    except sqlite3.OperationalError:
        return 0


@pytest.fixture
def terminals():
    """Every terminal run a test starts is killed at the end, whatever the test's outcome."""
    started: list[Terminal] = []
    yield started
    for term in started:
        if term.proc.poll() is None:
            term.proc.kill()
            term.proc.wait()


def start(tmp_path: Path, terminals: list) -> tuple[Terminal, Path, Path]:
    run_dir, safe_log = tmp_path / "run", tmp_path / "safe.log"
    term = Terminal(
        ["run", str(small_demo(tmp_path)), "--out", str(run_dir), "--time-scale", "40"],
        {"LABFLOW_TEST_SAFE_LOG": str(safe_log)},
    )
    terminals.append(term)
    deadline = time.monotonic() + 60
    while rows(run_dir) < 3:
        assert time.monotonic() < deadline and term.proc.poll() is None
        time.sleep(0.05)
    return term, run_dir, safe_log


def test_first_ctrl_c_pauses_makes_safe_and_resumes_on_request(tmp_path, terminals):
    term, run_dir, safe_log = start(tmp_path, terminals)
    term.interrupt()
    term.read_until("[r]esume or [s]top?")
    assert safe_log.read_text().split() == ["pause"]
    paused_at = rows(run_dir)
    time.sleep(0.5)
    assert rows(run_dir) == paused_at, "nothing is measured while paused"
    term.type("r\n")
    assert term.finish() == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["measurements"] == 48 and summary["state"] == "finished"
    assert safe_log.read_text().split() == ["pause", "finished"]
    assert b"measuring" in term.screen  # the progress bar was drawn on the terminal


def test_second_ctrl_c_stops_at_once_after_making_safe(tmp_path, terminals):
    term, run_dir, safe_log = start(tmp_path, terminals)
    term.interrupt()
    term.read_until("[r]esume or [s]top?")
    term.interrupt()
    assert term.finish() == 3
    assert b"--resume" in term.screen
    assert safe_log.read_text().split() == ["pause", "stopped"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["state"] == "stopped" and summary["measurements"] < 48
