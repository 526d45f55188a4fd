"""The simulated Marlin, through its pty with pyserial-asyncio: protocol, timing, limits, contact.

Every test runs in simulated time; the expected times come from the core's trapezoid formula
and the documented defaults (XY 100 mm/s, 500 mm/s^2; Z 10 mm/s, 100 mm/s^2; yaw 90 deg/s,
360 deg/s^2), not from the simulator.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow.kinematics import AxisLimits, trapezoid_position, trapezoid_time
from labflow_sim.marlin import checksum

XY, Z, YAW = AxisLimits(100, 500), AxisLimits(10, 100), AxisLimits(90, 360)


def capped(axis: AxisLimits, feed_mm_min: float) -> AxisLimits:
    return AxisLimits(min(axis.speed, feed_mm_min / 60), axis.accel)


def test_a_bad_checksum_gets_error_resend_ok_and_the_resend_is_taken(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        assert await host.cmd("G28") == ["echo:busy: processing", "ok"]
        good = host.numbered("G1 X10 F6000")
        text, cs = good.rsplit("*", 1)
        await host.send(f"{text}*{(int(cs) + 1) % 256}")
        reply = await host.until_ok()
        await host.send(good)  # the host resends exactly the requested line
        assert await host.until_ok() == ["ok"]
        await host.cmd("M400")
        where = await host.cmd("M114")
        host.close()
        return reply, where

    reply, where = run_lab(body)
    assert reply == ["Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"]
    assert where[0].startswith("X:10.00 Y:0.00 Z:30.00 A:0.00 Count X:800 ")


def test_skipped_and_unchecksummed_lines_and_line_number_reset(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        assert await host.cmd("M115") != ["ok"]  # N1
        await host.send(f"N5 M114*{checksum('N5 M114')}")
        skipped = await host.until_ok()
        await host.send("N2 M114")
        unsummed = await host.until_ok()
        await host.send("M110 N41")  # unnumbered lines are taken as they are
        assert await host.until_ok() == ["ok"]
        host.n = 41
        numbered_again = await host.cmd("M114")
        host.close()
        return skipped, unsummed, numbered_again

    skipped, unsummed, again = run_lab(body)
    assert skipped == ["Error:Line Number is not Last Line Number+1, Last Line: 1",
                       "Resend: 2", "ok"]
    assert unsummed == ["Error:No Checksum with line number, Last Line: 1", "Resend: 2", "ok"]
    assert again[-1] == "ok" and again[0].startswith("X:")


def test_an_error_discards_the_lines_waiting_behind_it(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        await host.cmd("G28")
        bad = host.numbered("G1 X5 F6000").replace("X5", "X6")  # checksum no longer fits
        behind = host.numbered("G1 X20 F6000")
        await host.send(bad, behind)  # both arrive before the firmware reads the first
        reply = await host.until_ok()
        with pytest.raises(TimeoutError):
            await host.readline(timeout=5.0)  # nothing answers the discarded line
        host.n = 1
        await host.cmd("M400")
        where = await host.cmd("M114")
        host.close()
        return reply, where

    reply, where = run_lab(body)
    assert reply == ["Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"]
    assert where[0].startswith("X:0.00 ")  # neither move ran


@pytest.mark.parametrize(
    ("move", "expected"),
    [
        ("X80 Y60 F6000", trapezoid_time(100.0, XY)),  # cruises at 100 mm/s
        ("X8 Y6 F6000", trapezoid_time(10.0, XY)),  # a triangle: never reaches top speed
        ("X3 A40 F6000", trapezoid_time(40.0, YAW)),  # yaw is the slowest axis
        ("Z10 F300", trapezoid_time(20.0, capped(Z, 300))),  # F caps Z at 5 mm/s
        ("X30 F1200", trapezoid_time(30.0, capped(XY, 1200))),  # F caps XY at 20 mm/s
    ],
)
def test_m400_returns_when_the_trapezoid_is_done(run_lab, gcode, move, expected):
    async def body(lab):
        loop = asyncio.get_running_loop()
        host = await gcode.connect(lab)
        await host.cmd("G28")
        t0 = loop.time()
        assert await host.cmd(f"G1 {move}") == ["ok"]  # queued: the ok does not wait
        queued = loop.time() - t0
        lines = await host.cmd("M400")
        host.close()
        return queued, loop.time() - t0, lines

    queued, elapsed, lines = run_lab(body)
    assert queued == pytest.approx(0.0, abs=1e-9)
    assert elapsed == pytest.approx(expected, abs=1e-6)
    assert lines.count("echo:busy: processing") == int(expected // 2.0)


def test_long_moves_keep_the_host_informed_every_two_seconds(run_lab, gcode):
    async def body(lab):
        loop = asyncio.get_running_loop()
        host = await gcode.connect(lab)
        await host.cmd("G28")
        await host.cmd("G1 Z5 F60")  # 25 mm at 1 mm/s
        await host.send(host.numbered("M400"))
        stamps = []
        while (line := await host.readline()) != "ok":
            stamps.append((round(loop.time(), 6), line))
        host.close()
        return stamps

    stamps = run_lab(body)
    assert {line for _, line in stamps} == {"echo:busy: processing"}
    gaps = np.diff([t for t, _ in stamps])
    assert len(stamps) == int(trapezoid_time(25.0, capped(Z, 60)) // 2)
    assert np.allclose(gaps, 2.0)


def test_a_full_planner_queue_delays_the_ok(run_lab, gcode):
    async def body(lab):
        loop = asyncio.get_running_loop()
        host = await gcode.connect(lab)
        await host.cmd("G28")
        t0 = loop.time()
        oks = []
        for k in range(1, 7):
            await host.cmd(f"G1 X{10 * k} F6000")
            oks.append(loop.time() - t0)
        host.close()
        return oks

    oks = run_lab(body)
    step = trapezoid_time(10.0, XY)
    # Four moves fit the queue (one of them executing); each later ok waits for one to end.
    assert oks == pytest.approx([0, 0, 0, 0, step, 2 * step], abs=1e-6)


def test_m114_reports_the_planned_position_and_live_step_counts(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        out = {}
        await host.cmd("G28")
        await host.cmd("G1 X12.5 Y7.25 Z20 A10 F6000")
        out["moving"] = (await host.cmd("M114"))[0]
        await host.cmd("M400")
        out["done"] = (await host.cmd("M114"))[0]
        for command in ("G91", "G1 X5 A-2.5", "G90", "M400"):
            await host.cmd(command)
        out["relative"] = (await host.cmd("M114"))[0]
        await host.cmd("G92 X0 A0")
        out["g92"] = (await host.cmd("M114"))[0]
        await host.cmd("G1 X1")
        await host.cmd("M400")
        out["after_g92"] = (await host.cmd("M114"))[0]
        host.close()
        return out

    out = run_lab(body)
    # Marlin's X..A are where the queued moves end; Count is where the steppers are now.
    assert out["moving"] == "X:12.50 Y:7.25 Z:20.00 A:10.00 Count X:0 Y:0 Z:12000 A:0"
    assert out["done"] == "X:12.50 Y:7.25 Z:20.00 A:10.00 Count X:1000 Y:580 Z:8000 A:1000"
    assert out["relative"] == "X:17.50 Y:7.25 Z:20.00 A:7.50 Count X:1400 Y:580 Z:8000 A:750"
    assert out["g92"] == "X:0.00 Y:7.25 Z:20.00 A:0.00 Count X:1400 Y:580 Z:8000 A:750"
    assert out["after_g92"] == "X:1.00 Y:7.25 Z:20.00 A:0.00 Count X:1480 Y:580 Z:8000 A:750"


def test_soft_endstops_clamp_targets_and_m211_switches_them(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        out = {}
        await host.cmd("G28")
        await host.cmd("G1 X500 Z-3 A90 F6000")
        await host.cmd("M400")
        out["clamped"] = (await host.cmd("M114"))[0]
        out["report"] = (await host.cmd("M211"))[0]
        out["off"] = (await host.cmd("M211 S0"))[0]
        await host.cmd("G1 Z10")
        await host.cmd("G1 X160")  # past the travel: the carriage stalls against the frame
        await host.cmd("M400")
        out["beyond"] = (await host.cmd("M114"))[0]
        out["physical_x"] = float(lab.gantry.position()[0])
        out["crashes"] = lab.events("crash")
        host.close()
        return out

    out = run_lab(body)
    assert out["clamped"].startswith("X:150.00 Y:0.00 Z:0.00 A:45.00 ")
    assert out["report"] == ("echo:Soft endstops: ON  Min:  X0.00 Y0.00 Z0.00 A0.00  "
                             "Max:  X150.00 Y120.00 Z30.00 A45.00")
    assert out["off"].startswith("echo:Soft endstops: OFF")
    assert out["beyond"].startswith("X:160.00 ")  # the firmware believes it got there
    assert out["physical_x"] == 150.0 and len(out["crashes"]) == 1


def test_no_motion_before_homing_and_after_m84(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        out = [await host.cmd("G1 X10"), await host.cmd("G1 Y1 Z5 A2")]
        await host.cmd("G28 X")
        out.append(await host.cmd("G1 X10 Y1"))
        await host.cmd("G28")
        out.append(await host.cmd("G1 X10 Y1"))
        await host.cmd("M84")
        out.append(await host.cmd("G1 Z3"))
        host.close()
        return out

    out = run_lab(body)
    assert out == [["echo:Home X First", "ok"], ["echo:Home YZA First", "ok"],
                   ["echo:Home Y First", "ok"], ["ok"], ["echo:Home Z First", "ok"]]


def test_m112_stops_dead_and_only_a_reset_brings_the_firmware_back(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        await host.cmd("G28")
        await host.cmd("G1 X100 F600")  # 10 mm/s
        await asyncio.sleep(1.0)
        await host.send("M112")
        killed = await host.readline()
        await asyncio.sleep(5.0)
        x_after = float(lab.gantry.position()[0])
        await host.send(host.numbered("M114"))
        with pytest.raises(TimeoutError):
            await host.readline(timeout=10.0)
        lab.marlin.reset()
        banner = [await host.readline(), await host.readline()]
        await host.send("M110 N0")
        await host.until_ok()
        host.n = 0
        where = (await host.cmd("M114"))[0]
        move = await host.cmd("G1 X5")
        host.close()
        return killed, x_after, banner, where, move

    killed, x_after, banner, where, move = run_lab(body)
    assert killed == "Error:Printer halted. kill() called!"
    assert x_after == pytest.approx(trapezoid_position(1.0, 100.0, capped(XY, 600)), abs=1e-6)
    assert banner[0] == "start" and banner[1].startswith("echo:Marlin 2.")
    assert where.startswith("X:0.00 Y:0.00 Z:0.00 A:0.00 Count X:0 ")  # position lost
    assert move == ["echo:Home X First", "ok"]


def test_m410_stops_at_once_and_keeps_the_position(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        await host.cmd("G28")
        await host.cmd("G1 X100 F600")
        await host.cmd("G1 X0")
        await asyncio.sleep(2.0)
        stopped = await host.cmd("M410")
        where = (await host.cmd("M114"))[0]
        await asyncio.sleep(3.0)
        x_later = float(lab.gantry.position()[0])
        move = await host.cmd("G1 X0 F6000")
        await host.cmd("M400")
        host.close()
        return stopped, where, x_later, move

    stopped, where, x_later, move = run_lab(body)
    x = trapezoid_position(2.0, 100.0, capped(XY, 600))
    assert stopped == ["ok"] and move == ["ok"]
    assert where.startswith(f"X:{x:.2f} ") and f"Count X:{round(80 * x)} " in where
    assert x_later == pytest.approx(x, abs=1e-9)


def _contact_over(lab, film, yaw: float = 15.0):
    """The XY/yaw command putting the contact on a film's centre, and the tips' surfaces."""
    command = lab.head.arm.command_for(Pose(float(film.center[0]), float(film.center[1]), yaw))
    tips = lab.head.tip_positions(command)
    surfaces = np.array([lab.slide.surface_z(x, y) for x, y in tips])
    return command, surfaces


def test_touchdown_happens_at_the_local_surface_height(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        await host.cmd("G28")
        found = []
        for film in (lab.slide.films[0], lab.slide.films[-1]):  # opposite corners
            command, surfaces = _contact_over(lab, film)
            await host.cmd(f"G1 X{command.x:.4f} Y{command.y:.4f} A{command.theta_deg:.4f} "
                           "F6000")
            await host.cmd(f"G1 Z{surfaces.max() + 0.3:.4f} F600")
            await host.cmd(f"G1 Z{surfaces.min() - 0.1:.4f} F30")
            await host.cmd("M400")
            closed = lab.gantry.probe().closed
            await host.cmd("G1 Z10 F600")
            await host.cmd("M400")
            found.append((surfaces, closed))
        host.close()
        return found, lab.events("touchdown"), lab.events("lift"), lab.events("damage")

    found, touchdowns, lifts, damage = run_lab(body, bench="ideal")  # exact placement
    assert len(touchdowns) == len(lifts) == 2 and not damage
    for (surfaces, closed), event, lift in zip(found, touchdowns, lifts, strict=True):
        assert closed
        # The circuit closes when the last tip lands: on the lowest of the tips' surfaces.
        assert event["z_mm"] == pytest.approx(surfaces.min(), abs=1e-6)
        assert event["surface_max_mm"] == pytest.approx(surfaces.max(), abs=1e-6)
        assert lift["max_overtravel_mm"] == pytest.approx(surfaces.max() - round(
            surfaces.min() - 0.1, 4), abs=1e-6)
    # The slide is tilted and bowed: the two corners touch at different heights.
    assert abs(touchdowns[0]["z_mm"] - touchdowns[1]["z_mm"]) > 1e-3


def test_overtravel_past_half_a_millimetre_damages_the_film(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        await host.cmd("G28")
        film = lab.slide.films[1]
        command, surfaces = _contact_over(lab, film, yaw=30.0)
        a, b = lab.head.segment(command)
        before = lab.slide.conductance_along(a, b)[1]
        await host.cmd(f"G1 X{command.x:.4f} Y{command.y:.4f} A30 F6000")
        await host.cmd(f"G1 Z{surfaces.max() - 0.7:.4f} F120")
        await host.cmd("G1 Z15")
        await host.cmd("M400")
        after = lab.slide.conductance_along(a, b)[1]
        host.close()
        return film.id, before, after, lab.events("damage"), lab.events("lift")

    film_id, before, after, damage, lifts = run_lab(body, bench="ideal")  # exact placement
    assert len(damage) == 1 and damage[0]["film"] == film_id
    assert damage[0]["overtravel_mm"] == pytest.approx(0.7, abs=1e-4)
    assert lifts[0]["max_overtravel_mm"] == pytest.approx(0.7, abs=1e-4)
    assert after < 0.2 * before and math.isfinite(after)
