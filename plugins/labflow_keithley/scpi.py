"""The SCPI a 2400-series source meter is sent, and how its answers are read.

Pure functions, no I/O: the driver sends what these build, and the protocol tests assert the
exact lines. Readings come back as ``:FORM:ELEM VOLT,CURR,STAT`` triples; bit 3 of the status
word is the instrument's own compliance flag.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

OVERFLOW = 9.91e37  # what the instrument sends for a reading it could not make
_OVERFLOW_AT = 9.9e37
STATUS_COMPLIANCE = 1 << 3  # status word: the source hit its compliance limit


class InstrumentError(RuntimeError):
    """The instrument reported errors, or answered something that is not a reading."""


def configure_lines(
    compliance_a: float,
    nplc: float,
    source_delay_s: float,
    voltage_range_v: float | None,
    current_range_a: float | None,
) -> list[str]:
    """Voltage source, current sense, readings as (V, I) pairs; ``None`` ranges are auto."""
    lines = [
        ":SOUR:FUNC VOLT",
        ":SOUR:VOLT:MODE FIX",
        ":SOUR:VOLT:RANG:AUTO ON"
        if voltage_range_v is None
        else f":SOUR:VOLT:RANG {voltage_range_v:g}",
        ':SENS:FUNC "CURR"',
        f":SENS:CURR:PROT {compliance_a:g}",
        ":SENS:CURR:RANG:AUTO ON"
        if current_range_a is None
        else f":SENS:CURR:RANG {current_range_a:g}",
        f":SENS:CURR:NPLC {nplc:g}",
        f":SOUR:DEL {source_delay_s:g}",
        ":FORM:ELEM VOLT,CURR,STAT",
        ":TRIG:COUN 1",
    ]
    return lines


def linear_steps(voltages: Sequence[float]) -> tuple[float, float, int] | None:
    """(start, stop, points) when ``voltages`` is an evenly spaced ramp, else ``None``."""
    v = np.asarray(voltages, float)
    if len(v) < 2:
        return None
    expected = np.linspace(v[0], v[-1], len(v))
    tol = 1e-9 * max(1.0, float(np.max(np.abs(v))))
    if not np.allclose(v, expected, rtol=0, atol=tol) or v[0] == v[-1]:
        return None
    return float(v[0]), float(v[-1]), len(v)


def sweep_lines(start: float, stop: float, points: int) -> list[str]:
    """The built-in linear staircase sweep: one trigger per point, then one ``:READ?``."""
    return [
        f":SOUR:VOLT:STAR {start:g}",
        f":SOUR:VOLT:STOP {stop:g}",
        f":SOUR:SWE:POIN {points:d}",
        ":SOUR:VOLT:MODE SWE",
        f":TRIG:COUN {points:d}",
    ]


def trace_sweep_message(start: float, stop: float, points: int, output_on: bool) -> str:
    """One message: the staircase at the bias ``start``, its readings kept in the trace
    buffer, run to its end (``*OPC?`` answers once the last reading is taken), then fixed mode
    again. The readings stay in the buffer for :func:`fetch_trace_message`, so the host is free
    between the last reading and the transfer (a buffered sweep's "trigger model")."""
    return ";".join([
        f":SOUR:VOLT {start:g}", *sweep_lines(start, stop, points),
        ":TRAC:CLE", f":TRAC:POIN {points:d}", ":TRAC:FEED SENS", ":TRAC:FEED:CONT NEXT",
        *([] if output_on else [":OUTP ON"]), ":INIT", "*OPC?", *end_sweep_lines(),
    ])


def fetch_trace_message() -> str:
    """The trace buffer's readings, as ``:READ?`` gives them."""
    return ":TRAC:DATA?"

LIST_POINTS = 100  # the most voltages a 2400's source list holds


def list_lines(voltages: Sequence[float]) -> list[str]:
    """The source list sweep: one trigger per voltage, in the order given, then one ``:READ?``
    (the adaptive sweep's coarse-to-fine points, which no staircase can step through)."""
    return [
        ":SOUR:LIST:VOLT " + ",".join(f"{v:.10g}" for v in voltages),
        ":SOUR:VOLT:MODE LIST",
        f":TRIG:COUN {len(voltages):d}",
    ]


def end_sweep_lines() -> list[str]:
    """Back to fixed mode after a sweep; the output already sits at the bias level."""
    return [":SOUR:VOLT:MODE FIX", ":TRIG:COUN 1"]


def burst_lines(level: float, count: int, nplc: float) -> list[str]:
    """``count`` readings at a fixed ``level``, quick: no source delay, ``nplc`` integration.

    One message (``;``-joined), then one ``:READ?`` returns them all; for a contact check on a
    level the output already holds, so no settling is needed between them.
    """
    return [f":SOUR:VOLT:MODE FIX;:SOUR:VOLT {level:g};:SOUR:DEL 0;"
            f":SENS:CURR:NPLC {nplc:g};:TRIG:COUN {count:d}"]


def end_burst_lines(nplc: float, source_delay_s: float) -> list[str]:
    """Back to the configured integration, source delay and one reading per trigger."""
    return [f":SENS:CURR:NPLC {nplc:g};:SOUR:DEL {source_delay_s:g};:TRIG:COUN 1"]


def ramp_levels(start: float, step: float) -> list[float]:
    """Levels from ``start`` to 0 V in steps of at most ``step`` volts, ending exactly at 0."""
    if start == 0 or not math.isfinite(start):
        return [0.0]
    n = max(1, math.ceil(abs(start) / step - 1e-9))
    return [start * (1 - i / n) for i in range(1, n)] + [0.0]


@dataclass
class Readings:
    """Sourced voltages and measured currents; unreadable points are NaN and flagged."""

    voltage: np.ndarray
    current: np.ndarray
    overflow: np.ndarray  # bool per point: the instrument sent its overflow value
    compliance: np.ndarray  # bool per point: the current sat at the compliance limit

    @property
    def flags(self) -> list[str]:
        out = []
        if self.overflow.any():
            out.append("overflow")
        if self.compliance.any():
            out.append("compliance")
        return out


def parse_readings(text: str, expected: int | None = None) -> Readings:
    """Parse ``V,I,STAT,V,I,STAT,...``; overflow (9.91e37) becomes NaN with a flag."""
    try:
        values = np.array([float(p) for p in text.strip().split(",")], float)
    except ValueError:
        raise InstrumentError(f"not a reading: {text.strip()[:60]!r}") from None
    if len(values) % 3:
        raise InstrumentError(f"expected (V, I, status) triples, got {len(values)} numbers")
    rows = values.reshape(-1, 3)
    if expected is not None and len(rows) != expected:
        raise InstrumentError(f"expected {expected} readings, got {len(rows)}")
    v, i = rows[:, 0].copy(), rows[:, 1].copy()
    status = rows[:, 2].astype(np.int64)
    overflow = np.abs(i) >= _OVERFLOW_AT
    i[overflow] = np.nan
    v[np.abs(v) >= _OVERFLOW_AT] = np.nan
    compliance = (status & STATUS_COMPLIANCE) != 0
    return Readings(v, i, overflow, compliance)


def parse_error(text: str) -> tuple[int, str]:
    """``-113,"Undefined header"`` -> (-113, 'Undefined header')."""
    code, _, message = text.strip().partition(",")
    try:
        return int(code), message.strip().strip('"')
    except ValueError:
        raise InstrumentError(f"not an error-queue entry: {text.strip()[:60]!r}") from None
