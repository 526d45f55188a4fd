"""Films that are not ohmic (the simulator's ``iv`` section) and the Keithley driver's list
sweep, through pyvisa on the simulated instrument's socket."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from labflow_keithley.driver import Keithley2400


async def _meter(lab) -> Keithley2400:
    meter = Keithley2400(lab.addresses["keithley"])
    await meter.open()
    return meter


def _film_of_kind(lab, kind: tuple[bool, bool]) -> int:
    """The first film of that (nonlinear, hysteretic) kind, by the simulator's truth."""
    return next(k for k in range(len(lab.slide.films)) if lab.iv.kind(k) == kind)


def test_a_list_sweep_reads_its_voltages_in_order_in_one_read_and_restores_fixed_mode(
        run_lab, place):
    voltages = [-40.0, 40.0, -1.025641, 19.5, -20.5, 9.23]

    async def body(lab):
        place(lab)
        meter = await _meter(lab)
        try:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            r = await meter.list_sweep(voltages)
            elapsed = loop.time() - t0
            settings = [await asyncio.to_thread(meter._inst.query, q) for q in
                        (":SOUR:VOLT:MODE?", ":TRIG:COUN?", ":SOUR:VOLT?")]
            after = await meter.iv(np.linspace(-40, 40, 5))  # a staircase still works
            g = lab.conductance(loop.time())
        finally:
            await meter.close()
        return r, elapsed, settings, after, g, lab.config.keithley

    r, elapsed, settings, after, g, config = run_lab(body)
    np.testing.assert_allclose(r.voltage, voltages, rtol=1e-9)
    np.testing.assert_allclose(r.current, g * np.array(voltages), rtol=2e-3)
    per_point = 0.25 + 2 / 60 + config.reading_overhead_s + config.reading_transfer_s
    # five settings messages, one query's round trip, six readings and their transfer, then
    # the two messages back to fixed mode (sent after the answer, not waited on)
    assert elapsed == pytest.approx(5 * config.message_s + config.round_trip_s
                                    + len(voltages) * per_point, abs=0.005)
    assert settings[0].strip() == "FIX" and int(settings[1]) == 1
    assert float(settings[2]) == pytest.approx(-40.0)  # it waits where the list began
    assert len(after.current) == 5


def test_a_list_sweep_refuses_what_the_instrument_cannot_hold():
    meter = Keithley2400("TCPIP::127.0.0.1::1::SOCKET")
    for bad in ([], [0.0] * 101, [1.0, float("nan")]):
        with pytest.raises(ValueError, match="1-100 finite voltages"):
            asyncio.run(meter.list_sweep(bad))


def test_every_film_is_ohmic_unless_the_config_asks(run_lab):
    async def body(lab):
        return lab.iv, lab.keithley.instrument.physics.iv

    assert run_lab(body) == (None, None)


def test_a_nonlinear_film_reads_g_v0_sinh_v_over_v0(run_lab, place):
    v = np.linspace(-40, 40, 21)

    async def body(lab):
        film = lab.slide.films[_film_of_kind(lab, (True, False))]
        place(lab, film.center)
        meter = await _meter(lab)
        try:
            r = await meter.iv(v)
            g = lab.conductance(asyncio.get_running_loop().time())
        finally:
            await meter.close()
        return r, g, lab.config.iv.nonlinear_V

    r, g, v0 = run_lab(body, iv={"nonlinear_share": 0.5, "nonlinear_V": 25.0})
    assert v0 == 25.0
    noise = 6e-11  # five sigma of a dark film's reading noise on its range
    np.testing.assert_allclose(r.current, g * v0 * np.sinh(v / v0), rtol=2e-3, atol=noise)
    assert r.current[-1] > 1.3 * g * 40  # far off the ohmic line at the ends (1.49 G V)


def test_a_hysteretic_film_loops_between_up_and_down_and_relaxes_when_held(run_lab, place):
    v = np.linspace(-40, 40, 40)

    async def body(lab):
        film = lab.slide.films[_film_of_kind(lab, (False, True))]
        place(lab, film.center)
        meter = await _meter(lab)
        try:
            up = await meter.iv(v)
            down = await meter.iv(v[::-1])
            await asyncio.sleep(20 * lab.config.iv.hysteresis_tau_s)  # held at the list's start
            held = await meter.measure_current(40.0)
            g = lab.conductance(asyncio.get_running_loop().time())
        finally:
            await meter.close()
        return up, down, held, g

    up, down, held, g = run_lab(body, iv={"hysteretic_share": 0.5, "hysteresis": 0.2,
                                          "hysteresis_tau_s": 1.0})
    middle = slice(10, 30)  # past the start's transient, the lag is steady
    loop = up.current[middle] - down.current[::-1][middle]
    # Climbing reads more than descending, everywhere: by 2 h G x the steady lag, about 6 %
    # of G x 40 V here, where the reading noise is about 1 %.
    assert np.all(loop > 0) and loop.mean() > 0.04 * g * 40
    # a steady climb only offsets the line: its slope is still G
    slope = np.polyfit(up.voltage[middle], up.current[middle], 1)[0]
    assert slope == pytest.approx(g, rel=0.01)
    assert held == pytest.approx(g * 40, abs=6e-11)  # held long, the ohmic G V (5 sigma)
