"""Faults on request: each one is seen on the wire, and logged in the truth with its time."""

from __future__ import annotations

import asyncio
import os

import numpy as np
import pytest
import serial
from pydantic import ValidationError

from labflow_sim.faults import FaultsConfig


def _faults(*events: dict, **rates: dict) -> dict:
    return {"faults": {"events": list(events), "rates": rates}}


def _clean(reply: list[str]) -> bool:
    return reply[0].startswith("X:") and reply[-1] == "ok"


@pytest.mark.parametrize("kind", ["corrupt", "drop"])
def test_a_damaged_line_to_marlin_is_refused_and_the_resend_recovers(run_lab, gcode, kind):
    async def body(lab):
        host = await gcode.connect(lab)
        first = await host.cmd("M114")
        second = await host.cmd("M114")  # the second line meets the fault
        host.n = 1  # resend line 2: refused (Resend: 2) or never numbered (a damaged N)
        third = await host.cmd("M114")
        host.close()
        return first, second, third, lab.events("fault")

    first, second, third, faults = run_lab(
        body, **_faults({"device": "marlin", "kind": kind, "on_command": 2}))
    assert _clean(first) and _clean(third)
    assert not _clean(second)
    # A bad checksum or line number asks for a resend; a damaged "N" makes a stranger line.
    assert "Resend: 2" in second or second[0].startswith("echo:Unknown command")
    (fault,) = faults
    assert fault["device"] == "marlin" and fault["fault"] == kind and fault["t_sim"] >= 0
    sent, got = fault["sent"].encode(), fault["received"].encode()
    assert len(got) == len(sent) - (kind == "drop")
    if kind == "corrupt":
        assert sum(a != b for a, b in zip(sent, got, strict=True)) == 1


