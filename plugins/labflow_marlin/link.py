"""The line-numbered, flow-controlled channel to one Marlin controller.

Every byte to and from the controller passes through :class:`MarlinLink`. It numbers and
checksums lines, keeps at most ``max_in_flight`` of them unacknowledged (Marlin answers each
line with exactly one ``ok``, in order), replays from the line a ``Resend:`` names, and holds a
deadline per line that ``echo:busy`` keepalives extend. The caller says how long each command
may take (from the motion model); the link never picks a timeout of its own.

Resend bookkeeping: Marlin answers a line it refuses with ``Error:``, ``Resend: n`` and an
``ok`` that acknowledges nothing, and empties its receive buffer first. So on ``Resend: n``
every line from ``n`` on is sent again, in order, and the lines before ``n`` count as taken
(even if their ``ok`` was lost). A copy that reaches the controller twice is refused by its
line number, with a ``Resend`` for the line after the last one it took, which settles it.

Lost acknowledgements: an ``ok`` garbled on the way back would leave every later ``ok``
credited to the line before its own. A position report cannot be mistaken, so it settles the
oldest ``M114`` in flight and every line before it. When a line outlives its deadline while the
controller is still talking, the link sends one ``M114`` to find out; a controller that has
said nothing since the line went out has simply stopped answering, and the line fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Callable

from labflow import clock
from labflow_marlin import gcode

HISTORY = 256  # lines kept for replay; Marlin never asks for one further back than its buffer
MAX_UNKNOWN_REPLAYS = 2  # a command still "unknown" after this many sends really is unknown


class MarlinError(Exception):
    """The controller failed, refused, or could not be reached."""


class MarlinTimeout(MarlinError):
    """A line got no ``ok`` within its computed deadline."""


class MarlinDisconnected(MarlinError):
    """The serial connection closed under us."""


class Line:
    """One host line: its command, number, framed bytes, deadline and eventual reply."""

    __slots__ = ("command", "n", "data", "timeout_s", "deadline", "future", "replays", "heard")

    def __init__(self, command: str, timeout_s: float, future: asyncio.Future) -> None:
        self.command = command
        self.timeout_s = timeout_s
        self.future = future
        self.n: int | None = None
        self.data = b""
        self.deadline = math.inf
        self.replays = 0  # times sent again after an "Unknown command" answer
        self.heard = 0  # reply lines received before this one was (last) sent

    def __repr__(self) -> str:
        return f"<line {self.n} {self.command!r}>"


Recorder = Callable[[str, str], None]


class MarlinLink:
    """Talks to one controller over an asyncio (reader, writer) pair; see the module doc."""

    def __init__(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        *,
        name: str = "marlin",
        max_in_flight: int = 4,
        busy_grace_s: float = 5.0,
        sync_s: float = 2.0,
        record: Recorder | None = None,
        on_fail: Callable[[MarlinError], None] | None = None,
    ) -> None:
        if max_in_flight < 1:
            raise ValueError("max_in_flight must be at least 1")
        self.name = name
        self.max_in_flight = max_in_flight
        self.busy_grace_s = busy_grace_s
        self.sync_s = sync_s
        self.syncs = 0  # M114 probes sent after a lost ok (for logs and tests)
        self._sync: Line | None = None
        self._heard = 0  # reply lines received, ever
        self.resends = 0  # replays requested by the controller (for logs and tests)
        self._reader, self._writer = reader, writer
        self._record = record
        self._on_fail = on_fail
        self._queue: deque[Line] = deque()  # waiting for room in the window
        self._in_flight: deque[Line] = deque()  # sent, awaiting their ok, oldest first
        self._history: dict[int, Line] = {}
        self._next_n = 1
        self._replies: list[str] = []  # reply lines since the last ok
        self._rejected = False  # a Resend came; the next ok closes it
        self._changed = asyncio.Event()
        self._failure: MarlinError | None = None
        self._tasks = [
            asyncio.ensure_future(self._read_loop()),
            asyncio.ensure_future(self._watchdog()),
        ]

    # -- public -----------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        return self._failure is None

    @property
    def in_flight(self) -> int:
        return len(self._in_flight)

    def submit(self, command: str, timeout_s: float) -> asyncio.Future[list[str]]:
        """Queue ``command``; the future gets its reply lines (without the ``ok``)."""
        self._raise_if_failed()
        future: asyncio.Future[list[str]] = asyncio.get_running_loop().create_future()
        self._queue.append(Line(command, timeout_s, future))
        self._pump()
        return future

    async def request(self, command: str, timeout_s: float) -> list[str]:
        """Send ``command`` and wait for its ``ok``; returns the reply lines before it."""
        return await self.submit(command, timeout_s)

    async def reset_numbering(self) -> None:
        """``M110 N0`` as line 0: the controller and we both count on from 1.

        A bare newline first ends any partial line a previous session left in its buffer.
        Anything still pending is abandoned. The caller bounds the wait (a handshake retries).
        """
        self._raise_if_failed()
        for old in [*self._in_flight, *self._queue]:
            if not old.future.done():
                old.future.set_exception(MarlinError("abandoned by a line-number reset"))
                old.future.exception()
        self._in_flight.clear()
        self._queue.clear()
        future: asyncio.Future[list[str]] = asyncio.get_running_loop().create_future()
        line = Line("M110 N0", math.inf, future)
        line.n, line.data = 0, gcode.frame(0, "M110 N0")
        self._history = {0: line}
        self._next_n = 1
        self._replies.clear()
        self._rejected = False
        self._write(b"\n", "")
        self._transmit(line)
        await future

    def write_now(self, text: str) -> None:
        """Write an unnumbered line at once, ahead of everything (``M112``)."""
        self._write(f"{text}\n".encode("ascii"), text)

    async def drain(self, timeout_s: float = 1.0) -> None:
        """Wait (briefly) until written bytes have left our buffer."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._writer.drain(), timeout_s)

    def fail(self, error: MarlinError) -> None:
        """Give up on the connection: every pending command gets ``error``."""
        if self._failure is not None:
            return
        self._failure = error
        pending = [*self._in_flight, *self._queue]
        self._queue.clear()
        self._in_flight.clear()
        for line in pending:
            if not line.future.done():
                line.future.set_exception(error)
                line.future.exception()  # nobody may be waiting; don't warn about it
        self._changed.set()
        with contextlib.suppress(Exception):
            self._writer.close()
        if self._on_fail is not None:
            self._on_fail(error)

    async def close(self) -> None:
        self.fail(MarlinDisconnected(f"{self.name}: connection closed"))
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await self._writer.wait_closed()

    # -- sending ----------------------------------------------------------------------------

    def _raise_if_failed(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _pump(self) -> None:
        """Send queued lines while the window has room."""
        while self._queue and len(self._in_flight) < self.max_in_flight and self.alive:
            line = self._queue.popleft()
            if line.n is None:
                self._number(line)
            self._transmit(line)

    def _number(self, line: Line) -> None:
        line.n, line.data = self._next_n, gcode.frame(self._next_n, line.command)
        self._next_n += 1
        self._history[line.n] = line
        self._history.pop(line.n - HISTORY, None)

    def _transmit(self, line: Line) -> None:
        line.heard = self._heard
        line.deadline = clock.get().now() + line.timeout_s
        self._in_flight.append(line)
        self._write(line.data, line.data.decode("ascii").rstrip())
        self._changed.set()

    def _write(self, data: bytes, text: str) -> None:
        if self._record and text:
            self._record(">", text)
        try:
            self._writer.write(data)
        except (OSError, RuntimeError) as exc:
            self.fail(MarlinDisconnected(f"{self.name}: write failed: {exc}"))

    # -- receiving --------------------------------------------------------------------------

    async def _read_loop(self) -> None:
        try:
            while self.alive:
                raw = await self._reader.readline()
                if not raw:
                    self.fail(MarlinDisconnected(f"{self.name}: the controller closed the port"))
                    return
                text = raw.decode("ascii", "replace").strip()
                if text:
                    if self._record:
                        self._record("<", text)
                    self._heard += 1
                    self._on_reply(text)
        except OSError as exc:  # pyserial's SerialException is an OSError
            self.fail(MarlinDisconnected(f"{self.name}: connection lost ({exc})"))

    def _on_reply(self, text: str) -> None:
        if gcode.is_ok(text):
            self._on_ok()
        elif (n := gcode.resend_line(text)) is not None:
            self._on_resend(n)
        elif gcode.is_busy(text):
            horizon = clock.get().now() + self.busy_grace_s
            for line in self._in_flight:
                line.deadline = max(line.deadline, horizon)
        else:
            self._replies.append(text)
        self._changed.set()

    def _on_ok(self) -> None:
        replies, self._replies = self._replies, []
        if self._rejected:  # the ok that closes an Error/Resend: it acknowledges nothing
            self._rejected = False
        elif self._in_flight and gcode.parse_position(replies) is not None:
            self._settle_through_position(replies)
        elif self._in_flight:
            line = self._in_flight[0]
            if _damaged_number(replies) and line.replays < MAX_UNKNOWN_REPLAYS:
                # We only send known commands: "unknown" means the line's "N" was damaged on
                # the way, and the controller took it as an unnumbered line it could not read.
                line.replays += 1
                self.resends += 1
                self._replay_from(line.n)
                return
            self._in_flight.popleft()
            if not line.future.done():
                line.future.set_result(replies)
        # else: an ok for nothing we sent (a previous session's); nothing to settle
        self._pump()

    def _settle_through_position(self, replies: list[str]) -> None:
        """A position report answers the oldest M114 in flight; every line before it was
        carried out too (Marlin works in order), even if its ok was lost on the way."""
        owner = next((line for line in self._in_flight if line.command == "M114"), None)
        if owner is None:
            owner = self._in_flight[0]
        while self._in_flight:
            line = self._in_flight.popleft()
            if not line.future.done():
                line.future.set_result(replies if line is owner else [])
            if line is owner:
                break
        if self._sync is not None and self._sync.future.done():
            self._sync = None

    def _on_resend(self, n: int) -> None:
        self.resends += 1
        self._rejected = True
        self._replies.clear()
        if n > self._next_n or (n < self._next_n and n not in self._history):
            self.fail(MarlinError(f"{self.name}: controller asked to resend line {n}, never sent"))
            return
        self._replay_from(n)

    def _replay_from(self, n: int) -> None:
        # Lines before n were taken, even if their ok got lost on the way back.
        numbered = [line for line in (*self._in_flight, *self._queue) if line.n is not None]
        for line in numbered:
            if line.n < n and not line.future.done():
                line.future.set_result([])
        # The controller empties its receive buffer before asking, so everything from n on
        # is sent again, in order; a copy that arrives twice is refused by its line number.
        replay = []
        for k in range(n, self._next_n):  # history is contiguous up to the newest line
            line = self._history[k]
            if line.future.done():  # settled already: replay it, but answer no one
                loop = asyncio.get_running_loop()
                stale = Line(line.command, line.timeout_s, loop.create_future())
                stale.n, stale.data = k, line.data
                line = stale
            replay.append(line)
        fresh = [line for line in self._queue if line.n is None]
        self._in_flight.clear()
        self._queue = deque([*replay, *fresh])
        self._pump()

    async def _watchdog(self) -> None:
        """Fails the link when the oldest unanswered line outlives its deadline."""
        clk = clock.get()
        while self.alive:
            if not self._in_flight:
                self._changed.clear()
                await self._changed.wait()
                continue
            late = min(self._in_flight, key=lambda line: line.deadline)
            if late.deadline == math.inf:  # a line whose caller keeps its own deadline
                self._changed.clear()
                await self._changed.wait()
                continue
            remaining = late.deadline - clk.now()
            if remaining <= 0 and self._sync is None and self._heard > late.heard:
                # The controller talks but this line got no ok: the ok may have been lost.
                # An M114 settles it: its position report proves every earlier line done.
                self._send_sync(late)
                continue
            if remaining <= 0:
                self.fail(
                    MarlinTimeout(
                        f"{self.name}: no answer to '{late.command}' within "
                        f"{late.timeout_s:.3g} s"
                    )
                )
                return
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                async with clk.timeout(remaining):
                    await self._changed.wait()

    def _send_sync(self, late: Line) -> None:
        self.syncs += 1
        loop = asyncio.get_running_loop()
        probe = Line("M114", self.sync_s, loop.create_future())
        self._number(probe)
        self._transmit(probe)
        self._sync = probe
        for line in self._in_flight:
            line.deadline = max(line.deadline, probe.deadline)
        late.timeout_s += self.sync_s  # what the error message will report


def _damaged_number(replies: list[str]) -> bool:
    return any(r.startswith("echo:Unknown command") for r in replies)
