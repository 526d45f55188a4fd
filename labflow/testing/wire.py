"""Expected-protocol peers: a scripted instrument on a real wire (a pty or a TCP socket).

A script is a list of exchanges ``(sent, answered)``: the bytes the driver must send, then the
bytes the instrument answers (``None``: it answers nothing). The peer fails the test on

* **a difference**: the driver sent other bytes than the script's next exchange;
* **a missing reply**: the driver sent a request that needs an answer, and the script gives
  none (``needs_reply`` decides which requests do: SCPI queries, every serial request line);
* **leftovers**: exchanges the driver never sent, or bytes it sent after the script ended.

An exchange with ``sent == b""`` is something the instrument says on its own (a boot banner):
it is sent as soon as the exchange before it is complete. The driver under test is unchanged:
it opens ``peer.port`` (serial) or ``peer.resource`` (VISA over TCP) as it would real hardware.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

Exchange = tuple[bytes, bytes | None]
Script = Sequence[Exchange]


class ProtocolMismatch(AssertionError):
    """The driver's traffic differs from the script; the message names the first difference."""


def scpi_query(sent: bytes) -> bool:
    """Whether an SCPI message expects an answer: any of its ``;`` commands is a query."""
    text = sent.decode("ascii", "replace").strip()
    return any(part.strip().split(" ")[0].endswith("?") for part in text.split(";"))


def every_line(sent: bytes) -> bool:
    """Line-protocol boards (G-code, LED, gauge) answer every request line."""
    return True


def save_script(path: str | Path, script: Script, protocol: str, terminator: bytes) -> None:
    """Write a script as JSON: bytes as latin-1 text, so every byte round-trips exactly."""
    doc = {
        "protocol": protocol,
        "terminator": terminator.decode("latin-1"),
        "exchanges": [[s.decode("latin-1"), None if r is None else r.decode("latin-1")]
                      for s, r in script],
    }
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def load_script(path: str | Path) -> list[Exchange]:
    """A script written by :func:`save_script` (or by a :class:`~labflow.testing.record`)."""
    doc = json.loads(Path(path).read_text())
    return [(s.encode("latin-1"), None if r is None else r.encode("latin-1"))
            for s, r in doc["exchanges"]]


def _show(data: bytes, limit: int = 60) -> str:
    text = repr(data[:limit])
    return text + ("..." if len(data) > limit else "")


