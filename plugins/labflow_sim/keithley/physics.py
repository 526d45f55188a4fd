"""What the simulated SourceMeter reads: the current through the film, and what a reading costs.

The current comes from the lab: the conductance under the probe's tips at that instant, under
the illumination of that instant (``sample(t) -> siemens``; 0 with the tips off the film, an
open circuit). Sourcing voltage, the current clips at the compliance (status bit 3); on a
fixed current range it overflows past the range. Sourcing current, the voltage clips at its
compliance. Noise is a floor, a part of the range and a part of the current, scaled by
1 / sqrt(NPLC x filter count).

A film whose current is not ohmic (``iv`` in the config, :mod:`labflow_sim.ivlaw`) reads
G times the law's voltage in place of G times the source level; the law hears every level the
terminals take (:meth:`ReadingModel.bias`).

Every reading costs the source delay plus the trigger delay plus the integration, NPLC / line
frequency per A/D conversion (one per measured function, times the filter count when the
filter is on, doubled by autozero's reference conversions), plus ``reading_overhead_s``.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow_sim.ivlaw import IvLaw

OVERFLOW = 9.91e37  # what a 2400 sends for a reading it cannot give
ELEMENTS = ("VOLT", "CURR", "RES", "TIME", "STAT")  # a reading's fields, in the order sent


class KeithleyConfig(BaseModel):
    """The ``keithley`` section of the simulator config."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: Literal["2400", "2425"] = "2400"
    port: int = Field(0, ge=0, le=65535, description="TCP port on 127.0.0.1 (0: any free one)")
    message_s: float = Field(0.002, ge=0, description="cost of handling one message")
    round_trip_s: float = Field(
        0.030, ge=0, description="cost of a message holding a query, in place of message_s")
    reading_transfer_s: float = Field(
        0.005, ge=0, description="per reading sent back, in answers of more than one reading")
    reading_overhead_s: float = Field(
        0.0017, ge=0, description="A/D and processing time per reading, beyond integration")
    auto_delay_s: float = Field(0.001, ge=0, description="source delay while SOUR:DEL:AUTO ON")
    noise_floor_a: float = Field(2e-12, ge=0, description="current noise at NPLC 1, amps")
    noise_range: float = Field(1e-5, ge=0, description="current noise per amp of range")
    noise_rel: float = Field(1e-4, ge=0, description="relative noise of the current")
    short_s: float = Field(0.1, gt=0, description="conductance of a shorted contact (fault)")


@dataclass(frozen=True)
class Limits:
    """A model's maximum source values and its ranges, most sensitive first."""

    v_max: float
    i_max: float
    v_ranges: tuple[float, ...]
    i_ranges: tuple[float, ...]


MODELS = {
    "2400": Limits(210.0, 1.05, (0.21, 2.1, 21.0, 210.0),
                   (1.05e-6, 1.05e-5, 1.05e-4, 1.05e-3, 1.05e-2, 1.05e-1, 1.05)),
    "2425": Limits(105.0, 3.15, (0.21, 2.1, 21.0, 105.0),
                   (1.05e-5, 1.05e-4, 1.05e-3, 1.05e-2, 1.05e-1, 1.05, 3.15)),
}


def fit_range(ranges: tuple[float, ...], value: float) -> float:
    """The most sensitive range that holds ``value``."""
    return next((r for r in ranges if abs(value) <= r), ranges[-1])


@dataclass
class Source:
    """One source function's settings (voltage or current)."""

    level: float = 0.0
    range: float = 21.0
    auto_range: bool = True
    mode: str = "FIX"
    start: float = 0.0
    stop: float = 0.0
    points: int = 2500
    values: list[float] = field(default_factory=lambda: [0.0])  # :SOURce:LIST


@dataclass
class Settings:
    """Everything ``*RST`` restores: what the command tree sets and a reading depends on."""

    function: str = "VOLT"
    volt: Source = field(default_factory=Source)
    curr: Source = field(default_factory=lambda: Source(range=1.05e-4))
    spacing: str = "LIN"
    direction: str = "UP"
    sweep_ranging: str = "BEST"
    delay: float = 0.0
    delay_auto: bool = True
    clear_auto: bool = False
    off_mode: str = "NORM"
    output: bool = False
    sense: list[str] = field(default_factory=lambda: ["CURR"])
    concurrent: bool = True
    protection: dict[str, float] = field(default_factory=lambda: {"CURR": 1.05e-4, "VOLT": 21.0})
    meas_range: dict[str, float] = field(default_factory=lambda: {"CURR": 1.05e-4, "VOLT": 21.0,
                                                                   "RES": 2.1e5})
    meas_auto: dict[str, bool] = field(default_factory=lambda: {"CURR": True, "VOLT": True,
                                                                 "RES": True})
    nplc: float = 1.0
    filter_on: bool = False
    filter_count: int = 10
    filter_type: str = "REP"
    elements: list[str] = field(default_factory=lambda: list(ELEMENTS))
    trig_count: int = 1
    arm_count: int = 1
    trig_delay: float = 0.0
    trig_source: str = "IMM"
    arm_source: str = "IMM"
    line_freq: float = 60.0
    autozero: bool = True
    remote_sense: bool = False
    terminals: str = "FRON"
    trace_points: int = 100
    trace_feed: str = "SENS"
    trace_control: str = "NEV"
    res_mode: str = "MAN"

    def source(self) -> Source:
        """The settings of the function being sourced."""
        return self.volt if self.function == "VOLT" else self.curr


