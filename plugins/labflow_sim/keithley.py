"""A Keithley 2400-series SourceMeter (2400 or 2425) speaking SCPI over TCP on 127.0.0.1.

Reach it with pyvisa and pyvisa-py as ``TCPIP::127.0.0.1::PORT::SOCKET`` with ``\\n``
terminations. The current it reads comes from the lab: the conductance under the probe's tips
at that instant, under the illumination of that instant (``sample(t) -> siemens``).

Timing (the project's hardware timing model, docs/simulator.md): every message costs
``message_s`` (parsing); one holding a query costs ``round_trip_s`` instead (the host's write,
the bus turnaround and the answer back); an answer carrying more than one reading adds
``reading_transfer_s`` per reading. Every reading costs the source delay plus the trigger delay
plus the integration, NPLC / line frequency per A/D conversion (one per measured function,
times the filter count when the filter is on, doubled by autozero's reference conversions),
plus ``reading_overhead_s``.
``docs/simulator.md`` lists the commands, the defaults and the error codes.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow import clock
from labflow_sim.faults import FaultPlan
from labflow_sim.scpi import (
    Command,
    ErrorQueue,
    ScpiError,
    ScpiTree,
    boolean,
    choice,
    none,
    nr3,
    number,
    one,
    parse_commands,
    unquote,
)

log = logging.getLogger("labflow_sim.keithley")
OVERFLOW = 9.91e37  # what a 2400 sends for a reading it cannot give
MAX_READINGS = 2500
FUNCS = {"VOLT": "VOLTage[:DC]", "CURR": "CURRent[:DC]", "RES": "RESistance"}
_ELEMENTS = ("VOLT", "CURR", "RES", "TIME", "STAT")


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


def _fit_range(ranges: tuple[float, ...], value: float) -> float:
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
    """Everything ``*RST`` restores."""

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
    elements: list[str] = field(default_factory=lambda: list(_ELEMENTS))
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


@dataclass
class Reading:
    volt: float
    curr: float
    res: float
    time: float
    status: int


class KeithleySim:
    """The instrument: SCPI in, readings out, on the lab's clock."""

    def __init__(self, config: KeithleyConfig, sample: Callable[[float], float],
                 plan: FaultPlan, log: Any, seed: int) -> None:
        self.config = config
        self.limits = MODELS[config.model]
        self.sample = sample
        self.plan = plan
        self.log = log
        self.rng = np.random.default_rng([seed, 0x2400])
        self.errors = ErrorQueue()
        self.s = Settings()
        self.trace: list[Reading] = []
        self.last: list[Reading] = []
        self.registers = {"SRE": 0, "ESE": 0, "MEAS": 0, "QUES": 0, "OPER": 0}
        self._short = False
        self._t_ref = 0.0
        self._level = 0.0
        self._answer_readings = 0  # readings formatted into the answer being built
        self._server: asyncio.AbstractServer | None = None
        self._lock = asyncio.Lock()
        self._conns: set[asyncio.StreamWriter] = set()
        self.tree = ScpiTree()
        self._build_tree()

    @property
    def resource(self) -> str:
        assert self._server is not None
        port = self._server.sockets[0].getsockname()[1]
        return f"TCPIP::127.0.0.1::{port}::SOCKET"

    @property
    def output_level(self) -> float:
        """What the terminals carry now: the sweep point being read, the level, or 0 (off)."""
        return self._level

    # -- serving --

    async def start(self) -> None:
        self._t_ref = asyncio.get_running_loop().time()
        self._server = await asyncio.start_server(self._client, "127.0.0.1", self.config.port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for writer in list(self._conns):
                writer.close()
            await self._server.wait_closed()
            self._server = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._conns.add(writer)
        try:
            while True:
                try:
                    raw = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError as exc:
                    await reader.readexactly(exc.consumed)
                    self.errors.push(-363)
                    continue
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                # busy(): a client in a thread (pyvisa) is waiting on this request.
                with clock.get().busy():
                    async with self._lock:
                        answer = await self.handle(raw.decode("latin-1").strip())
                    if answer is not None:
                        writer.write(answer.encode("latin-1") + b"\n")
                        await writer.drain()
        finally:
            self._conns.discard(writer)
            writer.close()

    async def handle(self, message: str) -> str | None:
        """Run one message; the joined answers of its queries, or None if it has none."""
        if not message:
            return None
        self.plan.count("keithley")
        self._answer_readings = 0
        await asyncio.sleep(self.config.message_s)
        try:
            commands = parse_commands(message)
        except ScpiError as exc:
            self.errors.push(exc.code)
            return None
        if any(c.query for c in commands):
            await asyncio.sleep(max(0.0, self.config.round_trip_s - self.config.message_s))
            fault = self.plan.take("keithley", "timeout")
            if fault is not None:
                self.plan.record(fault, message=message)
                return None  # lost: the host's read will time out
        answers = []
        for command in commands:
            try:
                answer = await self._run(command)
            except ScpiError as exc:
                self.errors.push(exc.code)
                continue
            except Exception:  # a simulator bug: say so, and keep the connection
                log.exception("keithley simulator failed on %r", command.header)
                self.errors.push(-100)
                continue
            if command.query and answer is not None:
                answers.append(answer)
        if self._answer_readings > 1:  # a buffered sweep's data coming back over the bus
            await asyncio.sleep(self._answer_readings * self.config.reading_transfer_s)
        self._answer_readings = 0
        return ";".join(answers) if answers else None

    async def _run(self, command: Command) -> str | None:
        for regex, query, coro in self._timed:
            if regex.fullmatch(command.header):
                if command.query != query:
                    raise ScpiError(-113, command.header)
                return await coro(command.params)
        return self.tree.find(command)(command.params)

    # -- the reading model --

    def _point_time(self) -> tuple[float, float]:
        """(delays, integration) of one reading, in seconds."""
        s = self.s
        conversions = max(1, sum(f in s.sense for f in ("VOLT", "CURR")))
        if s.filter_on and s.filter_type == "REP":
            conversions *= s.filter_count
        if s.autozero:  # a zero-reference conversion beside each signal conversion
            conversions *= 2
        delay = self.config.auto_delay_s if s.delay_auto else s.delay
        integration = conversions * s.nplc / s.line_freq + self.config.reading_overhead_s
        return delay + s.trig_delay, integration

    def _levels(self, n: int) -> list[float]:
        s = self.s
        src = s.volt if s.function == "VOLT" else s.curr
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

    def _read_one(self, level: float, t: float) -> Reading:
        s, cfg = self.s, self.config
        g = cfg.short_s if self._short else max(0.0, self.sample(t))
        averages = s.filter_count if s.filter_on else 1
        scale = 1.0 / math.sqrt(max(s.nplc, 0.01) * averages)
        status = 1 << 2 if s.terminals == "FRON" else 0
        status |= (1 << 11) * ("VOLT" in s.sense) | (1 << 12) * ("CURR" in s.sense)
        status |= (1 << 13) * ("RES" in s.sense) | (1 << 22) * s.remote_sense
        if s.function == "VOLT":
            status |= 1 << 14
            v, i = level, g * level
            limit = s.protection["CURR"]
            rng = _fit_range(self.limits.i_ranges, min(abs(i), limit)) if s.meas_auto["CURR"] \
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
        return Reading(volt, curr, res, t - self._t_ref, status)

    async def acquire(self) -> list[Reading]:
        """Run the trigger model: ARM:COUN x TRIG:COUN readings, each after its delays."""
        s = self.s
        if not s.output:
            if not s.clear_auto:
                raise ScpiError(803)
            self._set_output(True)
        fault = self.plan.take("keithley", "compliance")
        if fault is not None:
            self.plan.record(fault)
        self._short = fault is not None
        loop = asyncio.get_running_loop()
        readings = []
        delay, integration = self._point_time()
        try:
            for level in self._levels(s.arm_count * s.trig_count):
                self._level = level
                await asyncio.sleep(delay + integration)
                readings.append(self._read_one(level, loop.time() - 0.5 * integration))
        finally:
            self._short = False
            self._level = (s.volt if s.function == "VOLT" else s.curr).level
            if s.clear_auto:
                self._set_output(False)
        if s.trace_control == "NEXT":
            room = s.trace_points - len(self.trace)
            self.trace.extend(readings[:room])
            if len(self.trace) >= s.trace_points:
                s.trace_control = "NEV"
        self.last = readings
        return readings

    def format(self, readings: list[Reading]) -> str:
        self._answer_readings += len(readings)
        out = []
        for r in readings:
            values = (r.volt, r.curr, r.res, r.time, float(r.status))
            out += [nr3(v) for name, v in zip(_ELEMENTS, values, strict=True)
                    if name in self.s.elements]
        return ",".join(out)

    def _set_output(self, on: bool) -> None:
        if on != self.s.output:
            self.s.output = on
            src = self.s.volt if self.s.function == "VOLT" else self.s.curr
            self._level = src.level if on else 0.0
            self.log.record("source", clock.get().now(), output=on, function=self.s.function,
                            level=src.level)

    # -- commands --

    def _build_tree(self) -> None:
        from labflow_sim.scpi import compile_header

        t = self.tree
        lim = self.limits
        t.add("*IDN", query=self._idn)
        t.add("*RST", self._rst)
        t.add("*CLS", lambda p: (none(p), self.errors.clear())[-1])
        t.add("*OPC", lambda p: None, lambda p: "1")
        t.add("*WAI", lambda p: None)
        t.add("*TRG", lambda p: None)
        t.add("*TST", query=lambda p: "0")
        t.add("*ESR", query=lambda p: "0")
        t.add("*STB", query=lambda p: str(4 * (len(self.errors) > 0)))
        for reg in ("SRE", "ESE"):
            self._register(f"*{reg}", reg)
        for reg, path in (("MEAS", ":STATus:MEASurement[:EVENt]"),
                          ("QUES", ":STATus:QUEStionable[:EVENt]"),
                          ("OPER", ":STATus:OPERation[:EVENt]")):
            t.add(path, query=lambda p: "0")
            self._register(path.replace("[:EVENt]", ":ENABle"), reg)
        t.add(":STATus:PRESet", lambda p: none(p))
        t.add(":SYSTem:ERRor[:NEXT]", query=lambda p: (none(p), self.errors.pop())[-1])
        t.add(":SYSTem:ERRor:ALL", query=self._all_errors)
        t.add(":SYSTem:ERRor:COUNt", query=lambda p: str(len(self.errors)))
        t.add(":SYSTem:TIME:RESet", lambda p: self._reset_time())
        t.add(":SYSTem:TIME", query=lambda p: nr3(self._now() - self._t_ref))
        t.add(":SYSTem:LFRequency", self._set_line_freq, lambda p: str(int(self.s.line_freq)))
        t.add(":SYSTem:LFRequency:AUTO", lambda p: None, lambda p: "0")
        self._bool(":SYSTem:AZERo[:STATe]", "autozero", extra={"ONCE": True})
        self._bool(":SYSTem:RSENse", "remote_sense")
        t.add(":SYSTem:BEEPer[:STATe]", lambda p: None, lambda p: "1")
        t.add(":SYSTem:BEEPer[:IMMediate]", lambda p: None)
        t.add(":DISPlay:ENABle", lambda p: None, lambda p: "1")
        self._choice(":ROUTe:TERMinals", "terminals", {"FRONt": "FRON", "REAR": "REAR"})
        # output
        t.add(":OUTPut[1][:STATe]", lambda p: self._set_output(boolean(p)),
              lambda p: str(int(self.s.output)))
        self._choice(":OUTPut[1]:SMODe", "off_mode", {"HIMPedance": "HIMP", "NORMal": "NORM",
                                                      "ZERO": "ZERO", "GUARd": "GUAR"})
        # source
        self._choice("[:SOURce[1]]:FUNCtion[:MODE]", "function",
                     {"VOLTage": "VOLT", "CURRent": "CURR"}, then=self._function_changed)
        for name, vmax, ranges in (("VOLT", lim.v_max, lim.v_ranges),
                                   ("CURR", lim.i_max, lim.i_ranges)):
            self._source_commands(name, vmax, ranges)
        t.add("[:SOURce[1]]:SWEep:POINts", self._set_points,
              lambda p: str(self._src().points))
        self._choice("[:SOURce[1]]:SWEep:SPACing", "spacing",
                     {"LINear": "LIN", "LOGarithmic": "LOG"})
        self._choice("[:SOURce[1]]:SWEep:DIRection", "direction", {"UP": "UP", "DOWn": "DOWN"})
        self._choice("[:SOURce[1]]:SWEep:RANGing", "sweep_ranging",
                     {"BEST": "BEST", "AUTO": "AUTO", "FIXed": "FIX"})
        self._number("[:SOURce[1]]:DELay", "delay", 0.0, 999.9999, 0.0,
                     then=lambda: setattr(self.s, "delay_auto", False))
        self._bool("[:SOURce[1]]:DELay:AUTO", "delay_auto")
        t.add("[:SOURce[1]]:CLEar[:IMMediate]", lambda p: self._set_output(False))
        self._bool("[:SOURce[1]]:CLEar:AUTO", "clear_auto")
        # sense
        t.add("[:SENSe[1]]:FUNCtion:CONCurrent", self._set_concurrent,
              lambda p: str(int(self.s.concurrent)))
        t.add("[:SENSe[1]]:FUNCtion[:ON]", self._sense_on, self._sense_query)
        t.add("[:SENSe[1]]:FUNCtion:OFF", self._sense_off)
        t.add("[:SENSe[1]]:FUNCtion:ALL", lambda p: self._sense_all(True))
        t.add("[:SENSe[1]]:FUNCtion:OFF:ALL", lambda p: self._sense_all(False))
        for name, top in (("CURR", lim.i_max), ("VOLT", lim.v_max)):
            node = FUNCS[name]
            ranges = lim.i_ranges if name == "CURR" else lim.v_ranges
            self._dict_number(f"[:SENSe[1]]:{node}:PROTection[:LEVel]", "protection", name,
                              ranges[0] / 1000, top, 1.05e-4 if name == "CURR" else 21.0)
            t.add(f"[:SENSe[1]]:{node}:RANGe[:UPPer]", self._meas_range(name, ranges),
                  lambda p, n=name: nr3(self.s.meas_range[n]))
            t.add(f"[:SENSe[1]]:{node}:RANGe:AUTO",
                  lambda p, n=name: self.s.meas_auto.__setitem__(n, boolean(p)),
                  lambda p, n=name: str(int(self.s.meas_auto[n])))
        for node in FUNCS.values():
            self._number(f"[:SENSe[1]]:{node}:NPLCycles", "nplc", 0.01, 10.0, 1.0)
        self._choice("[:SENSe[1]]:RESistance:MODE", "res_mode", {"MANual": "MAN", "AUTO": "AUTO"})
        self._bool("[:SENSe[1]]:AVERage[:STATe]", "filter_on")
        self._number("[:SENSe[1]]:AVERage:COUNt", "filter_count", 1, 100, 10, fmt="int")
        self._choice("[:SENSe[1]]:AVERage:TCONtrol", "filter_type",
                     {"REPeat": "REP", "MOVing": "MOV"})
        # format, trigger, buffer
        t.add(":FORMat[:DATA]", lambda p: choice(p, {"ASCii": "ASC"}) and None,
              lambda p: "ASC")
        t.add(":FORMat:ELEMents[:SENSe[1]]", self._set_elements,
              lambda p: ",".join(e for e in _ELEMENTS if e in self.s.elements))
        self._number(":TRIGger[:SEQuence[1]]:COUNt", "trig_count", 1, MAX_READINGS, 1,
                     fmt="int", then=self._check_counts)
        self._number(":ARM[:SEQuence[1]][:LAYer[1]]:COUNt", "arm_count", 1, MAX_READINGS, 1,
                     fmt="int", then=self._check_counts)
        self._number(":TRIGger[:SEQuence[1]]:DELay", "trig_delay", 0.0, 999.9999, 0.0)
        self._choice(":TRIGger[:SEQuence[1]]:SOURce", "trig_source",
                     {"IMMediate": "IMM", "TLINk": "TLIN"})
        self._choice(":ARM[:SEQuence[1]][:LAYer[1]]:SOURce", "arm_source",
                     {"IMMediate": "IMM", "TLINk": "TLIN", "TIMer": "TIM", "MANual": "MAN",
                      "BUS": "BUS", "NSTest": "NST", "PSTest": "PST", "BSTest": "BST"})
        t.add(":TRIGger[:SEQuence[1]]:CLEar", lambda p: None)
        t.add(":ABORt", lambda p: None)
        t.add(":TRACe:CLEar", lambda p: self.trace.clear())
        self._number(":TRACe:POINts", "trace_points", 1, MAX_READINGS, 100, fmt="int")
        t.add(":TRACe:POINts:ACTual", query=lambda p: str(len(self.trace)))
        self._choice(":TRACe:FEED", "trace_feed",
                     {"SENSe[1]": "SENS", "CALCulate1": "CALC1", "CALCulate2": "CALC2"})
        self._choice(":TRACe:FEED:CONTrol", "trace_control", {"NEVer": "NEV", "NEXT": "NEXT"})
        t.add(":TRACe:DATA", query=lambda p: self.format(self.trace))
        t.add(":FETCh", query=lambda p: self.format(self.last))
        t.add(":CONFigure[:SCALar]:" + "VOLTage[:DC]", lambda p: self._configure("VOLT"))
        t.add(":CONFigure[:SCALar]:" + "CURRent[:DC]", lambda p: self._configure("CURR"))
        t.add(":CONFigure[:SCALar]:" + "RESistance", lambda p: self._configure("RES"))
        # Commands that take modelled time run as coroutines: (header, is a query, coroutine).
        self._timed = [
            (compile_header(":READ"), True, self._read_q),
            (compile_header(":INITiate[:IMMediate]"), False, self._init_q),
            (compile_header(":MEASure[:SCALar]"), True, self._measure_q(None)),
        ] + [(compile_header(f":MEASure[:SCALar]:{node}"), True, self._measure_q(name))
             for name, node in FUNCS.items()]

    # -- helpers that register settings --

    def _number(self, pattern: str, attr: str, lo: float, hi: float, default: float,
                fmt: str = "nr3", then: Callable[[], None] | None = None) -> None:
        def set_(p: list[str]) -> None:
            value = number(p, lo, hi, default)
            setattr(self.s, attr, int(round(value)) if fmt == "int" else value)
            if then:
                then()

        def query(p: list[str]) -> str:
            value = number(p, lo, hi, default) if p else getattr(self.s, attr)
            return str(int(value)) if fmt == "int" else nr3(value)

        self.tree.add(pattern, set_, query)

    def _dict_number(self, pattern: str, attr: str, key: str, lo: float, hi: float,
                     default: float) -> None:
        self.tree.add(pattern, lambda p: getattr(self.s, attr).__setitem__(
            key, number(p, lo, hi, default)),
            lambda p: nr3(number(p, lo, hi, default) if p else getattr(self.s, attr)[key]))

    def _bool(self, pattern: str, attr: str, extra: dict | None = None) -> None:
        def set_(p: list[str]) -> None:
            if extra and one(p).upper() in extra:
                return
            setattr(self.s, attr, boolean(p))

        self.tree.add(pattern, set_, lambda p: str(int(getattr(self.s, attr))))

    def _choice(self, pattern: str, attr: str, options: dict, fmt: str = "str",
                then: Callable[[], None] | None = None) -> None:
        def set_(p: list[str]) -> None:
            setattr(self.s, attr, choice(p, options))
            if then:
                then()

        def query(p: list[str]) -> str:
            value = getattr(self.s, attr)
            return str(int(value)) if fmt == "int" else str(value)

        self.tree.add(pattern, set_, query)

    def _register(self, pattern: str, key: str) -> None:
        self.tree.add(pattern, lambda p: self.registers.__setitem__(
            key, int(number(p, 0, 65535, 0))), lambda p: str(self.registers[key]))

    # -- source --

    def _src(self) -> Source:
        return self.s.volt if self.s.function == "VOLT" else self.s.curr

    def _source_commands(self, name: str, top: float, ranges: tuple[float, ...]) -> None:
        t = self.tree
        node = "VOLTage" if name == "VOLT" else "CURRent"
        base = f"[:SOURce[1]]:{node}"

        def src() -> Source:
            return self.s.volt if name == "VOLT" else self.s.curr

        def set_level(p: list[str]) -> None:
            hi = src().range if not src().auto_range else top
            value = number(p, -hi, hi, 0.0)
            src().level = value
            if src().auto_range:
                src().range = _fit_range(ranges, value)
            if self.s.function == name and self.s.output:
                self._level = value
            if self.s.function == name:
                self.log.record("source", clock.get().now(), output=self.s.output,
                                function=name, level=value)

        t.add(f"{base}[:LEVel][:IMMediate][:AMPLitude]", set_level,
              lambda p: nr3(number(p, -top, top, 0.0) if p else src().level))

        def set_range(p: list[str]) -> None:
            src().range = _fit_range(ranges, number(p, -top, top, ranges[-1]))
            src().auto_range = False

        t.add(f"{base}:RANGe", set_range, lambda p: nr3(src().range))
        t.add(f"{base}:RANGe:AUTO", lambda p: setattr(src(), "auto_range", boolean(p)),
              lambda p: str(int(src().auto_range)))
        t.add(f"{base}:MODE", lambda p: setattr(src(), "mode", choice(
            p, {"FIXed": "FIX", "SWEep": "SWE", "LIST": "LIST"})), lambda p: src().mode)

        def set_end(attr: str) -> Callable[[list[str]], None]:
            return lambda p: setattr(src(), attr, number(p, -top, top, 0.0))

        t.add(f"{base}:STARt", set_end("start"), lambda p: nr3(src().start))
        t.add(f"{base}:STOP", set_end("stop"), lambda p: nr3(src().stop))

        def step() -> float:
            return (src().stop - src().start) / (src().points - 1)

        def set_step(p: list[str]) -> None:
            size = abs(number(p, -2 * top, 2 * top, 0.0))
            if size == 0:
                raise ScpiError(-222, "step 0")
            points = int(math.floor(abs(src().stop - src().start) / size + 1e-9)) + 1
            if not 2 <= points <= MAX_READINGS:
                raise ScpiError(-222, f"{points} points")
            src().points = points

        t.add(f"{base}:STEP", set_step, lambda p: nr3(step()))

        def set_list(p: list[str]) -> None:
            if not p:
                raise ScpiError(-109)
            values = [number([v], -top, top, 0.0) for v in p]
            if len(values) > 100:
                raise ScpiError(-222, "a list holds at most 100 points")
            src().values = values

        t.add(f"[:SOURce[1]]:LIST:{node}", set_list,
              lambda p: ",".join(nr3(v) for v in src().values))

    def _set_points(self, p: list[str]) -> None:
        points = int(number(p, 2, MAX_READINGS, MAX_READINGS))
        self.s.volt.points = self.s.curr.points = points

    def _function_changed(self) -> None:
        self._level = self._src().level if self.s.output else 0.0

    # -- sense --

    def _functions(self, p: list[str]) -> list[str]:
        """Quoted function names ('CURR', "VOLTage:DC", ...) as VOLT, CURR, RES."""
        if not p:
            raise ScpiError(-109)
        names = []
        for item in p:
            text = unquote(item).upper().removesuffix(":DC")
            names.append(choice([text], {"VOLTage": "VOLT", "CURRent": "CURR",
                                         "RESistance": "RES"}))
        return names

    def _sense_on(self, p: list[str]) -> None:
        names = self._functions(p)
        if not self.s.concurrent:
            self.s.sense = names[-1:]
        else:
            self.s.sense = list(dict.fromkeys(self.s.sense + names))

    def _sense_off(self, p: list[str]) -> None:
        for name in self._functions(p):
            if name in self.s.sense:
                self.s.sense.remove(name)

    def _sense_all(self, on: bool) -> None:
        self.s.sense = list(FUNCS) if on else []
        self.s.concurrent = self.s.concurrent or on

    def _sense_query(self, p: list[str]) -> str:
        none(p)
        names = {"VOLT": '"VOLT:DC"', "CURR": '"CURR:DC"', "RES": '"RES"'}
        return ",".join(names[n] for n in FUNCS if n in self.s.sense)

    def _set_concurrent(self, p: list[str]) -> None:
        self.s.concurrent = boolean(p)
        if not self.s.concurrent and len(self.s.sense) > 1:
            self.s.sense = self.s.sense[:1]

    def _meas_range(self, name: str, ranges: tuple[float, ...]) -> Callable[[list[str]], None]:
        def set_(p: list[str]) -> None:
            value = number(p, -ranges[-1], ranges[-1], ranges[-1])
            self.s.meas_range[name] = _fit_range(ranges, value)
            self.s.meas_auto[name] = False

        return set_

    def _set_elements(self, p: list[str]) -> None:
        if not p:
            raise ScpiError(-109)
        names = [choice([e], {"VOLTage": "VOLT", "CURRent": "CURR", "RESistance": "RES",
                              "TIME": "TIME", "STATus": "STAT"}) for e in p]
        self.s.elements = names

    def _check_counts(self) -> None:
        if self.s.trig_count * self.s.arm_count > MAX_READINGS:
            self.s.trig_count = min(self.s.trig_count, MAX_READINGS // self.s.arm_count)
            raise ScpiError(-221, "arm count x trigger count > 2500")

    def _configure(self, name: str) -> None:
        s = self.s
        s.sense = [name]
        s.concurrent = False
        s.trig_count = s.arm_count = 1
        s.trig_delay = 0.0
        self._set_output(True)

    # -- system --

    def _idn(self, p: list[str]) -> str:
        none(p)
        return (f"KEITHLEY INSTRUMENTS INC.,MODEL {self.config.model},0000001,"
                "C32   Oct  4 2010 14:20:11/A02  /K/J labflow-sim")

    def _rst(self, p: list[str]) -> None:
        none(p)
        self._set_output(False)
        self.s = Settings()
        self._level = 0.0
        self.trace.clear()

    def _all_errors(self, p: list[str]) -> str:
        none(p)
        out = []
        while len(self.errors):
            out.append(self.errors.pop())
        return ",".join(out) if out else self.errors.pop()

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _reset_time(self) -> None:
        self._t_ref = self._now()

    def _set_line_freq(self, p: list[str]) -> None:
        value = number(p, 50, 60, 60)
        if value not in (50, 60):
            raise ScpiError(-222, str(value))
        self.s.line_freq = value

    # -- commands that take time --

    async def _read_q(self, p: list[str]) -> str:
        none(p)
        return self.format(await self.acquire())

    async def _init_q(self, p: list[str]) -> None:
        none(p)
        await self.acquire()

    def _measure_q(self, name: str | None) -> Callable[[list[str]], Any]:
        async def measure(p: list[str]) -> str:
            none(p)
            self._configure(name or (self.s.sense[0] if self.s.sense else "CURR"))
            return self.format(await self.acquire())

        return measure
