"""One request, one reply line, over a serial port (pyserial-asyncio), with bounded recovery.

Shared by the small line-protocol boards (the LED board, the profilometer gauge). A reply that
does not come in time, or a port that vanished (a USB disconnect), is recovered from a bounded
number of times: the port is reopened by its path and the request sent again. Requests must
therefore be idempotent (absolute settings and queries), which both protocols are.

A board may be booting when its port opens: an Arduino Uno resets on open (and after a USB
reconnect) and runs its bootloader for up to about 3 s, deaf to the line, before its sketch
prints ``READY ...``. So for ``boot_s`` after each (re)connect, until the board says anything,
an unanswered request is sent again without counting as a try, and a ``READY`` line is taken
as the boot ending (the request goes again at once), never as a reply. A board that is not
booting answers the first request, so waiting costs nothing there.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from labflow import clock as clocks
from labflow.errors import UsageError
from labflow.errors import tries as count_tries

log = logging.getLogger("labflow.serial")


class LineError(RuntimeError):
    """The device did not answer usefully within the allowed tries."""


class SerialLine:
    def __init__(
        self,
        port: str,
        name: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        retries: int = 2,
        reconnect_delay_s: float = 0.25,
        reconnect_attempts: int = 8,
        boot_s: float = 3.0,
    ) -> None:
        self.port, self.name, self.baudrate = port, name, baudrate
        self.timeout_s, self.retries, self.boot_s = timeout_s, retries, boot_s
        self._boot_until: float | None = None  # clock time the boot wait ends; None: board up
        self.reconnect_delay_s, self.reconnect_attempts = reconnect_delay_s, reconnect_attempts
        self.reconnects = 0
        self.recovered = 0  # requests that needed a second try
        self.on_reconnect: Callable[[], Any] | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        try:
            await self._connect()
        except (OSError, ValueError) as exc:
            raise UsageError(f"{self.name}: cannot open {self.port}: {_why(exc)}") from None

    async def _connect(self) -> None:
        import serial_asyncio

        self._reader, self._writer = await serial_asyncio.open_serial_connection(
            url=self.port, baudrate=self.baudrate
        )
        self._boot_until = clocks.get().now() + self.boot_s if self.boot_s > 0 else None

    async def close(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):  # a port that is gone cannot be flushed
                await writer.wait_closed()

    async def _reconnect(self) -> None:
        await self.close()
        delay = self.reconnect_delay_s
        for attempt in range(1, self.reconnect_attempts + 1):
            await clocks.get().sleep(delay)
            try:
                await self._connect()
            except (OSError, ValueError):
                delay = min(2 * delay, 4.0)
                continue
            self.reconnects += 1
            log.warning("%s: reconnected to %s (attempt %d)", self.name, self.port, attempt)
            if self.on_reconnect is not None:
                result = self.on_reconnect()
                if asyncio.iscoroutine(result):
                    await result
            return
        raise LineError(f"{self.name}: {self.port} did not come back after a disconnect")

    def _drain(self) -> None:
        """Drop stale input (a late reply to an earlier, timed-out request)."""
        reader = self._reader
        buffer = getattr(reader, "_buffer", None)
        if buffer is not None:
            buffer.clear()

    async def request(
        self,
        line: str,
        accept: Callable[[str], bool] | None = None,
        timeout_s: float | None = None,
    ) -> str:
        """Send ``line``; return the first reply line (``accept`` may reject a garbled one).

        ``timeout_s`` replaces the line's own timeout for a request that takes long (a scan).
        """
        wait = timeout_s or self.timeout_s
        last = "no answer"
        attempt = 0
        while attempt <= self.retries:
            if attempt:
                self.recovered += 1
            attempt += 1
            try:
                if self._writer is None or self._writer.is_closing():
                    await self._reconnect()
                self._drain()
                assert self._writer is not None and self._reader is not None
                self._writer.write(line.encode("ascii") + b"\n")
                await self._writer.drain()
                async with clocks.get().timeout(self._boot_wait(wait)):
                    raw = await self._reader.readline()
                if not raw:
                    raise ConnectionError("port closed")
                reply = raw.decode("ascii", "replace").strip()
            except TimeoutError:
                if self._still_booting():
                    attempt -= 1  # a booting board is deaf: this try does not count
                    continue
                last = f"no answer within {wait:g} s"
                self._warn_retry(last, line, attempt)
                continue
            except (OSError, ConnectionError, asyncio.IncompleteReadError) as exc:
                last = f"link lost ({_why(exc)})"
                log.warning("%s: %s during %r; reconnecting", self.name, last, line)
                await self._reconnect()
                continue
            if self._boot_until is not None:
                self._boot_until = None  # the board speaks: its boot is over
                if reply.upper().startswith("READY"):
                    log.info("%s: %s is ready (%s)", self.name, self.port, reply)
                    attempt -= 1  # what was sent before it went to the bootloader
                    continue
            if accept is None or accept(reply):
                return reply
            last = f"unexpected reply {reply!r}"
            self._warn_retry(last, line, attempt)
        tries = count_tries(self.retries + 1)
        raise LineError(f"{self.name}: {line!r}: {last} ({tries})")

    def _warn_retry(self, what: str, line: str, attempt: int) -> None:
        """Warn that ``line`` goes again, unless that was its last try (the error says it)."""
        if attempt <= self.retries:
            log.warning("%s: %s to %r; trying again", self.name, what, line)

    def _boot_wait(self, wait: float) -> float:
        """How long to wait for a reply: while booting, no later than the boot's end."""
        if self._boot_until is None:
            return wait
        return max(min(wait, self._boot_until - clocks.get().now()), 0.0)

    def _still_booting(self) -> bool:
        """Whether the boot wait goes on; at its end, with not a word from the board, fail."""
        if self._boot_until is None:
            return False
        if clocks.get().now() < self._boot_until:
            return True
        self._boot_until = None
        raise LineError(
            f"{self.name}: {self.port} said nothing within its {self.boot_s:g} s boot time "
            "(boot_s): is the board powered and running its firmware?"
        )


def _why(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
