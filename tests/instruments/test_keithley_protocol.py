"""The Keithley driver's SCPI, line by line, against a scripted socket peer (no simulator)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from labflow_keithley import scpi
from labflow_keithley.driver import Keithley2400
from labflow_keithley.scpi import InstrumentError

G = 2e-7  # the scripted peer is a plain resistor of this conductance
CONFIG = [
    ":SOUR:FUNC VOLT",
    ":SOUR:VOLT:MODE FIX",
    ":SOUR:VOLT:RANG:AUTO ON",
    ':SENS:FUNC "CURR"',
    ":SENS:CURR:PROT 0.0001",
    ":SENS:CURR:RANG:AUTO ON",
    ":SENS:CURR:NPLC 1",
    ":SOUR:DEL 0.25",
    ":FORM:ELEM VOLT,CURR,STAT",
    ":TRIG:COUN 1",
    ":SYST:LFR?",
]
OPEN = ["*IDN?", "*RST", "*CLS", *CONFIG, ":SYST:ERR?"]


class Resistor:
    """Just enough of a 2400 to answer: a level, a staircase, an output switch, a resistor."""

    def __init__(self, g: float = G, overflow_at: float | None = None, limit: float = 1.0) -> None:
        self.g, self.overflow_at, self.limit = g, overflow_at, limit
        self.level = 0.0
        self.sweep: dict[str, float] = {}
        self.mode = "FIX"
        self.output = False
        self.errors: list[str] = []

    def reading(self, v: float) -> str:
        """V, I and the status word (bit 3: in compliance), as the instrument formats them."""
        i, status = self.g * v, 0
        if abs(i) > self.limit:
            i, status = math.copysign(self.limit, i), 8
        if self.overflow_at is not None and abs(v) >= self.overflow_at:
            i = scpi.OVERFLOW
        return f"{v:+.6E},{i:+.6E},{status:+.6E}"

    def __call__(self, line: str) -> str | None:
        head, _, arg = line.partition(" ")
        if head == "*IDN?":
            return "KEITHLEY INSTRUMENTS INC.,MODEL 2400,0000001,C30 (scripted)"
        if head == ":SYST:LFR?":
            return "60"
        if head == ":SYST:ERR?":
            return self.errors.pop(0) if self.errors else '0,"No error"'
        if head == ":SOUR:VOLT":
            self.level = float(arg)
        elif head == ":SOUR:VOLT:MODE":
            self.mode = arg
        elif head in (":SOUR:VOLT:STAR", ":SOUR:VOLT:STOP", ":SOUR:SWE:POIN"):
            self.sweep[head] = float(arg)
        elif head == ":OUTP":
            self.output = arg == "ON"
        elif head == ":OUTP?":
            return "1" if self.output else "0"
        elif head == ":READ?":
            if self.mode == "SWE":
                n = int(self.sweep[":SOUR:SWE:POIN"])
                vs = np.linspace(self.sweep[":SOUR:VOLT:STAR"], self.sweep[":SOUR:VOLT:STOP"], n)
            else:
                vs = [self.level]
            return ",".join(self.reading(v) for v in vs)
        return None


def run(coro):
    return asyncio.run(coro)


def test_buffered_sweep_is_one_read(scripted_socket):
    peer = scripted_socket(Resistor())

    async def go():
        async with Keithley2400(peer.resource, mode="buffered") as k:
            r = await k.iv(np.linspace(-40, 40, 40))
        return r

    r = run(go())
    sweep = [
        ":SOUR:VOLT -40",
        ":SOUR:VOLT:STAR -40",
        ":SOUR:VOLT:STOP 40",
        ":SOUR:SWE:POIN 40",
        ":SOUR:VOLT:MODE SWE",
        ":TRIG:COUN 40",
        ":OUTP ON",
        ":READ?",
        ":SOUR:VOLT:MODE FIX",  # the output is back at the bias level, -40 V: no jump
        ":TRIG:COUN 1",
    ]
    ramp = [f":SOUR:VOLT {v:g}" for v in (-35, -30, -25, -20, -15, -10, -5, 0)]
    assert peer.lines == OPEN + sweep + ramp + [":OUTP OFF", ":OUTP?"]
    assert peer.lines.count(":READ?") == 1
    assert len(r.current) == 40
    np.testing.assert_allclose(r.current, G * np.linspace(-40, 40, 40), rtol=1e-5)
    assert r.flags == []


def test_point_by_point_sets_then_reads_each_level(scripted_socket):
    peer = scripted_socket(Resistor())
    levels = [-2.0, 0.5, 3.0]

    async def go():
        async with Keithley2400(peer.resource, mode="point", reset=False) as k:
            return await k.iv(levels)

    r = run(go())
    assert peer.lines[0] == "*IDN?"
    body = peer.lines[1:]  # no *RST/*CLS with reset=False
    assert body[: len(CONFIG) + 1] == [*CONFIG, ":SYST:ERR?"]
    sweep = body[len(CONFIG) + 1 :]
    assert sweep[:7] == [
        ":SOUR:VOLT -2",
        ":OUTP ON",
        ":READ?",
        ":SOUR:VOLT 0.5",
        ":READ?",
        ":SOUR:VOLT 3",
        ":READ?",
    ]
    assert sweep[7:] == [":SOUR:VOLT 0", ":OUTP OFF", ":OUTP?"]  # 3 V is one ramp step
    np.testing.assert_allclose(r.voltage, levels)
    np.testing.assert_allclose(r.current, G * np.array(levels), rtol=1e-5)


def test_shutdown_ramps_down_in_bounded_steps_then_turns_off(scripted_socket):
    peer = scripted_socket(Resistor())

    async def go():
        async with Keithley2400(peer.resource, mode="point", ramp_step_V=4.0) as k:
            await k.iv([-17.0])
            mark = len(peer.lines)
            await k.make_safe()
            return peer.lines[mark:], k.output_on

    tail, on = run(go())
    levels = [float(line.split()[1]) for line in tail if line.startswith(":SOUR:VOLT ")]
    assert levels[-1] == 0.0
    steps = np.abs(np.diff([-17.0, *levels]))
    assert steps.max() <= 4.0 + 1e-9 and len(levels) == 5
    assert tail[-2:] == [":OUTP OFF", ":OUTP?"]
    assert not on


def test_make_safe_runs_when_a_sweep_is_cancelled(scripted_socket):
    peer = scripted_socket(Resistor())

    async def go():
        async with Keithley2400(peer.resource, mode="point") as k:
            task = asyncio.create_task(k.iv(np.linspace(-40, 40, 400)))
            while peer.lines.count(":READ?") < 3:
                await asyncio.sleep(0.005)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        return peer.lines

    lines = run(go())
    assert lines.count(":READ?") < 400
    assert lines[-3:] == [":SOUR:VOLT 0", ":OUTP OFF", ":OUTP?"]


def test_overflow_becomes_nan_with_a_flag(scripted_socket):
    peer = scripted_socket(Resistor(overflow_at=35.0))

    async def go():
        async with Keithley2400(peer.resource) as k:
            return await k.iv(np.linspace(-40, 40, 9))

    r = run(go())
    assert r.overflow.tolist() == [True, False, False, False, False, False, False, False, True]
    assert np.isnan(r.current[[0, -1]]).all() and np.isfinite(r.current[1:-1]).all()
    assert "overflow" in r.flags


def test_compliance_is_flagged(scripted_socket):
    peer = scripted_socket(Resistor(g=1e-3, limit=1e-3))  # 10 V would need 10 mA

    async def go():
        async with Keithley2400(peer.resource, compliance_A=1e-3) as k:
            return await k.iv([-10.0, -0.5, 0.5, 10.0], mode="point")

    r = run(go())
    assert ":SENS:CURR:PROT 0.001" in peer.lines
    assert r.compliance.tolist() == [True, False, False, True]
    assert r.flags == ["compliance"]
    np.testing.assert_allclose(r.current, [-1e-3, -5e-4, 5e-4, 1e-3])


def test_configuration_errors_are_reported(scripted_socket):
    model = Resistor()
    model.errors = ['-222,"Data out of range"']
    peer = scripted_socket(model)

    async def go():
        k = Keithley2400(peer.resource)
        try:
            await k.open()
        finally:
            await k.close()

    with pytest.raises(InstrumentError, match="-222 Data out of range"):
        run(go())


def test_a_one_off_timeout_is_retried(scripted_socket):
    peer = scripted_socket(Resistor())
    peer.drop_next.add(":READ?")

    async def go():
        async with Keithley2400(peer.resource, timeout_s=0.3, mode="point") as k:
            r = await k.iv([1.0, 2.0])
            return r, k.retried

    r, retried = run(go())
    assert retried == 1
    assert peer.lines.count(":READ?") == 3
    np.testing.assert_allclose(r.current, [G, 2 * G], rtol=1e-5)


@pytest.mark.parametrize("retries, said", [(1, "2 tries"), (0, "1 try")])
def test_a_dead_instrument_gives_up_with_a_clear_error(scripted_socket, retries, said):
    model = Resistor()
    peer = scripted_socket(lambda line: None if line == ":READ?" else model(line))

    async def go():
        async with Keithley2400(peer.resource, timeout_s=0.2, retries=retries, mode="point") as k:
            await k.iv([1.0])

    with pytest.raises(InstrumentError, match=rf":READ\?: no answer within .* \({said}\)"):
        run(go())


def test_buffered_needs_an_even_staircase(scripted_socket):
    peer = scripted_socket(Resistor())

    async def go():
        async with Keithley2400(peer.resource) as k:
            await k.iv([0.0, 1.0, 3.0])

    with pytest.raises(ValueError, match="evenly spaced"):
        run(go())


def test_ramp_levels_and_parsing():
    assert scpi.ramp_levels(0.0, 5.0) == [0.0]
    assert scpi.ramp_levels(-12.0, 5.0) == pytest.approx([-8.0, -4.0, 0.0])
    assert scpi.linear_steps([-40, 0, 40]) == (-40.0, 40.0, 3)
    assert scpi.linear_steps([1.0, 1.0]) is None
    with pytest.raises(InstrumentError, match="not a reading"):
        scpi.parse_readings("hello")
    assert scpi.parse_error('-113,"Undefined header"') == (-113, "Undefined header")


def test_an_unreachable_resource_is_one_line():
    from labflow.errors import UsageError

    async def go():
        k = Keithley2400("TCPIP::127.0.0.1::1::SOCKET", timeout_s=0.5)
        try:
            await k.open()
        finally:
            await k.close()

    with pytest.raises(UsageError, match="cannot open"):
        run(go())