def test_a_damaged_answer_reaches_the_host(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        clean = await host.cmd("M115")
        damaged = await host.cmd("M115")
        host.close()
        return clean, damaged, lab.events("fault")

    clean, damaged, (fault,) = run_lab(body, **_faults(
        {"device": "marlin", "kind": "corrupt", "on_command": 2, "direction": "from_device"}))
    assert damaged[0] != clean[0] and damaged[0] == fault["received"]
    assert fault["sent"] == clean[0] and damaged[1:] == clean[1:]


def test_a_marlin_that_stops_answering_and_comes_back(run_lab, gcode):
    async def body(lab):
        loop = asyncio.get_running_loop()
        host = await gcode.connect(lab)
        await host.cmd("M114")
        t_hang = loop.time()
        await host.send(host.numbered("M114"))
        with pytest.raises(TimeoutError):
            await host.readline(timeout=3.0)
        await asyncio.sleep(5.5 - (loop.time() - t_hang))
        host.n = 1
        after = await host.cmd("M114")  # the swallowed line, sent again
        host.close()
        return after, lab.events("fault")

    after, (fault,) = run_lab(body, **_faults(
        {"device": "marlin", "kind": "hang", "on_command": 2, "duration_s": 5.0}))
    assert _clean(after)
    assert fault["fault"] == "hang" and fault["duration_s"] == 5.0


def test_a_usb_disconnect_closes_the_port_which_returns_after_a_reboot(run_lab, gcode):
    async def body(lab):
        path = lab.addresses["marlin"]
        host = await gcode.connect(lab)
        await host.cmd("G28")
        await host.cmd("G1 X20 F6000")
        await host.cmd("M400")
        pts_before = os.readlink(path)
        with pytest.raises(serial.SerialException):
            await host.readline(timeout=30.0)  # the cable comes out at t = 5 s
        gone = os.path.exists(path)
        await asyncio.sleep(3.0)
        back = os.path.exists(path) and os.readlink(path).startswith("/dev/pts/")
        host = await gcode.connect(lab)
        await host.send("M110 N0")  # the rebooted firmware counts lines from 0 again
        await host.until_ok()
        host.n = 0
        where = (await host.cmd("M114"))[0]
        move = await host.cmd("G1 X30")
        host.close()
        return pts_before, gone, back, where, move, lab.events("fault")

    pts, gone, back, where, move, (fault,) = run_lab(body, **_faults(
        {"device": "marlin", "kind": "disconnect", "at_s": 5.0, "duration_s": 2.0}))
    assert pts.startswith("/dev/pts/") and not gone and back
    assert where.startswith("X:0.00 ")  # rebooted: the position is lost
    assert move == ["echo:Home X First", "ok"]
    assert fault["fault"] == "disconnect" and fault["t_sim"] == pytest.approx(5.0, abs=1e-6)


def test_the_source_meter_times_out_once(run_lab, visa):
    def session(resource):
        k = visa(resource, timeout_ms=300)
        first = k.query("*IDN?")
        try:
            lost = k.query("*IDN?")
        except Exception as exc:
            lost = type(exc).__name__
        retry = k.query("*IDN?")
        k.close()
        return first, lost, retry

    async def body(lab):
        return await asyncio.to_thread(session, lab.addresses["keithley"]), lab.events("fault")

    (first, lost, retry), (fault,) = run_lab(body, **_faults(
        {"device": "keithley", "kind": "timeout", "on_command": 2}))
    assert first == retry and first.startswith("KEITHLEY")
    assert lost == "VisaIOError"
    assert fault["fault"] == "timeout" and fault["message"] == "*IDN?"


def test_a_compliance_hit_on_request(run_lab, visa, place):
    def session(resource):
        k = visa(resource)
        k.write(":SOUR:VOLT 1;:SENS:CURR:PROT 1e-4;:FORM:ELEM CURR,STAT;:OUTP ON")
        out = [np.array(k.query(":READ?").split(","), float) for _ in range(3)]
        k.close()
        return out

    async def body(lab):
        place(lab)
        return await asyncio.to_thread(session, lab.addresses["keithley"]), lab.events("fault")

    (before, shorted, after), (fault,) = run_lab(body, **_faults(
        {"device": "keithley", "kind": "compliance", "on_command": 3}))
    assert before[0] < 1e-6 and after[0] < 1e-6 and not int(before[1]) & 8
    assert shorted[0] == pytest.approx(1e-4, rel=1e-3) and int(shorted[1]) & 8
    assert fault["fault"] == "compliance"


def test_an_led_that_fails_to_light(run_lab, visa, place, line_host):
    def current(resource):
        k = visa(resource)
        k.write(":SOUR:VOLT 10;:FORM:ELEM CURR;:OUTP ON")
        value = float(k.query(":READ?"))
        k.close()
        return value

    async def body(lab):
        place(lab)
        leds = await line_host.connect(lab, "leds")
        resource = lab.addresses["keithley"]
        dark = await asyncio.to_thread(current, resource)
        replies = [await leds.ask("ON 2"), await leds.ask("STATE?")]
        await asyncio.sleep(3.0)
        failed = await asyncio.to_thread(current, resource)
        replies += [await leds.ask("OFF 2"), await leds.ask("ON 2")]
        await asyncio.sleep(3.0)
        lit = await asyncio.to_thread(current, resource)
        leds.close()
        return dark, failed, lit, replies, lab.events("fault")

    dark, failed, lit, replies, (fault,) = run_lab(body, **_faults(
        {"device": "leds", "kind": "led_fail", "channel": 2, "on_command": 1}))
    assert replies == ["OK", "STATE 1:OFF:255 2:ON:255 3:OFF:255 4:OFF:255", "OK", "OK"]
    assert failed == pytest.approx(dark, rel=0.01)  # the board says ON; the film stays dark
    assert lit > 5 * dark
    assert fault["fault"] == "led_fail" and fault["channel"] == 2


def test_fault_rates_hit_as_often_as_the_log_says(run_lab, gcode):
    async def body(lab):
        host = await gcode.connect(lab)
        refused = 0
        for _ in range(30):
            line = host.numbered("M114")
            while True:
                await host.send(line)
                reply = await host.until_ok()
                if _clean(reply):
                    break
                refused += 1
        host.close()
        return refused, lab.events("fault")

    refused, faults = run_lab(body, **_faults(marlin={"corrupt": 0.15, "drop": 0.1}))
    assert refused == len(faults) > 0
    assert {f["fault"] for f in faults} == {"corrupt", "drop"}
    assert all(f["source"] == "rate" for f in faults)


@pytest.mark.parametrize(("section", "message"), [
    ({"events": [{"device": "keithley", "kind": "hang", "at_s": 1}]}, "cannot have a 'hang'"),
    ({"events": [{"device": "marlin", "kind": "drop"}]}, "exactly one of at_s or on_command"),
    ({"rates": {"marlin": {"timeout": 0.1}}}, "marlin cannot have 'timeout'"),
    ({"rates": {"leds": {"corrupt": 1.5}}}, "less than or equal to 1"),
])
def test_a_faults_section_that_makes_no_sense_says_why(section, message):
    with pytest.raises(ValidationError, match=message):
        FaultsConfig.model_validate(section)
