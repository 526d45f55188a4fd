"""``labflow motion``: one-shot actions and the jog mode, against a peer on a pty."""

from __future__ import annotations

import contextlib
import os
import pty
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from marlin_peers import Peer, TinyMarlin

ENV = {**os.environ, "LABFLOW_PLUGINS": "labflow_marlin"}


@pytest.fixture
def serving(port):
    """A TinyMarlin answering from a thread, for a labflow subprocess."""
    peer = Peer(port)
    tiny = TinyMarlin(peer)
    stop = threading.Event()
    thread = threading.Thread(target=tiny.serve_forever, args=(stop,), daemon=True)
    thread.start()
    yield tiny
    stop.set()
    thread.join(2)
    peer.close()


def labflow(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labflow", "motion", *args], env=ENV,
                          capture_output=True, text=True, timeout=60)


def test_home_move_where(serving):
    port = str(serving.peer.path)
    done = labflow("--port", port, "--r0", "0", "move", "12.5", "30", "10")
    assert done.returncode == 0, done.stderr
    assert [c.split(" F")[0] for c in serving.commands] == [
        "M115", "G28", "M114", "G1 X12.5 Y30 A10", "M400", "M114", "M114"]
    assert "X 12.500  Y 30.000  Z 30.000  yaw 10.000" in done.stdout
    where = labflow("--port", port, "--r0", "0", "where")
    assert where.returncode == 0 and where.stdout.startswith("X 12.500  Y 30.000")


def test_move_outside_the_envelope_sends_nothing(serving):
    done = labflow("--port", str(serving.peer.path), "move", "400", "30")
    assert done.returncode == 1
    assert done.stderr.strip().count("\n") == 0  # one line, no traceback
    assert "X 400.000 mm is outside the envelope [0, 150]; nothing was sent" in done.stderr
    time.sleep(0.2)
    assert serving.peer.lines == []  # not even a handshake


def test_unreachable_ports_are_one_line(tmp_path):
    done = labflow("--port", str(tmp_path / "no-such-tty"), "where")
    assert done.returncode == 1 and "cannot open" in done.stderr
    assert done.stderr.strip().count("\n") == 0
    silent = Peer(tmp_path / "silent")  # a port with nothing answering on it
    try:
        done = labflow("--port", str(silent.path), "--config", str(_config(tmp_path)), "where")
    finally:
        silent.close()
    assert done.returncode == 1 and "no answer from a Marlin" in done.stderr
    assert done.stderr.strip().count("\n") == 0


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "marlin.yaml"
    path.write_text("handshake_timeout_s: 0.3\nhandshake_tries: 2\n")
    return path


class Terminal:
    """``labflow motion jog`` with a pseudo-terminal for its keyboard and screen."""

    def __init__(self, args: list[str]) -> None:
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen([sys.executable, "-m", "labflow", "motion", *args],
                                     stdin=slave, stdout=slave, stderr=slave, env=ENV,
                                     start_new_session=True)
        os.close(slave)
        self.screen = b""

    def read_until(self, text: str, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while text.encode() not in self.screen:
            assert time.monotonic() < deadline, f"never saw {text!r} in {self.screen[-400:]!r}"
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                try:
                    self.screen += os.read(self.master, 4096)
                except OSError:
                    break

    def press(self, keys: bytes, then: str) -> None:
        os.write(self.master, keys)
        self.read_until(then)

    def finish(self) -> int:
        code = self.proc.wait(30)
        with contextlib.suppress(OSError):
            os.close(self.master)
        return code


def test_jog_moves_by_steps_and_records_labelled_points(serving, tmp_path):
    out = tmp_path / "points.yaml"
    term = Terminal(["--port", str(serving.peer.path), "--r0", "0", "jog",
                     "--out", str(out), "--step", "1"])
    term.read_until("X 0.000  Y 0.000  Z 30.000  yaw 0.00  step 1 mm")
    term.press(b"\x1b[C", "X 1.000  Y 0.000")  # right arrow: +X
    term.press(b"\x1b[B", "X 1.000  Y 1.000")  # down arrow: +Y
    term.press(b"+", "step 10 mm")
    term.press(b"\x1b[6~", "Z 20.000")  # page down: Z by the step
    term.press(b"-", "Z 20.000  yaw 0.00  step 1 mm")
    term.press(b"\x1b[5~", "Z 21.000")  # page up
    term.press(b"r", "label [point-1]: ")
    term.press(b"touch-A1\r", "recorded touch-A1")
    term.press(b"\x1b[D", "X 0.000  Y 1.000")  # left arrow, then one more, unnamed
    term.press(b"r\r", "recorded point-2")
    term.press(b"\x1b[D", "refused: ")  # X -1 is outside the envelope: nothing moves
    os.write(term.master, b"\x1b")  # Esc quits
    term.read_until("done: 2 position(s) recorded")
    assert term.finish() == 0
    points = yaml.safe_load(out.read_text())["points"]
    assert [(p["label"], p["x"], p["y"], p["z"]) for p in points] == [
        ("touch-A1", 1.0, 1.0, 21.0), ("point-2", 0.0, 1.0, 21.0)]
    assert serving.pos["X"] == 0.0 and serving.pos["Z"] == 21.0
    assert not any(c.startswith("G1 X-1") for c in serving.commands)