class ExpectedProtocol:
    """The script and the verdict, with no I/O: transports call :meth:`feed` with what arrives."""

    def __init__(self, script: Iterable[Exchange],
                 needs_reply: Callable[[bytes], bool] = every_line) -> None:
        self.script = [(bytes(s), None if r is None else bytes(r)) for s, r in script]
        self.needs_reply = needs_reply
        self.done = 0  # exchanges completed
        self.failure: str | None = None
        self._pending = b""
        self._lock = threading.Lock()
        self.changed = threading.Condition(self._lock)

    def feed(self, data: bytes) -> bytes:
        """Take bytes from the driver; return what the instrument answers now."""
        with self._lock:
            out = self._advance(data)
            self.changed.notify_all()
            return out

    def _advance(self, data: bytes) -> bytes:
        out = b""
        if self.failure:  # after a failure the instrument goes quiet: the driver times out
            return out
        self._pending += data
        while True:
            while self.done < len(self.script) and self.script[self.done][0] == b"":
                out += self.script[self.done][1] or b""  # the instrument speaks first
                self.done += 1
            if self.done == len(self.script):
                if self._pending:
                    self.failure = (f"unexpected bytes after the script's {len(self.script)} "
                                    f"exchanges: {_show(self._pending)}")
                return out
            want, reply = self.script[self.done]
            got = self._pending[: len(want)]
            if got != want[: len(got)]:
                at = next(i for i, (a, b) in enumerate(zip(got, want, strict=False)) if a != b)
                self.failure = (f"exchange {self.done + 1}: expected {_show(want)}, got "
                                f"{_show(self._pending)} (first difference at byte {at})")
                return out
            if len(got) < len(want):
                return out  # the rest of this message is still on its way
            self._pending = self._pending[len(want):]
            if reply is None and self.needs_reply(want):
                self.failure = (f"exchange {self.done + 1}: {_show(want)} waits for a reply, "
                                "but the script gives none (missing reply)")
                return out
            out += reply or b""
            self.done += 1

    def complete(self) -> bool:
        return self.done == len(self.script) and not self._pending

    def verdict(self) -> str | None:
        """None if the traffic matched the whole script, else the first problem, in words."""
        with self._lock:
            if self.failure:
                return self.failure
            if self._pending:
                return (f"exchange {self.done + 1}: the driver sent only "
                        f"{_show(self._pending)} of {_show(self.script[self.done][0])}")
            if self.done < len(self.script):
                left = len(self.script) - self.done
                return (f"{left} scripted exchange(s) left over: the driver never sent "
                        f"exchange {self.done + 1}, {_show(self.script[self.done][0])}")
            return None

    def wait(self, timeout_s: float, quiet_s: float) -> None:
        """Until the script is done (or failed, or time is up), then ``quiet_s`` of silence."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not (self.failure or self.complete()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.changed.wait(left)
        time.sleep(quiet_s)  # late bytes beyond the script still count as leftovers


class _Peer:
    """A transport thread around an :class:`ExpectedProtocol`."""

    kind = "peer"

    def __init__(self, script: Iterable[Exchange], needs_reply: Callable[[bytes], bool]):
        self.protocol = ExpectedProtocol(script, needs_reply)
        self.verified = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True, name=self.kind)

    def _serve(self) -> None:
        raise NotImplementedError

    def verify(self, timeout_s: float = 5.0, quiet_s: float = 0.05) -> None:
        """Raise :class:`ProtocolMismatch` unless the driver's traffic matched the script."""
        self.verified = True
        self.protocol.wait(timeout_s, quiet_s)
        problem = self.protocol.verdict()
        if problem:
            raise ProtocolMismatch(f"{self.kind}: {problem}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if exc[0] is None and not self.verified:
                self.verify()
        finally:
            self.close()


class ExpectedSerial(_Peer):
    """A scripted serial instrument on a pseudo-terminal; the driver opens :attr:`port`."""

    kind = "serial"

    def __init__(self, script: Iterable[Exchange],
                 needs_reply: Callable[[bytes], bool] = every_line) -> None:
        import tty

        super().__init__(script, needs_reply)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # bytes as they are: no echo, no CR/LF translation
        self.port = os.ttyname(self._slave)
        self._thread.start()

    def _serve(self) -> None:
        os.write(self._master, self.protocol.feed(b""))
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            answer = self.protocol.feed(data)
            if answer:
                os.write(self._master, answer)

    def close(self) -> None:
        super().close()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class ExpectedSCPI(_Peer):
    """A scripted SCPI instrument on a raw TCP socket; the driver opens :attr:`resource`."""

    kind = "scpi"

    def __init__(self, script: Iterable[Exchange],
                 needs_reply: Callable[[bytes], bool] = scpi_query) -> None:
        super().__init__(script, needs_reply)
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.05)
        self.address = self._server.getsockname()
        self._thread.start()

    @property
    def resource(self) -> str:
        """The VISA resource string, e.g. ``TCPIP::127.0.0.1::40123::SOCKET``."""
        return f"TCPIP::{self.address[0]}::{self.address[1]}::SOCKET"

    def _serve(self) -> None:
        while not self._stop.is_set():  # one connection after another (a driver may reopen)
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.settimeout(0.05)
                conn.sendall(self.protocol.feed(b""))
                while not self._stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    answer = self.protocol.feed(data)
                    if answer:
                        conn.sendall(answer)

    def close(self) -> None:
        super().close()
        self._server.close()
