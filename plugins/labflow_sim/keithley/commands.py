"""The SourceMeter's SCPI command tree: commands to instrument state, and the trigger model.

Settings commands write :class:`~labflow_sim.keithley.physics.Settings`; ``:READ?``,
``:INITiate`` and ``:MEASure?`` run the trigger model (output checks, the compliance fault,
the trace buffer) over :class:`~labflow_sim.keithley.physics.ReadingModel`'s readings, and
their answers come back formatted by ``:FORMat:ELEMents``.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

from labflow import clock
from labflow_sim.faults import FaultPlan
from labflow_sim.keithley.physics import (
    ELEMENTS,
    Reading,
    ReadingModel,
    Settings,
    Source,
    fit_range,
)
from labflow_sim.scpi import (
    Command,
    ErrorQueue,
    ScpiError,
    ScpiTree,
    boolean,
    choice,
    compile_header,
    none,
    nr3,
    number,
    one,
    unquote,
)

log = logging.getLogger(__name__)
MAX_READINGS = 2500
FUNCS = {"VOLT": "VOLTage[:DC]", "CURR": "CURRent[:DC]", "RES": "RESistance"}


class Instrument:
    """The instrument's state behind its SCPI tree: settings, buffers, registers, errors."""

    def __init__(self, physics: ReadingModel, plan: FaultPlan, log: Any) -> None:
        self.physics = physics
        self.config = physics.config
        self.limits = physics.limits
        self.plan = plan
        self.log = log
        self.errors = ErrorQueue()
        self.s = Settings()
        self.trace: list[Reading] = []
        self.last: list[Reading] = []
        self.registers = {"SRE": 0, "ESE": 0, "MEAS": 0, "QUES": 0, "OPER": 0}
        self._t_ref = 0.0
        self._terminals = 0.0
        self._answer_readings = 0  # readings formatted into the answer being built
        self.tree = ScpiTree()
        self._build_tree()

    @property
    def output_level(self) -> float:
        """What the terminals carry now: the sweep point being read, the level, or 0 (off)."""
        return self._terminals

    @property
    def _level(self) -> float:
        return self._terminals

    @_level.setter
    def _level(self, level: float) -> None:
        self._terminals = level
        self.physics.bias(level)  # a film that is not ohmic follows its bias

    async def execute(self, commands: Sequence[Command]) -> tuple[list[str], int]:
        """Run one message's commands: the answers of its queries, and how many readings
        those answers carry. A failing command queues its error and the rest still run."""
        self._answer_readings = 0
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
        return answers, self._answer_readings

    async def _run(self, command: Command) -> str | None:
        for regex, query, coro in self._timed:
            if regex.fullmatch(command.header):
                if command.query != query:
                    raise ScpiError(-113, command.header)
                return await coro(command.params)
        return self.tree.find(command)(command.params)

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
        try:
            readings = await self.physics.sweep(s, self._t_ref, short=fault is not None,
                                                at_level=self._at_level)
        finally:
            self._level = s.source().level
            if s.clear_auto:
                self._set_output(False)
        if s.trace_control == "NEXT":
            room = s.trace_points - len(self.trace)
            self.trace.extend(readings[:room])
            if len(self.trace) >= s.trace_points:
                s.trace_control = "NEV"
        self.last = readings
        return readings

    def _at_level(self, level: float) -> None:
        self._level = level

    def format(self, readings: list[Reading]) -> str:
        self._answer_readings += len(readings)
        out = []
        for r in readings:
            values = (r.volt, r.curr, r.res, r.time, float(r.status))
            out += [nr3(v) for name, v in zip(ELEMENTS, values, strict=True)
                    if name in self.s.elements]
        return ",".join(out)

    def _set_output(self, on: bool) -> None:
        if on != self.s.output:
            self.s.output = on
            src = self.s.source()
            self._level = src.level if on else 0.0
            self.log.record("source", clock.get().now(), output=on, function=self.s.function,
                            level=src.level)

    # -- commands --

    def _build_tree(self) -> None:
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
        t.add(":SYSTem:TIME:RESet", lambda p: self.reset_time())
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
              lambda p: str(self.s.source().points))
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
              lambda p: ",".join(e for e in ELEMENTS if e in self.s.elements))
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
                src().range = fit_range(ranges, value)
            if self.s.function == name and self.s.output:
                self._level = value
            if self.s.function == name:
                self.log.record("source", clock.get().now(), output=self.s.output,
                                function=name, level=value)

        t.add(f"{base}[:LEVel][:IMMediate][:AMPLitude]", set_level,
              lambda p: nr3(number(p, -top, top, 0.0) if p else src().level))

        def set_range(p: list[str]) -> None:
            src().range = fit_range(ranges, number(p, -top, top, ranges[-1]))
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
        self._level = self.s.source().level if self.s.output else 0.0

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
            self.s.meas_range[name] = fit_range(ranges, value)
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

    def reset_time(self) -> None:
        """Zero the readings' time stamps (:SYSTem:TIME:RESet; the server at start)."""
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
