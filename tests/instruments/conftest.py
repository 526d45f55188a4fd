"""Scripted peers for protocol tests: a TCP socket instrument and a pty serial board.

Each peer records every line it receives, exactly, and answers queries through a small
function the test supplies. The tests then assert the recorded lines, so what is checked is
the driver's wire traffic, not a mock of the driver.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # for sim_helpers

Responder = Callable[[str], "str | None"]


class ScriptedSocket:
    """A one-connection TCP peer on 127.0.0.1: records lines, replies via ``respond``."""

    def __init__(self, respond: Responder) -> None:
        self.respond = respond
        self.lines: list[str] = []
        self.drop_next: set[str] = set()  # queries whose next reply is swallowed (a timeout)
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def resource(self) -> str:
        return f"TCPIP::127.0.0.1::{self.port}::SOCKET"

    def _serve(self) -> None:
        try:
            conn, _ = self._server.accept()
        except OSError:
            return
        buf = b""
        with conn:
            while True:
                try:
                    chunk = conn.recv(4096)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode()
                    self.lines.append(line)
                    if line in self.drop_next:
                        self.drop_next.discard(line)
                        continue
                    reply = self.respond(line)
                    if reply is not None:
                        conn.sendall(reply.encode() + b"\n")

    def close(self) -> None:
        self._server.close()


class ScriptedPty:
    """A pty whose far end is driven by this thread: records lines, replies via ``respond``."""

    def __init__(self, respond: Responder, eol: bytes = b"\n") -> None:
        self.respond = respond
        self.eol = eol
        self.lines: list[str] = []
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._stop = False
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        import select

        buf = b""
        while not self._stop:
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                return
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode().rstrip("\r")
                self.lines.append(line)
                reply = self.respond(line)
                if reply is not None:
                    os.write(self.master, reply.encode() + self.eol)

    def close(self) -> None:
        self._stop = True
        self._thread.join(1)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def scripted_socket() -> Iterator[Callable[[Responder], ScriptedSocket]]:
    peers: list[ScriptedSocket] = []

    def make(respond: Responder) -> ScriptedSocket:
        peers.append(ScriptedSocket(respond))
        return peers[-1]

    yield make
    for p in peers:
        p.close()


@pytest.fixture
def scripted_pty() -> Iterator[Callable[..., ScriptedPty]]:
    peers: list[ScriptedPty] = []

    def make(respond: Responder, eol: bytes = b"\n") -> ScriptedPty:
        peers.append(ScriptedPty(respond, eol))
        return peers[-1]

    yield make
    for p in peers:
        p.close()
