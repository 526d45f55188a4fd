"""The ``led-board`` device: an Arduino switching LEDs through solid-state relays, over serial.

The line protocol (the firmware in ``firmware/leds/leds.ino`` and the simulator both speak it;
docs/simulator.md and docs/instruments.md describe it)::

    ID?                 -> ID LABFLOW-LEDS 1.0 CHANNELS 4
    ON <ch|ALL>         -> OK
    OFF <ch|ALL>        -> OK
    LEVEL <ch|ALL> <n>  -> OK          n = 0..255, the PWM duty used while on
    STATE?              -> STATE 1:ON:255 2:OFF:255 ...
    (errors)            -> ERR 1 UNKNOWN COMMAND | ERR 2 BAD CHANNEL | ERR 3 BAD LEVEL | ...

Channels are the board's own numbers, 1..N. Levels in the API are fractions in [0, 1]. The
light does not follow a switch at once: ``settle_s`` is waited after switching on, and
``wait_dark()`` waits for what is left of ``decay_s`` since the LEDs went off, so the decay can
overlap whatever the caller does meanwhile (lifting, moving).
"""

from __future__ import annotations

import logging
import re
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from labflow import clock as clocks
from labflow.serialio import LineError, SerialLine

log = logging.getLogger("labflow.leds")
_ID = re.compile(r"ID\s+(\S+)\s+(\S+)\s+CHANNELS\s+(\d+)", re.I)
_STATE = re.compile(r"(\d+):(ON|OFF):(\d+)", re.I)


class LedParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="serial port, e.g. /dev/ttyACM0 or the simulator's pty")
    baudrate: int = Field(115200, gt=0)
    # The project's timing model (docs/simulator.md): 1.0 s each, five of the light's 0.2 s
    # time constants.
    settle_s: float = Field(1.0, ge=0, description="wait after switching on (5 time constants)")
    decay_s: float = Field(1.0, ge=0, description="dark after switching off, before a dark sweep")
    timeout_s: float = Field(1.0, gt=0, description="for each reply")
    retries: int = Field(2, ge=0, le=10, description="re-sends after a bad or missing reply")
    boot_s: float = Field(3.0, ge=0, le=60, description="longest boot after the port opens or "
                          "reconnects (an Uno resets then: about 2.5 s); 0: never booting")


def duty(level: float) -> int:
    """A level in [0, 1] as the board's PWM duty, 0..255."""
    if not 0.0 <= level <= 1.0:
        raise ValueError(f"LED level {level!r} is outside [0, 1]")
    return round(255 * level)