@dataclass
class Reading:
    volt: float
    curr: float
    res: float
    time: float
    status: int


class ReadingModel:
    """Readings from settings, on the lab's clock, with the instrument's own noise stream."""

    def __init__(self, config: KeithleyConfig, sample: Callable[[float], float],
                 seed: int, iv: IvLaw | None = None) -> None:
        self.config = config
        self.limits = MODELS[config.model]
        self.sample = sample
        self.iv = iv  # None: every film is ohmic
        self.rng = np.random.default_rng([seed, 0x2400])

    def bias(self, level: float) -> None:
        """The terminals take ``level`` volts now (0 with the output off)."""
        if self.iv is not None:
            self.iv.bias(level, _loop_time())

    def point_time(self, s: Settings) -> tuple[float, float]:
        """(delays, integration) of one reading, in seconds."""
        conversions = max(1, sum(f in s.sense for f in ("VOLT", "CURR")))
        if s.filter_on and s.filter_type == "REP":
            conversions *= s.filter_count
        if s.autozero:  # a zero-reference conversion beside each signal conversion
            conversions *= 2
        delay = self.config.auto_delay_s if s.delay_auto else s.delay
        integration = conversions * s.nplc / s.line_freq + self.config.reading_overhead_s
        return delay + s.trig_delay, integration

    def levels(self, s: Settings, n: int) -> list[float]:
        """The source level of each of ``n`` readings: fixed, a sweep or the list."""
        src = s.source()
        if src.mode == "FIX":
            return [src.level] * n
        if src.mode == "LIST":
            seq = src.values
        elif s.spacing == "LOG" and src.start * src.stop > 0:
            seq = list(np.geomspace(src.start, src.stop, src.points))
        else:
            seq = list(np.linspace(src.start, src.stop, src.points))
        if s.direction == "DOWN":
            seq = seq[::-1]
        return [float(seq[k % len(seq)]) for k in range(n)]

    async def sweep(self, s: Settings, t_ref: float, short: bool,
                    at_level: Callable[[float], None]) -> list[Reading]:
        """ARM:COUN x TRIG:COUN readings, each after its delays and integration; ``at_level``
        hears each level as the terminals take it. ``short``: the contact is shorted."""
        loop = asyncio.get_running_loop()
        readings = []
        delay, integration = self.point_time(s)
        for level in self.levels(s, s.arm_count * s.trig_count):
            at_level(level)
            await asyncio.sleep(delay + integration)
            t = loop.time() - 0.5 * integration  # the middle of the integration
            readings.append(self.reading(s, level, t, t - t_ref, short))
        return readings

    def reading(self, s: Settings, level: float, t: float, stamp: float,
                short: bool = False) -> Reading:
        """One reading at source ``level``, of the film's conductance at time ``t``."""
        cfg = self.config
        g = cfg.short_s if short else max(0.0, self.sample(t))
        averages = s.filter_count if s.filter_on else 1
        scale = 1.0 / math.sqrt(max(s.nplc, 0.01) * averages)
        status = 1 << 2 if s.terminals == "FRON" else 0
        status |= (1 << 11) * ("VOLT" in s.sense) | (1 << 12) * ("CURR" in s.sense)
        status |= (1 << 13) * ("RES" in s.sense) | (1 << 22) * s.remote_sense
        if s.function == "VOLT":
            status |= 1 << 14
            v, i = level, g * (level if self.iv is None else self.iv.volts(level, t))
            limit = s.protection["CURR"]
            rng = fit_range(self.limits.i_ranges, min(abs(i), limit)) if s.meas_auto["CURR"] \
                else s.meas_range["CURR"]
            if abs(i) > limit:
                i, status = math.copysign(limit, i), status | 1 << 3
            sigma = (cfg.noise_floor_a + cfg.noise_range * rng + cfg.noise_rel * abs(i)) * scale
            i += float(self.rng.normal(0.0, sigma))
            if not s.meas_auto["CURR"] and abs(i) > rng:
                i, status = OVERFLOW, status | 1 | 1 << 16  # range compliance
        else:
            status |= 1 << 15
            i = level
            v = level / g if g > 0 else math.copysign(math.inf, level or 1.0)
            limit = s.protection["VOLT"]
            if abs(v) > limit:
                v, status = math.copysign(limit, v), status | 1 << 3
                i = g * v
            v += float(self.rng.normal(0.0, 1e-5 * abs(v) + 1e-6) * scale)
        res = v / i if "RES" in s.sense and i not in (0.0, OVERFLOW) else OVERFLOW
        volt = v if ("VOLT" in s.sense or s.function == "VOLT") else OVERFLOW
        curr = i if ("CURR" in s.sense or s.function == "CURR") else OVERFLOW
        return Reading(volt, curr, res, stamp, status)


def _loop_time() -> float:
    try:
        return asyncio.get_running_loop().time()
    except RuntimeError:  # set up before the lab's loop runs: the start of time
        return 0.0
