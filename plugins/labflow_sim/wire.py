"""A simulated device's serial port: one pseudo-terminal, served on the running event loop.

The device owns the pty's master side; a driver opens the slave through the port's address
exactly as it would open ``/dev/ttyACM0``. The address is a stable symbolic link (like
``/dev/serial/by-id/...``) to the current ``/dev/pts/N``. The port keeps its own slave fd open
(so a driver that closes and reopens does not hang the line up) and puts it in raw mode.

Line faults act here, below the device: corrupted or dropped bytes, a device that stops
answering (a hang) and a USB disconnect, after which the link disappears and comes back
pointing at a fresh pty.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import os
from collections import deque
from collections.abc import Callable
from pathlib import Path

from labflow.pty import await_delivery, open_raw, readable
from labflow_sim.faults import Fault, FaultPlan, forever

_MAX_PENDING = 1 << 16  # bytes kept for a host that is not reading; older ones are lost
_TERMINATORS = b"\r\n"


class PtyPort:
    """A line-oriented serial endpoint with fault injection.

    ``on_line(raw)`` receives each line the host sends, without its terminator (``\\n`` or
    ``\\r``; empty lines are dropped). ``on_unplug()`` and ``on_replug()`` tell the device
    about a USB disconnect, so it can lose its state and boot again. ``received`` counts the
    lines that arrived.

    The kernel hands pty bytes over on a worker thread, usually within microseconds but
    sometimes milliseconds later on a loaded host, and a simulated clock must not jump while
    an answer is in flight. With ``sync_delivery`` (for clients on this process's loop) each
    write waits, in host time, until the bytes are readable at the slave.
    """

    def __init__(self, name: str, link: Path, plan: FaultPlan,
                 on_line: Callable[[bytes], None],
                 on_unplug: Callable[[], None] | None = None,
                 on_replug: Callable[[], None] | None = None,
                 sync_delivery: bool = True) -> None:
        self.name, self.link, self.plan = name, Path(link), plan
        self.sync_delivery = sync_delivery
        self.received = 0
        self.on_line, self.on_unplug, self.on_replug = on_line, on_unplug, on_replug
        self.pts: str | None = None
        self._master = self._slave = -1
        self._partial = bytearray()
        self._pending = bytearray()
        self._writing = False
        self._hung_until = -math.inf
        self._out_faults: list[Fault] = []
        self._replug: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        plan.on_immediate(name, self.inject)

    @property
    def connected(self) -> bool:
        return self._master >= 0

    @property
    def hung(self) -> bool:
        assert self._loop is not None
        return self._loop.time() < self._hung_until

    # -- life cycle --

    def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        master, self._slave, self.pts = open_raw()
        self._master = master
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.pts, tmp)
        os.replace(tmp, self.link)
        self._loop.add_reader(master, self._read)

    def close(self) -> None:
        if self._replug is not None:
            self._replug.cancel()
            self._replug = None
        self._shut()
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()

    def _shut(self) -> None:
        if self._master < 0:
            return
        assert self._loop is not None
        self._loop.remove_reader(self._master)
        if self._writing:
            self._loop.remove_writer(self._master)
            self._writing = False
        os.close(self._master)
        os.close(self._slave)
        self._master = self._slave = -1
        self._partial.clear()
        self._pending.clear()

    # -- host to device --

    def _read(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: nothing holds the slave (never while we hold it)
            if exc.errno != errno.EIO:
                raise
            return
        self._partial += data
        while True:
            cut = min((i for i in (self._partial.find(b"\n"), self._partial.find(b"\r"))
                       if i >= 0), default=-1)
            if cut < 0:
                break
            line = bytes(self._partial[:cut])
            del self._partial[:cut + 1]
            if line.strip():
                self._line_in(line)
            if self._master < 0:  # the line unplugged us
                return

    def _line_in(self, line: bytes) -> None:
        self.received += 1
        self.plan.count(self.name)  # may fire a hang or disconnect scheduled for this line
        for kind in ("disconnect", "hang"):
            fault = self.plan.take(self.name, kind)
            if fault is not None:
                self.inject(fault, line=line.decode("latin-1"))
        if self._master < 0 or self.hung:
            return  # the line that met the fault is lost
        for kind in ("corrupt", "drop"):
            fault = self.plan.take(self.name, kind)
            if fault is None:
                continue
            if fault.direction == "from_device":
                self._out_faults.append(fault)
                continue
            damaged = _damage(line, kind, self.plan)
            self.plan.record(fault, sent=line.decode("latin-1"),
                             received=damaged.decode("latin-1"))
            line = damaged
            break  # one damaged byte per line: each fault stays visible on its own
        self.on_line(line)

    def flush_input(self) -> None:
        """Discard what the host sent that is not yet a whole line (and what waits in the pty)."""
        self._partial.clear()
        if self._master >= 0:
            with contextlib.suppress(OSError):
                while os.read(self._master, 4096):
                    pass

    # -- device to host --

    def write_line(self, text: str) -> None:
        """Send one line (``\\n`` appended) unless the device is hung or unplugged."""
        if self._master < 0 or self.hung:
            return
        data = text.encode("latin-1")
        if self._out_faults and data:
            fault = self._out_faults.pop(0)
            damaged = _damage(data, fault.kind, self.plan)
            self.plan.record(fault, sent=text, received=damaged.decode("latin-1"))
            data = damaged
        self._pending += data + b"\n"
        if len(self._pending) > _MAX_PENDING:
            del self._pending[:len(self._pending) - _MAX_PENDING]
        self._flush()

    def _flush(self) -> None:
        assert self._loop is not None
        while self._pending and self._master >= 0:
            queued = readable(self._slave)
            try:
                n = os.write(self._master, self._pending)
            except BlockingIOError:
                if not self._writing:
                    self._loop.add_writer(self._master, self._flush)
                    self._writing = True
                return
            except OSError:
                self._pending.clear()
                return
            del self._pending[:n]
            if self.sync_delivery:
                await_delivery(self._slave, queued + n)
        if self._writing and self._master >= 0:
            self._loop.remove_writer(self._master)
        self._writing = False

    # -- faults that act on the whole port --

    def inject(self, fault: Fault, **detail: str) -> None:
        """Apply a hang or a disconnect now, and log it (``detail``: the line it met)."""
        assert self._loop is not None
        if self._master < 0:
            return  # unplugged already: nothing left to break
        self.plan.record(fault, **detail)
        if fault.kind == "hang":
            self._hung_until = self._loop.time() + forever(fault.duration_s)
        elif fault.kind == "disconnect":
            self.unplug(fault.duration_s or 1.0)

    def unplug(self, seconds: float) -> None:
        """The cable comes out for ``seconds``: the pty closes and the link disappears."""
        assert self._loop is not None
        self._shut()
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        self._hung_until = -math.inf
        if self.on_unplug:
            self.on_unplug()
        self._replug = self._loop.call_later(seconds, self._plug_back)

    def _plug_back(self) -> None:
        self._replug = None
        self.open()
        if self.on_replug:
            self.on_replug()


def _damage(line: bytes, kind: str, plan: FaultPlan) -> bytes:
    """One byte of ``line`` changed (a flipped bit, never into a terminator) or removed."""
    if not line:
        return line
    i = min(int(plan.uniform() * len(line)), len(line) - 1)
    if kind == "drop":
        return line[:i] + line[i + 1:]
    while True:
        bit = 1 << min(int(plan.uniform() * 7), 6)
        new = line[i] ^ bit
        if new not in _TERMINATORS:
            return line[:i] + bytes([new]) + line[i + 1:]


class LineDevice:
    """A device that handles the host's lines one at a time, in order, on the event loop.

    Lines that arrive while one is being handled wait their turn, as in a firmware's receive
    buffer. Subclasses implement :meth:`handle`.
    """

    def __init__(self, write: Callable[[str], None]) -> None:
        self.write = write
        self._lines: deque[str] = deque()
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None

    def on_line(self, raw: bytes) -> None:
        self._lines.append(raw.decode("latin-1"))
        self._wake.set()

    def start_serving(self) -> None:
        self._task = asyncio.create_task(self._serve())

    def stop_serving(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None
        self._lines.clear()

    async def _serve(self) -> None:
        while True:
            while not self._lines:
                self._wake.clear()
                await self._wake.wait()
            await self.handle(self._lines.popleft())

    async def handle(self, text: str) -> None:
        raise NotImplementedError
