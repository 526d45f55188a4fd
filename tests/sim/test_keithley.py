"""The simulated Keithley 2400 through pyvisa with pyvisa-py: SCPI, timing, physics.

pyvisa blocks, so every session runs on a thread while the simulator runs on the loop.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

SWEEP = (":SOUR:FUNC VOLT;:SENS:FUNC 'CURR';:SENS:CURR:PROT 1e-3;:SOUR:VOLT:MODE SWE;"
         ":SOUR:VOLT:STAR -40;STOP 40;:SOUR:SWE:POIN 40;:TRIG:COUN 40;:FORM:ELEM VOLT,CURR")


def _errors(k) -> list[int]:
    codes = []
    while (code := int(k.query(":SYST:ERR?").split(",")[0])) != 0:
        codes.append(code)
    return codes


def test_the_error_queue_holds_real_codes_in_order(run_lab, visa):
    def session(resource):
        k = visa(resource, timeout_ms=400)
        out = {"empty": k.query(":SYST:ERR?")}
        for bad in (":FOO:BAR 1", ":SOUR:VOLT 300", ":SOUR:FUNC BANANA", ":SENS:CURR:NPLC",
                    ":SENS:CURR:NPLC abc", ":OUTP OFF"):
            k.write(bad)
        k.write(":READ?")
        try:
            out["read"] = k.read()
        except Exception as exc:  # a 2400 gives no reading with the output off
            out["read"] = type(exc).__name__
        out["codes"] = _errors(k)
        for _ in range(12):
            k.write(":NOPE")
        out["overflow"] = _errors(k)
        k.write(":NOPE;*CLS")
        out["cleared"] = k.query(":SYST:ERR:ALL?")
        k.close()
        return out

    out = run_lab(lambda lab: asyncio.to_thread(session, lab.addresses["keithley"]))
    assert out["empty"] == '0,"No error"'
    assert out["read"] == "VisaIOError"
    assert out["codes"] == [-113, -222, -224, -109, -104, 803]
    assert out["overflow"] == [-113] * 9 + [-350]
    assert out["cleared"] == '0,"No error"'


def test_mnemonics_short_long_any_case_and_chained(run_lab, visa):
    def session(resource):
        k = visa(resource)
        k.write(":sense:current:protection 2e-3;nplc 2")  # relative to :SENS:CURR
        k.write("SOURCE:VOLTAGE:LEVEL:IMMEDIATE:AMPLITUDE 3.5;:SOUR:VOLT:STAR -1;STOP 1;STEP 0.5")
        out = {
            "chain": k.query(":SENS:CURR:PROT?;:SENS:CURR:NPLC?;:sens:curr:nplcycles?"),
            "level": k.query(":SOUR:VOLT?"),
            "points": k.query(":SOUR:SWE:POIN?"),
            "defaults": k.query(":SOUR:FUNC?;:FORM:ELEM?;:OUTP?;:TRIG:COUN?;:SENS:FUNC?"),
            "idn": k.query("*IDN?"),
        }
        k.write(":SOURC:VOLT 1")  # neither the short nor the long form
        out["errors"] = _errors(k)
        k.write("*RST")
        out["reset"] = k.query(":SENS:CURR:PROT?;:SOUR:VOLT?")
        k.close()
        return out

    out = run_lab(lambda lab: asyncio.to_thread(session, lab.addresses["keithley"]))
    assert out["chain"] == "+2.000000E-03;+2.000000E+00;+2.000000E+00"
    assert out["level"] == "+3.500000E+00"
    assert out["points"] == "5"
    assert out["defaults"] == 'VOLT;VOLT,CURR,RES,TIME,STAT;0;1;"CURR:DC"'
    assert out["idn"].startswith("KEITHLEY INSTRUMENTS INC.,MODEL 2400,")
    assert out["errors"] == [-113]
    assert out["reset"] == "+1.050000E-04;+0.000000E+00"


@pytest.mark.parametrize(("settings", "per_point"), [
    # autozero doubles each conversion; 1.7 ms of A/D overhead per reading
    ("", 0.001 + 2 / 60 + 0.0017),  # auto source delay, NPLC 1 at 60 Hz: 35 ms of reading
    (":SOUR:DEL 0.005;:SENS:CURR:NPLC 0.1", 0.005 + 2 * 0.1 / 60 + 0.0017),
    (":SYST:LFR 50;:SENS:CURR:NPLC 2;:TRIG:DEL 0.01", 0.001 + 0.01 + 2 * 2 / 50 + 0.0017),
    (":SYST:AZER OFF", 0.001 + 1 / 60 + 0.0017),
])
def test_a_40_point_sweep_returns_40_readings_at_the_modelled_pace(run_lab, visa, place,
                                                                   settings, per_point):
    async def body(lab):
        place(lab)
        k = await asyncio.to_thread(visa, lab.addresses["keithley"])
        await asyncio.to_thread(k.write, SWEEP + (";" + settings if settings else ""))
        await asyncio.to_thread(k.query, ":OUTP ON;*OPC?")  # the settings are all in
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        text = await asyncio.to_thread(k.query, ":READ?")
        elapsed = loop.time() - t0
        await asyncio.to_thread(k.close)
        return text, elapsed, lab.config.keithley

    text, elapsed, config = run_lab(body)
    values = np.array(text.split(","), float).reshape(-1, 2)
    assert values.shape == (40, 2)
    assert np.allclose(values[:, 0], np.linspace(-40, 40, 40))
    # one query's round trip, the 40 readings, and their transfer back in one answer
    transfer = 40 * config.reading_transfer_s
    assert elapsed == pytest.approx(config.round_trip_s + 40 * per_point + transfer, abs=1e-9)


def _slope(text: str) -> float:
    v, i = np.array(text.split(","), float).reshape(-1, 2).T
    return float(np.polyfit(v, i, 1)[0])


def test_g_ph_from_a_dark_and_a_lit_sweep_matches_the_truth(run_lab, visa, gcode, line_host):
    """Marlin puts the probe down, the LED board lights it, the source meter sweeps."""

    async def body(lab):
        from labflow.geometry import Pose

        host = await gcode.connect(lab)
        leds = await line_host.connect(lab, "leds")
        k = await asyncio.to_thread(visa, lab.addresses["keithley"])
        film = lab.slide.films[4]
        command = lab.head.arm.command_for(Pose(*film.center, 25.0))
        surface = lab.gantry.surface_at(lab.head.tip_positions(command))
        await host.cmd("G28")
        await host.cmd(f"G1 X{command.x:.4f} Y{command.y:.4f} A25 F6000")
        await host.cmd(f"G1 Z{surface.max() + 0.2:.4f}")
        await host.cmd(f"G1 Z{surface.min() - 0.05:.4f} F60")
        await host.cmd("M400")
        await asyncio.to_thread(k.write, SWEEP + ";:OUTP ON")
        dark = await asyncio.to_thread(k.query, ":READ?")
        assert await leds.ask("ON ALL") == "OK"
        await asyncio.sleep(10 * lab.config.leds.tau_s)  # let the photocurrent settle
        lit = await asyncio.to_thread(k.query, ":READ?")
        state = lab.gantry.probe()
        truth = lab.slide.conductance_along(state.a, state.b)
        await asyncio.to_thread(k.close)
        host.close()
        leds.close()
        return dark, lit, truth

    dark, lit, (g_dark, g_ph) = run_lab(body)
    assert g_ph > 0
    assert _slope(dark) == pytest.approx(g_dark, rel=0.01)
    assert _slope(lit) - _slope(dark) == pytest.approx(g_ph, rel=0.01)


def test_an_open_circuit_off_the_film_and_with_the_probe_lifted(run_lab, visa, place):
    def read(resource):
        k = visa(resource)
        k.write(SWEEP + ";:OUTP ON")
        text = k.query(":READ?")
        k.close()
        return np.abs(np.array(text.split(","), float).reshape(-1, 2)[:, 1]).max()

    async def body(lab):
        resource = lab.addresses["keithley"]
        film = lab.slide.films[-1]
        place(lab)
        out = {"film": await asyncio.to_thread(read, resource)}
        glass = film.center + np.array([film.outline.r_max + 2.0, 0.0])  # clear of every rim
        place(lab, xy=glass)
        assert lab.slide.film_at(*glass) is None and lab.gantry.probe().closed
        out["glass"] = await asyncio.to_thread(read, resource)
        edge = film.center + np.array([film.outline.r_max - 1.0, 0.0])  # one tip off the film
        place(lab, xy=edge, yaw=0.0)
        out["edge"] = await asyncio.to_thread(read, resource)
        place(lab, press_mm=None)
        out["lifted"] = await asyncio.to_thread(read, resource)
        return out

    out = run_lab(body)
    assert out["film"] > 1e-8  # tens of nA at 40 V in the dark
    for case in ("glass", "edge", "lifted"):
        assert out[case] < 1e-10, case  # pA of noise: nothing flows


def test_compliance_clips_and_sets_the_status_bit_and_a_small_range_overflows(
        run_lab, visa, place, line_host):
    def session(resource):
        k = visa(resource)
        k.write(SWEEP + ";:SENS:CURR:PROT 1e-6;:FORM:ELEM VOLT,CURR,STAT;:OUTP ON")
        clipped = np.array(k.query(":READ?").split(","), float).reshape(-1, 3)
        k.write(":SENS:CURR:PROT 1e-3;:SENS:CURR:RANG 1e-7")  # the 1 uA range, fixed
        k.write(":SOUR:VOLT:MODE FIX;:SOUR:VOLT 40;:TRIG:COUN 1")
        over = np.array(k.query(":READ?").split(","), float)
        k.close()
        return clipped, over

    async def body(lab):
        place(lab)
        leds = await line_host.connect(lab, "leds")
        assert await leds.ask("ON ALL") == "OK"
        await asyncio.sleep(20 * lab.config.leds.tau_s)
        leds.close()
        g = lab.conductance(asyncio.get_running_loop().time())
        return g, *(await asyncio.to_thread(session, lab.addresses["keithley"]))

    g, clipped, over = run_lab(body)
    v, i, status = clipped.T
    in_compliance = np.abs(g * v) > 1e-6
    assert in_compliance.any() and not in_compliance.all()
    assert np.allclose(np.abs(i[in_compliance]), 1e-6, rtol=1e-3)
    assert np.all(np.sign(i[in_compliance]) == np.sign(v[in_compliance]))
    bit3 = (status.astype(int) & 8) > 0
    assert np.array_equal(bit3, in_compliance)
    assert g * 40 > 1.05e-6  # more than the 1 uA range holds
    assert over[1] == 9.91e37 and int(over[2]) & 1


def test_pymeasure_keithley2400_unmodified_sources_and_reads(run_lab, place):
    def session(resource):
        from pymeasure.instruments.keithley import Keithley2400

        smu = Keithley2400(resource, visa_library="@py", read_termination="\n",
                           write_termination="\n", timeout=5000)
        smu.reset()
        smu.source_mode = "voltage"
        smu.compliance_current = 1e-3
        smu.current_nplc = 1
        smu.source_voltage = 5.0
        smu.enable_source()
        out = {"id": smu.id, "current": smu.current, "errors": smu.check_errors(),
               "enabled": smu.source_enabled, "volts": smu.source_voltage}
        smu.shutdown()
        out["after"] = (smu.source_enabled, smu.source_voltage)
        smu.adapter.close()
        return out

    async def body(lab):
        place(lab)
        g = lab.conductance(asyncio.get_running_loop().time())
        return g, await asyncio.to_thread(session, lab.addresses["keithley"])

    g, out = run_lab(body)
    assert "MODEL 2400" in out["id"]
    assert out["current"] == pytest.approx(5.0 * g, rel=0.01)
    assert out["errors"] == [] and out["enabled"] is True and out["volts"] == 5.0
    assert out["after"] == (False, 0.0)


def test_the_source_is_logged_for_the_make_safe_order(run_lab, visa):
    def session(resource):
        k = visa(resource)
        k.write(":SOUR:VOLT 10;:OUTP ON")
        k.query(":SOUR:VOLT 0;:OUTP OFF;*OPC?")
        k.close()

    async def body(lab):
        await asyncio.to_thread(session, lab.addresses["keithley"])
        return [(e["output"], e["level"]) for e in lab.events("source")]

    assert run_lab(body) == [(False, 10.0), (True, 10.0), (True, 0.0), (False, 0.0)]



def test_the_drivers_burst_reads_quickly_at_one_level_and_restores_its_settings(run_lab, place):
    """keithley2400.burst: n readings at a held level in one :READ?, no source delay, then
    the configured delay, integration and trigger count again (the fourpoint contact check)."""
    from labflow_keithley.driver import Keithley2400

    async def body(lab):
        place(lab)
        meter = Keithley2400(lab.addresses["keithley"])
        await meter.open()
        try:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            burst = await meter.burst(-40.0, 8, 0.1)
            elapsed = loop.time() - t0
            settings = [await asyncio.to_thread(meter._inst.query, q) for q in
                        (":SOUR:DEL?", ":SENS:CURR:NPLC?", ":TRIG:COUN?", ":SOUR:VOLT:MODE?")]
            sweep = await meter.iv(np.linspace(-40, 40, 5))
        finally:
            await meter.close()
        return burst, elapsed, settings, sweep, lab.config.keithley

    burst, elapsed, settings, sweep, config = run_lab(body)
    assert len(burst.current) == 8 and np.all(burst.voltage == -40.0)
    assert np.all(burst.current < 0) and np.std(burst.current) < 0.01 * abs(burst.current.mean())
    # Two messages, one query: its round trip, 8 quick readings and their transfer back.
    per_reading = 2 * 0.1 / 60 + config.reading_overhead_s + config.reading_transfer_s
    assert elapsed == pytest.approx(2 * config.message_s + config.round_trip_s
                                    + 8 * per_reading, abs=0.005)
    assert [float(settings[0]), float(settings[1]), int(settings[2])] == [0.25, 1.0, 1]
    assert settings[3].strip() == "FIX"
    assert len(sweep.current) == 5  # a sweep after it is a sweep again


def test_the_drivers_started_sweep_leaves_its_readings_in_the_buffer_for_later(run_lab, place):
    """keithley2400.start_iv / fetch_iv: the staircase in one message (its round trip and the
    readings' delays and integration, nothing sent back), then the trace buffer's readings in
    one answer (their transfer), the same as a :READ? sweep; fixed mode again in between."""
    from labflow_keithley.driver import Keithley2400

    async def body(lab):
        place(lab)
        meter = Keithley2400(lab.addresses["keithley"])
        await meter.open()
        try:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            await meter.start_iv(np.linspace(-40, 40, 40))
            t1 = loop.time()
            mode = await asyncio.to_thread(meter._inst.query, ":SOUR:VOLT:MODE?;:TRIG:COUN?")
            t2 = loop.time()
            traced = await meter.fetch_iv()
            t3 = loop.time()
            read = await meter.iv(np.linspace(-40, 40, 40))
            one = await meter.measure_current(-40.0)
        finally:
            await meter.close()
        return (t1 - t0, t3 - t2), mode, traced, read, one, lab.config.keithley

    (sweep_s, fetch_s), mode, traced, read, one, config = run_lab(body)
    reading = 0.25 + 2 / 60 + config.reading_overhead_s  # source delay, NPLC 1 with autozero
    assert sweep_s == pytest.approx(config.round_trip_s + 40 * reading, abs=0.005)
    assert fetch_s == pytest.approx(config.round_trip_s + 40 * config.reading_transfer_s,
                                    abs=0.005)
    assert mode.strip().split(";") == ["FIX", "1"]
    np.testing.assert_allclose(traced.voltage, np.linspace(-40, 40, 40), rtol=1e-5)
    slopes = [np.polyfit(r.voltage, r.current, 1)[0] for r in (traced, read)]
    assert slopes[0] == pytest.approx(slopes[1], rel=0.01)  # the film's conductance, twice
    assert np.all(traced.current[:20] < 0) and np.all(traced.current[20:] > 0)
    assert np.isfinite(one) and one < 0  # a single reading again after it


def test_a_started_sweep_is_fetched_once():
    from labflow_keithley.driver import Keithley2400
    from labflow_keithley.scpi import InstrumentError

    meter = Keithley2400("TCPIP::127.0.0.1::1::SOCKET")
    with pytest.raises(InstrumentError, match="no started sweep"):
        meter._fetch_trace()
