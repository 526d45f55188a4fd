"""A serial port for a simulated instrument: one pseudo-terminal, served on the running loop.

A simulator device opens a :class:`LinePty` in its ``open()`` and publishes :attr:`LinePty.port`
in its ``addresses``; the real driver opens that path exactly as it would ``/dev/ttyACM0``.
Each line the driver sends reaches ``on_line`` (without its terminator), on the loop, so the
simulator may answer at once with :meth:`LinePty.write_line` or start a task that answers later.

A run on a simulated clock jumps virtual time whenever every task waits. The kernel hands pty
bytes to the reading side a little later, so each write here waits (briefly, in host time) until
its bytes are readable there: an answer written is an answer the driver can read, before virtual
time can move on and time the driver out.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import struct
import termios
import time
import tty
from collections.abc import Callable
from pathlib import Path

_DELIVERY_S = 0.02  # the longest wait for written bytes to reach the reading side


def open_raw() -> tuple[int, int, str]:
    """A new pty: (master fd, non-blocking; slave fd, raw, kept open; the slave's path).

    Raw mode passes bytes as they are (no echo, no CR/LF translation); holding the slave open
    means a driver that closes and reopens the port never hangs the line up.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def readable(slave: int) -> int:
    """Bytes readable at the slave (the driver's side), not yet read."""
    raw = fcntl.ioctl(slave, termios.FIONREAD, b"\0\0\0\0")
    return int(struct.unpack("i", raw)[0])


def await_delivery(slave: int, target: int) -> None:
    """Wait, in host time and briefly, until ``target`` bytes are readable at the slave."""
    deadline = time.perf_counter() + _DELIVERY_S
    while readable(slave) < target and time.perf_counter() < deadline:
        time.sleep(20e-6)


class LinePty:
    """``LinePty(on_line, link=None)``: ``open()`` on the loop, then ``port`` is the path to open.

    ``link``, if given, becomes a symbolic link to the pty (a stable name, like
    ``/dev/serial/by-id/...``); otherwise ``port`` is the ``/dev/pts/N`` itself.
    """

    def __init__(self, on_line: Callable[[str], None], link: str | Path | None = None) -> None:
        self.on_line = on_line
        self.link = Path(link) if link is not None else None
        self.port = ""
        self._master = self._slave = -1
        self._partial = b""
        self._loop: asyncio.AbstractEventLoop | None = None

    def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._master, self._slave, self.port = open_raw()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self.port)
            self.port = str(self.link)
        self._loop.add_reader(self._master, self._read)

    def close(self) -> None:
        if self._master < 0:
            return
        assert self._loop is not None
        self._loop.remove_reader(self._master)
        os.close(self._master)
        os.close(self._slave)  # held open here, so a driver's reopen never hangs the line up
        self._master = self._slave = -1
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def write_line(self, text: str) -> None:
        """Send ``text`` and ``\\n`` to the driver (nothing once closed)."""
        if self._master < 0:
            return
        data = text.encode("ascii", "replace") + b"\n"
        target = readable(self._slave) + len(data)
        while data:
            try:
                data = data[os.write(self._master, data):]
            except BlockingIOError:  # a driver that does not read: what it misses is lost
                return
        await_delivery(self._slave, target)

    def _read(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        *lines, self._partial = (self._partial + data).replace(b"\r", b"\n").split(b"\n")
        for line in lines:
            if line.strip():
                self.on_line(line.decode("ascii", "replace"))