class LedBoard:
    """A :class:`labflow.protocols.Light` (``set``, ``off``) plus ``set_many``, ``set_all``,
    ``wait_dark`` and ``state``."""

    Params = LedParams

    def __init__(self, port: str, **params: Any) -> None:
        self.p = LedParams(port=port, **params)
        self.line = SerialLine(self.p.port, "led-board", self.p.baudrate, self.p.timeout_s,
                               self.p.retries, boot_s=self.p.boot_s)
        self.line.on_reconnect = self._restore
        self.channels = 0
        self.firmware = ""
        self.wanted: dict[int, int] = {}  # channel -> duty, for the channels meant to be on
        self.resets = 0  # times the board came back from a disconnect (and was restored)
        self._off_at: float | None = None
        self._on_at: float | None = None

    @staticmethod
    def estimate_settle_s(params: LedParams) -> float:
        """Modelled seconds from switching on to a steady light (for dry runs)."""
        return params.settle_s

    # -- lifecycle --

    async def open(self) -> None:
        await self.line.open()
        reply = await self.line.request("ID?", accept=lambda r: bool(_ID.fullmatch(r)))
        m = _ID.fullmatch(reply)
        assert m is not None
        self.firmware = f"{m.group(1)} {m.group(2)}"
        self.channels = int(m.group(3))
        await self._command("OFF ALL")  # a known state, whatever the board held before
        self.wanted = {}

    async def close(self) -> None:
        try:
            if self.channels:
                await self.off()
        finally:
            await self.line.close()

    async def __aenter__(self) -> LedBoard:
        await self.open()
        return self

    async def __aexit__(self, *_: Any) -> None:
        await self.close()

    # -- wire --

    async def _command(self, text: str) -> None:
        # Channels and levels are checked before sending, so an ERR means the line garbled
        # the command: sending it again is the cure.
        await self.line.request(text, accept=lambda r: r.upper() == "OK")

    async def _restore(self) -> None:
        """After a USB reset the board boots dark: put back what was meant to be on."""
        self.resets += 1
        log.warning("led-board reset by a disconnect; restoring %s", self.wanted or "all off")
        for ch, n in sorted(self.wanted.items()):
            await self.line.request(f"LEVEL {ch} {n}", accept=lambda r: r.upper() == "OK")
            await self.line.request(f"ON {ch}", accept=lambda r: r.upper() == "OK")
        if self.wanted:  # booted dark: the light rises again from now
            self._on_at = clocks.get().now()

    def _check(self, channel: int) -> None:
        if not 1 <= channel <= self.channels:
            raise ValueError(f"LED channel {channel} does not exist (1..{self.channels})")

    # -- the Light protocol --

    async def set(self, channel: int, level: float) -> None:
        """One channel at ``level`` (0 switches it off), then the settle wait if it lit."""
        await self.set_many({channel: level})

    async def set_many(self, levels: dict[int, float], settle: bool = True) -> None:
        """Several channels at once, then one settle wait if any lit (``settle``: else
        :meth:`wait_lit` waits it)."""
        duties = {ch: duty(lv) for ch, lv in levels.items()}
        for ch in duties:
            self._check(ch)
        changed = any(self.wanted.get(ch, 0) != n for ch, n in duties.items())
        for ch, n in sorted(duties.items()):
            if n == 0:
                await self._command(f"OFF {ch}")
                self.wanted.pop(ch, None)
            else:
                await self._command(f"LEVEL {ch} {n}")
                await self._command(f"ON {ch}")
                self.wanted[ch] = n
        if changed and self.wanted:
            self._on_at = clocks.get().now()  # the light on the sample changes from now
        if any(duties.values()) and settle:
            await self.wait_lit()

    async def set_all(self, level: float, settle: bool = True) -> None:
        """Every channel at ``level``, in two commands, then the settle wait (``settle``:
        else :meth:`wait_lit` waits it)."""
        n = duty(level)
        if n == 0:
            await self.off()
            return
        wanted = dict.fromkeys(range(1, self.channels + 1), n)
        await self._command(f"LEVEL ALL {n}")
        await self._command("ON ALL")
        if wanted != self.wanted:
            self._on_at = clocks.get().now()  # the light on the sample changes from now
        self.wanted = wanted
        if settle:
            await self.wait_lit()

    async def wait_lit(self, early_s: float = 0.0) -> float:
        """Wait for what is left of ``settle_s`` since the LEDs were last switched, less
        ``early_s`` (for a query sent that long before the light is steady); returns the
        wait."""
        if self._on_at is None or not self.wanted:
            return 0.0
        return await _wait_out(self._on_at, self.p.settle_s - early_s)

    async def off(self) -> None:
        """Every channel off; the decay starts now (see :meth:`wait_dark`)."""
        was_lit = bool(self.wanted)
        await self._command("OFF ALL")
        self.wanted = {}
        if was_lit:
            self._off_at = clocks.get().now()

    async def wait_dark(self, early_s: float = 0.0) -> float:
        """Wait for what is left of ``decay_s`` since the LEDs went off, less ``early_s`` (as
        :meth:`wait_lit`); returns the wait."""
        if self._off_at is None or self.wanted:
            return 0.0
        return await _wait_out(self._off_at, self.p.decay_s - early_s)

    async def state(self) -> dict[int, tuple[bool, int]]:
        """``{channel: (on, duty)}`` as the board reports it."""
        reply = await self.line.request("STATE?", accept=lambda r: r.upper().startswith("STATE"))
        found = {int(c): (s.upper() == "ON", int(n)) for c, s, n in _STATE.findall(reply)}
        if len(found) != self.channels:
            raise LineError(f"led-board: STATE? gave {reply!r}")
        return found


async def _wait_out(since: float, span_s: float) -> float:
    """Sleep for what is left of ``span_s`` seconds after ``since``; returns that wait."""
    left = span_s - (clocks.get().now() - since)
    if left > 0:
        await clocks.get().sleep(left)
    return max(0.0, left)
