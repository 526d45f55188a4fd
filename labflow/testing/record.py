"""Record a real device session, byte for byte, as a script the expected-protocol peers replay.

A recorder sits on the wire between a driver and a device (real hardware or the simulated
lab): it forwards every byte both ways and notes who sent what, in order. Saved, the session
becomes exchanges: each terminated message from the driver, with whatever the device sent back
before the driver's next message. So record once against the real thing, then test the driver
against the recording forever, with no hardware::

    with Recorder.tcp("127.0.0.1", 5025) as rec:      # or Recorder.serial("/dev/ttyACM0")
        run_my_driver(rec.resource)                     # rec.port for a serial device
    rec.save("tests/sessions/idn.json")

    with ExpectedSCPI(load_script("tests/sessions/idn.json")) as peer:
        run_my_driver(peer.resource)
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import threading
import time
from pathlib import Path

from labflow.testing.wire import Exchange, save_script


def exchanges(events: list[tuple[str, bytes]], terminator: bytes = b"\n") -> list[Exchange]:
    """Split a session (``("sent" | "answered", bytes)`` in arrival order) into exchanges."""
    out: list[list[bytes | None]] = []
    partial = b""
    for who, data in events:
        if who == "answered":
            if not out:
                out.append([b"", b""])  # the device spoke before the driver said anything
            last = out[-1]
            last[1] = (last[1] or b"") + data
            continue
        partial += data
        while terminator in partial:
            message, partial = partial.split(terminator, 1)
            out.append([message + terminator, None])
    if partial:
        out.append([partial, None])
    return [(bytes(s or b""), r) for s, r in out]


class Recorder:
    """Forwards between a driver and a device on its own thread, noting every byte."""

    def __init__(self, protocol: str, terminator: bytes) -> None:
        self.protocol, self.terminator = protocol, terminator
        self.events: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.port = ""  # serial: the pty the driver opens
        self.resource = ""  # TCP: the VISA resource the driver opens
        self._fds: tuple[int, ...] = ()  # serial: the file descriptors to close

    # -- constructors --

    @classmethod
    def tcp(cls, host: str, port: int, terminator: bytes = b"\n") -> Recorder:
        """A recording proxy in front of a TCP (raw socket, e.g. SCPI) device."""
        rec = cls("scpi", terminator)
        server = socket.create_server(("127.0.0.1", 0))
        server.settimeout(0.05)
        rec.resource = f"TCPIP::127.0.0.1::{server.getsockname()[1]}::SOCKET"
        rec._start(rec._serve_tcp, server, (host, port))
        return rec

    @classmethod
    def visa(cls, resource: str, terminator: bytes = b"\n") -> Recorder:
        """The same, from a ``TCPIP::HOST::PORT::SOCKET`` resource string."""
        parts = resource.split("::")
        if len(parts) != 4 or parts[0].upper() != "TCPIP" or parts[3].upper() != "SOCKET":
            raise ValueError(f"not a raw-socket VISA resource: {resource!r}")
        return cls.tcp(parts[1], int(parts[2]), terminator)

    @classmethod
    def serial(cls, device_port: str, terminator: bytes = b"\n") -> Recorder:
        """A recording pty in front of a serial device (a tty path)."""
        import tty

        rec = cls("serial", terminator)
        device = os.open(device_port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(device)
        master, slave = os.openpty()
        tty.setraw(slave)
        rec.port = os.ttyname(slave)
        rec._fds = (device, master, slave)
        rec._start(rec._serve_serial, device, master)
        return rec

    def _start(self, target, *args) -> None:
        self._thread = threading.Thread(target=target, args=args, daemon=True, name="recorder")
        self._thread.start()

    def _note(self, who: str, data: bytes) -> None:
        with self._lock:
            self.events.append((who, data))

    # -- forwarding --

    def _serve_serial(self, device: int, master: int) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([device, master], [], [], 0.02)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    return
                if fd == master:
                    self._note("sent", data)
                    os.write(device, data)
                else:
                    self._note("answered", data)
                    os.write(master, data)

    def _serve_tcp(self, server: socket.socket, target: tuple[str, int]) -> None:
        with server:
            while not self._stop.is_set():
                try:
                    client, _ = server.accept()
                except TimeoutError:
                    continue
                except OSError:
                    return
                with client, socket.create_connection(target) as device:
                    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    device.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self._pump(client, device)

    def _pump(self, client: socket.socket, device: socket.socket) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([client, device], [], [], 0.02)
            for sock in ready:
                data = sock.recv(4096)
                if not data:
                    return
                if sock is client:
                    self._note("sent", data)
                    device.sendall(data)
                else:
                    self._note("answered", data)
                    client.sendall(data)

    # -- results --

    def discard(self, quiet_s: float = 0.0, timeout_s: float = 5.0) -> None:
        """Forget what was recorded so far, once nothing has arrived for ``quiet_s``: e.g. the
        boot banner that opening a board's port triggered before the driver was started."""
        deadline = time.monotonic() + timeout_s
        seen = -1
        while time.monotonic() < deadline:
            with self._lock:
                count = len(self.events)
            if count == seen:
                break
            seen = count
            time.sleep(quiet_s)
        with self._lock:
            self.events.clear()

    def script(self) -> list[Exchange]:
        with self._lock:
            return exchanges(list(self.events), self.terminator)

    def save(self, path: str | Path) -> Path:
        """Write the session as a script file (see :func:`labflow.testing.wire.load_script`)."""
        save_script(path, self.script(), self.protocol, self.terminator)
        return Path(path)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
