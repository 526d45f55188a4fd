"""The ``keithley2400`` device: a 2400-series source meter over pyvisa.

Every VISA call is blocking, so each instrument owns one executor thread and every call goes
through it: calls can never interleave on the wire, and a make-safe queued behind an
in-flight sweep runs as soon as that sweep's last byte is read.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.errors import UsageError, tries
from labflow_keithley import scpi
from labflow_keithley.scpi import InstrumentError, Readings

log = logging.getLogger("labflow.keithley")
T = TypeVar("T")

SweepMode = Literal["point", "buffered"]
# Per reading, on top of integration and source delay: A/D and transfer overhead.
READING_OVERHEAD_S = 0.002
AUTOZERO_FACTOR = 2  # autozero (on after *RST) adds a reference conversion to each one
READING_TRANSFER_S = 0.005  # per reading coming back in a buffer's answer (for timeouts)


class KeithleyParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    resource: str = Field(description="VISA resource, e.g. TCPIP::127.0.0.1::5025::SOCKET")
    backend: str = Field("@py", description="pyvisa backend ('@py' is pyvisa-py)")
    compliance_A: float = Field(1e-4, gt=0, le=1.05, description="current compliance")
    nplc: float = Field(1.0, ge=0.01, le=10, description="integration time in power-line cycles")
    source_delay_s: float = Field(
        0.25, ge=0, le=60,
        description="settling before each reading (the photoconductor's, in the timing model)")
    voltage_range_V: float | None = Field(None, gt=0, le=210, description="None: auto range")
    current_range_A: float | None = Field(None, gt=0, le=1.05, description="None: auto range")
    mode: SweepMode = Field("buffered", description="point: one :READ? per point")
    timeout_s: float = Field(3.0, gt=0, description="VISA timeout beyond a call's modelled time")
    retries: int = Field(1, ge=0, le=5, description="re-sends after an instrument timeout")
    ramp_step_V: float = Field(5.0, gt=0, description="largest step when ramping to 0 V")
    read_termination: str = "\n"
    write_termination: str = "\n"
    reset: bool = Field(True, description="send *RST and *CLS on open")


def reading_s(p: KeithleyParams, line_hz: float) -> float:
    """Modelled seconds per reading: integration (doubled by autozero), the source delay and
    the A/D and transfer overhead (the timing model in docs/simulator.md)."""
    integration = AUTOZERO_FACTOR * p.nplc / line_hz
    return integration + p.source_delay_s + READING_OVERHEAD_S


class Keithley2400:
    """A :class:`labflow.protocols.SourceMeter`: ``sweep(voltages)`` and ``make_safe()``."""

    Params = KeithleyParams

    def __init__(self, resource: str, **params: Any) -> None:
        p = KeithleyParams(resource=resource, **params)
        self.p = p
        self.compliance_a = p.compliance_A
        self.mode: SweepMode = p.mode
        self.idn = ""
        self.level_v = 0.0  # what the source is believed to output now
        self.output_on = False
        self.retried = 0  # instrument timeouts recovered from, over the instrument's life
        self.line_hz = 50.0  # the mains frequency the instrument integrates over (asked on open)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="keithley")
        self._rm: Any = None
        self._inst: Any = None
        self._traced = 0  # readings a started sweep left in the trace buffer

    # -- plumbing --

    async def _call(self, fn: Callable[..., T], *args: Any) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    def _reading_s(self) -> float:
        return reading_s(self.p, self.line_hz)

    @staticmethod
    def estimate_sweep_s(params: KeithleyParams, points: int) -> float:
        """Modelled seconds for a sweep of ``points`` (for dry runs: 50 Hz mains, the slower
        case, as the instrument's own frequency is only known once it is open)."""
        return points * reading_s(params, 50.0)

    def _write(self, line: str) -> None:
        self._inst.write(line)

    def _query(self, line: str, modelled_s: float = 0.0) -> str:
        """A query whose one-off timeout is retried; the VISA timeout covers the work asked."""
        import pyvisa

        self._inst.timeout = int(1000 * (self.p.timeout_s + 2.0 * modelled_s))
        for attempt in range(self.p.retries + 1):
            try:
                return self._inst.query(line)
            except pyvisa.errors.VisaIOError as exc:
                if exc.error_code != pyvisa.constants.StatusCode.error_timeout:
                    raise InstrumentError(f"{line}: {exc.description}") from None
                if attempt == self.p.retries:
                    raise InstrumentError(
                        f"{line}: no answer within {self._inst.timeout / 1000:g} s "
                        f"({tries(attempt + 1)})"
                    ) from None
                log.warning("%s timed out; clearing and sending again", line)
                self.retried += 1
                self._inst.clear()  # drop anything half-arrived before asking again
        raise AssertionError("unreachable")

    # -- lifecycle --

    async def open(self) -> None:
        await self._call(self._open)

    def _open(self) -> None:
        import pyvisa

        try:
            self._rm = pyvisa.ResourceManager(self.p.backend)
            self._inst = self._rm.open_resource(
                self.p.resource,
                read_termination=self.p.read_termination,
                write_termination=self.p.write_termination,
                timeout=int(1000 * self.p.timeout_s),
            )
            # pyvisa-py connects lazily: the first exchange is what proves the line works.
            self.idn = self._query("*IDN?").strip()
            self._no_delay()
        except (pyvisa.errors.Error, InstrumentError, ValueError, OSError) as exc:
            self._discard()
            raise UsageError(f"keithley2400: cannot open {self.p.resource!r}: {exc}") from None
        if self.p.reset:
            self._write("*RST")
            self._write("*CLS")
        self.output_on, self.level_v = False, 0.0
        self._configure()

    def _no_delay(self) -> None:
        """On a raw socket, send each short command at once, not after the last one's ACK.

        Without TCP_NODELAY a command followed by a query waits out the peer's delayed ACK
        (40 ms on Linux) every time. pyvisa-py does not accept VI_ATTR_TCPIP_NODELAY through
        ``set_visa_attribute`` for SOCKET sessions, so it is set on the session's socket.
        """
        import socket

        session = getattr(self._inst.visalib, "sessions", {}).get(self._inst.session)
        sock = getattr(session, "interface", None)
        if isinstance(sock, socket.socket):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _discard(self) -> None:
        for handle in (self._inst, self._rm):
            if handle is not None:
                with contextlib.suppress(Exception):  # already broken; nothing to save
                    handle.close()
        self._inst = self._rm = None

    def _configure(self) -> None:
        p = self.p
        for line in scpi.configure_lines(
            p.compliance_A, p.nplc, p.source_delay_s, p.voltage_range_V, p.current_range_A
        ):
            self._write(line)
        self.line_hz = float(self._query(":SYST:LFR?"))
        errors = self._drain_errors()
        if errors:
            text = "; ".join(f"{code} {msg}" for code, msg in errors)
            raise InstrumentError(f"keithley2400 rejected its configuration: {text}")

    def _drain_errors(self, limit: int = 32) -> list[tuple[int, str]]:
        errors = []
        for _ in range(limit):
            code, message = scpi.parse_error(self._query(":SYST:ERR?"))
            if code == 0:
                break
            errors.append((code, message))
        return errors

    async def close(self) -> None:
        try:
            if self._inst is not None:
                await self.make_safe()
                await self._call(self._close)
        finally:
            self._executor.shutdown(wait=False)

    def _close(self) -> None:
        self._discard()

    async def __aenter__(self) -> Keithley2400:
        await self.open()
        return self

    async def __aexit__(self, *_: Any) -> None:
        await self.close()

    # -- measuring --

    async def sweep(self, voltages: Sequence[float]) -> np.ndarray:
        """Currents at ``voltages`` (NaN where the instrument overflowed)."""
        return (await self.iv(voltages)).current

    async def iv(self, voltages: Sequence[float], mode: SweepMode | None = None) -> Readings:
        """Source each voltage and read (V, I); the output stays on afterwards.

        ``buffered`` runs the instrument's own staircase sweep (one ``:READ?`` for all points)
        and needs evenly spaced voltages; ``point`` sets and reads one voltage at a time.
        """
        v = [float(x) for x in voltages]
        if not v or not all(np.isfinite(v)):
            raise ValueError("a sweep needs one or more finite voltages")
        mode = mode or self.mode
        if mode == "buffered":
            steps = scpi.linear_steps(v)
            if steps is None:
                raise ValueError("a buffered sweep needs two or more evenly spaced voltages")
            return await self._call(self._buffered, *steps)
        readings = []
        for level in v:  # one executor call per point, so a cancellation stops between points
            readings.append(await self._call(self._point, level))
        return _concat(readings)

    def _output(self, on: bool) -> None:
        if on != self.output_on:
            self._write(":OUTP ON" if on else ":OUTP OFF")
            self.output_on = on

    def _point(self, level: float) -> Readings:
        self._write(f":SOUR:VOLT {level:g}")
        self.level_v = level
        self._output(True)
        text = self._query(":READ?", self._reading_s())
        return scpi.parse_readings(text, expected=1)

    def _buffered(self, start: float, stop: float, points: int) -> Readings:
        # The bias level is where the output sits before the staircase and where the
        # instrument returns after it: the sweep's start, so that nothing ever jumps.
        self._write(f":SOUR:VOLT {start:g}")
        for line in scpi.sweep_lines(start, stop, points):
            self._write(line)
        self._output(True)
        self.level_v = start
        try:
            text = self._query(":READ?", points * self._reading_s())
        except BaseException:
            self.level_v = max(start, stop, key=abs)  # stopped mid-staircase: assume the worst
            raise
        finally:
            for line in scpi.end_sweep_lines():
                self._write(line)
        return scpi.parse_readings(text, expected=points)

    async def start_iv(self, voltages: Sequence[float]) -> None:
        """A buffered sweep run to its last reading, its readings left in the instrument's
        trace buffer for :meth:`fetch_iv`: the host can act (switch the LEDs, lift) while they
        come back over the bus. One message, one round trip; the output stays on at the
        sweep's start, the bias, as after :meth:`iv`."""
        steps = scpi.linear_steps([float(x) for x in voltages])
        if steps is None or not all(np.isfinite(voltages)):
            raise ValueError("a buffered sweep needs two or more evenly spaced voltages")
        await self._call(self._start_trace, *steps)

    def _start_trace(self, start: float, stop: float, points: int) -> None:
        message = scpi.trace_sweep_message(start, stop, points, self.output_on)
        self.level_v = max(start, stop, key=abs)  # until it answers: assume the worst
        self.output_on = True
        self._query(message, points * self._reading_s())
        self.level_v = start
        self._traced = points

    async def fetch_iv(self) -> Readings:
        """The readings of the last :meth:`start_iv` (once: the buffer is read out)."""
        return await self._call(self._fetch_trace)

    def _fetch_trace(self) -> Readings:
        points, self._traced = self._traced, 0
        if not points:
            raise InstrumentError("no started sweep to fetch")
        text = self._query(scpi.fetch_trace_message(), points * READING_TRANSFER_S)
        return scpi.parse_readings(text, expected=points)

    async def list_sweep(self, voltages: Sequence[float]) -> Readings:
        """Source ``voltages`` in the order given and read (V, I) at each, in one ``:READ?``
        of the instrument's source list (at most 100 voltages, any spacing). The output is
        set to the first voltage before and returns there after; it stays on."""
        v = [float(x) for x in voltages]
        if not 1 <= len(v) <= scpi.LIST_POINTS or not all(np.isfinite(v)):
            raise ValueError(f"a list sweep takes 1-{scpi.LIST_POINTS} finite voltages")
        return await self._call(self._list, v)

    def _list(self, v: list[float]) -> Readings:
        self._write(f":SOUR:VOLT {v[0]:.10g}")  # where it waits before and after the list
        for line in scpi.list_lines(v):
            self._write(line)
        self._output(True)
        self.level_v = v[0]
        try:
            text = self._query(":READ?", len(v) * self._reading_s())
        except BaseException:
            self.level_v = max(v, key=abs)  # stopped mid-list: assume the worst
            raise
        finally:
            for line in scpi.end_sweep_lines():
                self._write(line)
        return scpi.parse_readings(text, expected=len(v))

    async def measure_current(self, level: float) -> float:
        """One reading at ``level`` volts (NaN on overflow)."""
        return float((await self._call(self._point, float(level))).current[0])

    async def burst(self, level: float, count: int, nplc: float = 0.1) -> Readings:
        """``count`` quick readings at ``level`` volts (no source delay, ``nplc`` integration),
        in one ``:READ?``: the spread of a held level, e.g. to judge a contact. The output
        stays on at ``level``; the configured delay and integration are restored."""
        if not 1 <= count <= 2500 or not 0.01 <= nplc <= 10:
            raise ValueError("a burst takes 1-2500 readings at 0.01-10 NPLC")
        return await self._call(self._burst, float(level), int(count), float(nplc))

    def _burst(self, level: float, count: int, nplc: float) -> Readings:
        for line in scpi.burst_lines(level, count, nplc):
            self._write(line)
        self.level_v = level
        self._output(True)
        per_reading = AUTOZERO_FACTOR * nplc / self.line_hz + READING_OVERHEAD_S
        try:
            text = self._query(":READ?", count * per_reading)
        finally:
            for line in scpi.end_burst_lines(self.p.nplc, self.p.source_delay_s):
                self._write(line)
        return scpi.parse_readings(text, expected=count)

    # -- safety --

    async def make_safe(self) -> None:
        """Ramp the source to 0 V in steps of at most ``ramp_step_V``, then turn the output off.

        Queued on the instrument's own thread, so it follows any call already on the wire; it
        is shielded so that a cancellation arriving now cannot leave the output on.
        """
        if self._inst is None:
            return
        await asyncio.shield(self._call(self._make_safe))

    def _make_safe(self) -> None:
        if self.output_on:
            for level in scpi.ramp_levels(self.level_v, self.p.ramp_step_V):
                self._write(f":SOUR:VOLT {level:g}")
                self.level_v = level
        else:
            self._write(":SOUR:VOLT 0")
            self.level_v = 0.0
        self._write(":OUTP OFF")
        self.output_on = False
        # A round trip, so we know the instrument has executed the writes before calling it safe.
        state = self._query(":OUTP?").strip()
        if state not in ("0", "OFF"):
            raise InstrumentError(f"output still on after :OUTP OFF (reads {state!r})")

    def describe(self) -> str:
        return f"{self.idn or 'keithley2400'} at {self.p.resource}"


def _concat(parts: list[Readings]) -> Readings:
    return Readings(
        np.concatenate([r.voltage for r in parts]),
        np.concatenate([r.current for r in parts]),
        np.concatenate([r.overflow for r in parts]),
        np.concatenate([r.compliance for r in parts]),
    )
