"""The LED board and the profilometer gauge, through their ptys with pyserial-asyncio."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest


def test_the_led_board_protocol(run_lab, line_host):
    async def body(lab):
        leds = await line_host.connect(lab, "leds")
        replies = [await leds.ask(line) for line in (
            "ID?", "ON 1", "level 2 128", "on 2", "STATE?", "LEVEL 9 1", "LEVEL 1 300",
            "BLINK 1", "ON", "X" * 70, "OFF ALL", "STATE?")]
        leds.close()
        return replies, [e["target"] for e in lab.events("leds")]

    replies, targets = run_lab(body)
    assert replies == [
        "ID LABFLOW-LEDS 1.0 CHANNELS 4", "OK", "OK", "OK",
        "STATE 1:ON:255 2:ON:128 3:OFF:255 4:OFF:255",
        "ERR 2 BAD CHANNEL", "ERR 3 BAD LEVEL", "ERR 1 UNKNOWN COMMAND",
        "ERR 1 UNKNOWN COMMAND", "ERR 4 LINE TOO LONG", "OK",
        "STATE 1:OFF:255 2:OFF:128 3:OFF:255 4:OFF:255"]
    # Each channel is a quarter of full light, at its PWM share.
    assert targets == pytest.approx([0.25, 0.25 + 0.25 * 128 / 255, 0.0])


def _tau(times: np.ndarray, current: np.ndarray, final: float) -> float:
    """Time constant of an exponential approach to ``final`` (log-linear fit)."""
    gap = np.abs(final - current)
    keep = gap > 0.05 * gap.max()
    return float(-1.0 / np.polyfit(times[keep], np.log(gap[keep]), 1)[0])


def test_the_photocurrent_follows_the_light_with_its_time_constant(run_lab, visa, place,
                                                                   line_host):
    def reader(resource):
        k = visa(resource)
        k.write(":SOUR:VOLT 10;:SENS:CURR:NPLC 0.01;:FORM:ELEM CURR,TIME;:OUTP ON")
        return k

    def series(k, n: int) -> np.ndarray:
        return np.array([k.query(":READ?").split(",") for _ in range(n)], float)

    async def body(lab):
        place(lab)
        leds = await line_host.connect(lab, "leds")
        k = await asyncio.to_thread(reader, lab.addresses["keithley"])
        out = {}
        for switch in ("ON ALL", "OFF ALL"):
            assert await leds.ask(switch) == "OK"
            readings = []
            for _ in range(25):
                readings.append(await asyncio.to_thread(series, k, 1))
                await asyncio.sleep(0.04)
            await asyncio.sleep(3.0)
            final = (await asyncio.to_thread(series, k, 1))[0, 0]
            out[switch] = (np.concatenate(readings), final)
        await asyncio.to_thread(k.close)
        leds.close()
        return out, lab.config.leds.tau_s

    out, tau = run_lab(body)
    (rise, lit), (fall, dark) = out["ON ALL"], out["OFF ALL"]
    assert lit > 20 * dark > 0
    assert _tau(rise[:, 1], rise[:, 0], lit) == pytest.approx(tau, rel=0.03)
    assert _tau(fall[:, 1], fall[:, 0], dark) == pytest.approx(tau, rel=0.03)


def test_the_gauge_reads_the_height_and_scans_the_thickness(run_lab, place, line_host):
    async def body(lab):
        gauge = await line_host.connect(lab, "profilometer")
        film = lab.slide.films[2]
        out = {"id": await gauge.ask("ID?")}
        place(lab, xy=film.center, yaw=0.0, press_mm=-0.2)  # tips 0.2 mm above the film
        z = lab.gantry.position()[2]
        centre = lab.gantry.probe().pose
        out["h"] = await gauge.ask("H?")
        out["h_truth"] = lab.slide.surface_z(centre.x, centre.y) - (z - 0.5)
        # Across the film onto glass both sides, within the gauge's 12 mm stroke.
        length, n = min(3.0 * film.outline.r_max, 12.0), 121
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        assert await gauge.ask("SPEED 2") == "OK"
        out["scan"] = await gauge.ask(f"SCAN {length:.3f} {n}")
        out["scan_s"] = loop.time() - t0
        out["length"] = round(length, 3)
        a, b = centre.endpoints(out["length"])
        pts = a + np.linspace(0, 1, n)[:, None] * (b - a)
        glass = lab.slide.surface_z(pts[:, 0], pts[:, 1], include_film=False)
        out["glass_deflection"] = glass - (z - 0.5)
        out["thickness_um"] = lab.slide.thickness_along(a, b, n)
        place(lab, xy=film.center, press_mm=-0.7)  # the stylus hangs clear
        out["free"] = await gauge.ask("H?")
        place(lab, xy=film.center, press_mm=0.6)  # pressed past its travel
        out["over"] = await gauge.ask("H?")
        out["bad"] = [await gauge.ask(line) for line in ("SCAN 50 10", "SCAN 2 1", "FLY")]
        gauge.close()
        return out, lab.config.profilometer.sample_s

    out, sample_s = run_lab(body)
    assert out["id"] == "ID LABFLOW-GAUGE 1.0 RANGE 1.000 STROKE 12.000"
    assert float(out["h"].split()[1]) == pytest.approx(out["h_truth"], abs=1e-3)  # 5 sigma
    head, values = out["scan"].split(" ", 2)[1:]
    heights = np.array(values.split(","), float)
    assert int(head) == len(heights) == 121
    profile_um = 1e3 * (heights - out["glass_deflection"])
    assert np.allclose(profile_um, out["thickness_um"], atol=1.5)  # 0.2 um of gauge noise
    assert out["thickness_um"].max() > 5 and out["thickness_um"][[0, -1]].max() == 0
    assert out["scan_s"] == pytest.approx(out["length"] / 2.0 + sample_s, abs=1e-9)
    assert out["free"] == "H NC" and out["over"] == "H OR"
    assert out["bad"] == ["ERR 2 BAD ARGUMENT"] * 2 + ["ERR 1 UNKNOWN COMMAND"]
