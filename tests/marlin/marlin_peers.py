"""Test peers: the controller's end of a raw pty, for driving the Marlin driver without a simulator.

:class:`Peer` records every byte the driver writes and lets a test answer line by line
(scripted exchanges, asserting exact bytes). :class:`TinyMarlin` answers by itself, checking
line numbers and checksums the way Marlin does and keeping only a position, for tests of the
driver's behaviour and of the command line.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import pty
import re
import select
import threading
import tty
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from labflow import clock as clocks
from labflow.geometry import ContactRules, Pose, check_contact


class Peer:
    """A pty pair in raw mode; the driver opens ``path`` (a symlink to the slave side)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lines: list[bytes] = []  # every line the driver wrote, exact, without the newline
        self._buf = b""
        self._open_pty()

    def _open_pty(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)  # kept open: the port survives the driver closing it
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self.path.symlink_to(os.ttyname(self.slave))

    def read_available(self) -> list[bytes]:
        """Lines that have arrived, complete ones only."""
        try:
            data = os.read(self.master, 65536)
        except OSError:
            return []
        self._buf += data
        *complete, self._buf = self._buf.split(b"\n")
        self.lines.extend(complete)
        return complete

    def send(self, *replies: str) -> None:
        os.write(self.master, "".join(f"{r}\n" for r in replies).encode())

    def hang_up(self) -> None:
        """The USB cable comes out: both ends close, and the port name is gone."""
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def come_back(self) -> None:
        """The cable goes back in: a new pty under the same name."""
        self._buf = b""
        self._open_pty()

    def close(self) -> None:
        self.hang_up()


class ScriptedPeer(Peer):
    """A peer on the running loop: ``await expect()`` returns the driver's next line."""

    def start(self) -> None:
        self._queue: asyncio.Queue[bytes] = asyncio.Queue()
        asyncio.get_running_loop().add_reader(self.master, self._readable)

    def _readable(self) -> None:
        for line in self.read_available():
            self._queue.put_nowait(line)

    async def expect(self, wall_guard_s: float = 5.0) -> bytes:
        async with clocks.get().timeout(wall_guard_s):
            return await self._queue.get()

    def pending(self) -> list[bytes]:
        """Lines received and not yet taken by :meth:`expect`."""
        out = []
        while not self._queue.empty():
            out.append(self._queue.get_nowait())
        return out

    def hang_up(self) -> None:
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.master)
        super().hang_up()

    def come_back(self) -> None:
        super().come_back()
        self.start()


_LINE = re.compile(rb"^N(\d+) (.*)\*(\d+)$")


class TinyMarlin:
    """Answers like Marlin: numbered lines, checksums, resend requests, a position.

    Moves complete instantly; ``G28`` goes to ``home``. ``silent`` makes it stop answering.
    """

    def __init__(self, peer: Peer, home: dict[str, float] | None = None, yaw: str = "A"):
        self.peer = peer
        self.home = dict(home or {"X": 0.0, "Y": 0.0, "Z": 30.0, yaw: 0.0})
        self.yaw = yaw
        self.pos = {"X": 0.0, "Y": 0.0, "Z": 0.0, yaw: 0.0}
        self.last_n = 0
        self.commands: list[str] = []  # accepted commands, in order
        self.silent = False

    def handle(self, raw: bytes) -> None:
        text = raw.strip()
        if not text or self.silent:
            return
        if text == b"M112":
            self.commands.append("M112")
            return
        match = _LINE.match(text)
        if not match:
            self.peer.send("echo:Unknown command", "ok")
            return
        n, body, cs = int(match.group(1)), match.group(2).decode(), int(match.group(3))
        computed = 0
        for b in text[: text.rindex(b"*")]:
            computed ^= b
        if computed != cs:
            self.peer.send(f"Error:checksum mismatch, Last Line: {self.last_n}",
                           f"Resend: {self.last_n + 1}", "ok")
            return
        if body.startswith("M110"):
            self.last_n = n
            self.peer.send("ok")
            return
        if n != self.last_n + 1:
            self.peer.send(f"Error:Line Number is not Last Line Number+1, Last Line: "
                           f"{self.last_n}", f"Resend: {self.last_n + 1}", "ok")
            return
        self.last_n = n
        self.commands.append(body)
        self.peer.send(*self.execute(body), "ok")

    def execute(self, body: str) -> list[str]:
        words = body.split()
        if words[0] == "G28":
            self.pos = dict(self.home)
        elif words[0] in ("G0", "G1"):
            for w in words[1:]:
                if w[0] in self.pos:
                    self.pos[w[0]] = float(w[1:])
        elif words[0] == "M114":
            coords = " ".join(f"{k}:{v:.2f}" for k, v in self.pos.items())
            return [f"{coords} E:0.00 Count X:0 Y:0 Z:0"]
        elif words[0] == "M115":
            return ["FIRMWARE_NAME:TinyMarlin 1.0 (test peer)"]
        return []

    def serve_forever(self, stop: threading.Event) -> None:
        """Answer from a thread (for a subprocess driving the port)."""
        while not stop.is_set():
            try:
                ready, _, _ = select.select([self.peer.master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if ready:
                for line in self.peer.read_available():
                    self.handle(line)

    def attach(self) -> None:
        """Answer from the running loop."""
        asyncio.get_running_loop().add_reader(self.peer.master, self._readable)

    def _readable(self) -> None:
        for line in self.peer.read_available():
            self.handle(line)

    def unplug(self) -> None:
        """The cable comes out: the port vanishes and the controller loses its state."""
        asyncio.get_running_loop().remove_reader(self.peer.master)
        self.peer.hang_up()
        self.last_n = 0
        self.pos = dict.fromkeys(self.pos, 0.0)

    def replug(self) -> None:
        self.peer.come_back()
        self.attach()


def run_sim(main: Callable[[], Awaitable[Any]]) -> Any:
    """Run ``main`` on simulated time, as fast as the host allows."""
    return clocks.SimClock(time_scale=math.inf).run(main)


def contact_pose(film: Any) -> Pose | None:
    """A valid contact pose on ``film`` (the widest-clearance one near its centre), if any."""
    rules = ContactRules()
    best: tuple[float, Pose] | None = None
    for yaw in range(0, 45, 4):
        for dx in (-0.6, 0.0, 0.6):
            for dy in (-0.6, 0.0, 0.6):
                pose = Pose(film.centroid[0] + dx, film.centroid[1] + dy, float(yaw))
                verdict = check_contact(pose, film.region, rules=rules)
                clearance = film.region.clearance(*pose.endpoints(rules.contact_length))
                if verdict and (best is None or clearance > best[0]):
                    best = (clearance, pose)
    return best[1] if best else None
