"""Scripted exchanges over a raw pty: the exact bytes the driver writes, and how it answers
Marlin's replies (acknowledgements, resend requests, keepalives, silence). No simulator."""

from __future__ import annotations

import asyncio

import pytest
import serial_asyncio
from marlin_peers import ScriptedPeer, run_sim

from labflow import clock
from labflow.geometry import Pose
from labflow.kinematics import trapezoid_time
from labflow_marlin import gcode
from labflow_marlin.driver import EnvelopeError, Marlin, NotHomedError
from labflow_marlin.link import MarlinError, MarlinLink, MarlinTimeout

M114_HOME = "X:0.00 Y:0.00 Z:30.00 A:0.00 E:0.00 Count X:0 Y:0 Z:0"


def test_lines_are_numbered_and_checksummed():
    # Checksums worked by hand: XOR of every byte before the '*'.
    assert gcode.frame(0, "M110 N0") == b"N0 M110 N0*125\n"
    assert gcode.frame(1, "M115") == b"N1 M115*39\n"
    assert gcode.checksum("N7 G28") == 0x4E ^ 0x37 ^ 0x20 ^ 0x47 ^ 0x32 ^ 0x38
    with pytest.raises(ValueError):
        gcode.frame(3, "G1 X1*7")


def test_replies_are_understood():
    assert gcode.is_ok("ok") and gcode.is_ok("ok N5 P15 B3") and not gcode.is_ok("okay")
    assert gcode.resend_line("Resend: 12") == 12 and gcode.resend_line("rs N4") == 4
    assert gcode.resend_line("Error:checksum mismatch, Last Line: 3") is None
    pos = gcode.parse_position(["X:1.50 Y:-2.00 Z:3.25 A:12.00 E:0.00 Count X:120 Y:-160 Z:800"])
    assert pos == {"X": 1.5, "Y": -2.0, "Z": 3.25, "A": 12.0, "E": 0.0}
    assert gcode.move(6000, X=37.5, Y=36.6506349, A=30) == "G1 X37.5 Y36.6506 A30 F6000"


async def _link(peer: ScriptedPeer, **kw) -> MarlinLink:
    peer.start()
    reader, writer = await serial_asyncio.open_serial_connection(url=str(peer.path))
    return MarlinLink(reader, writer, **kw)


def frame(n: int, command: str) -> bytes:
    return gcode.frame(n, command).rstrip(b"\n")


def test_flow_control_keeps_a_bounded_window(peer):
    commands = ["G1 X10 F6000", "G1 X20 F6000", "G1 X30 F6000"]

    async def main():
        link = await _link(peer, max_in_flight=2)
        futures = [link.submit(c, 10.0) for c in commands]
        assert [await peer.expect(), await peer.expect()] == [frame(1, commands[0]),
                                                              frame(2, commands[1])]
        await asyncio.sleep(0.05)
        assert peer.pending() == [] and link.in_flight == 2  # the third waits for an ok
        peer.send("ok")
        assert await futures[0] == []
        assert await peer.expect() == frame(3, commands[2])
        peer.send("echo:a reply line", "ok", "ok")
        assert await futures[1] == ["echo:a reply line"] and await futures[2] == []
        await link.close()

    run_sim(main)


def test_resend_replays_exactly_the_requested_lines_once(peer):
    commands = ["G1 X1 Y2 F6000", "G1 X3 Y4 F6000", "M400"]

    async def main():
        link = await _link(peer, max_in_flight=3)
        futures = [link.submit(c, 10.0) for c in commands]
        first = [await peer.expect() for _ in commands]
        # Line 1 arrived corrupted. Marlin empties its receive buffer (lines 2 and 3 with it)
        # and asks for line 1 again; the ok that follows acknowledges nothing.
        peer.send("Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok")
        replayed = [await peer.expect() for _ in commands]
        assert replayed == first == [frame(i + 1, c) for i, c in enumerate(commands)]
        await asyncio.sleep(0.05)
        assert not any(f.done() for f in futures)
        peer.send("ok", "ok", "ok")
        assert [await f for f in futures] == [[], [], []]
        await asyncio.sleep(0.05)
        assert peer.pending() == []  # nothing replayed twice
        assert link.resends == 1
        await link.close()

    run_sim(main)


def test_a_line_refused_after_the_flush_is_replayed_again(peer):
    commands = ["G1 X1 F6000", "G1 X2 F6000", "G1 X3 F6000"]

    async def main():
        link = await _link(peer, max_in_flight=3)
        futures = [link.submit(c, 10.0) for c in commands]
        sent = [await peer.expect() for _ in commands]
        peer.send("Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok")
        assert [await peer.expect() for _ in commands] == sent
        # Line 3 was still on the wire when Marlin emptied its buffer: it arrives now, is
        # refused by number, and Marlin empties its buffer again (the replay with it).
        peer.send("Error:Line Number is not Last Line Number+1, Last Line: 0",
                  "Resend: 1", "ok")
        assert [await peer.expect() for _ in commands] == sent
        peer.send("ok", "ok", "ok")
        assert [await f for f in futures] == [[], [], []]
        # A stray copy that reaches Marlin after it took line 3 asks for line 4: nothing to do.
        peer.send("Error:Line Number is not Last Line Number+1, Last Line: 3",
                  "Resend: 4", "ok")
        await asyncio.sleep(0.05)
        assert peer.pending() == [] and link.alive and link.resends == 3
        await link.close()

    run_sim(main)


def test_resend_after_a_lost_ok_settles_the_earlier_line(peer):
    async def main():
        link = await _link(peer, max_in_flight=2)
        a, b = link.submit("G1 X5 F6000", 10.0), link.submit("G1 X6 F6000", 10.0)
        await peer.expect(), await peer.expect()
        # Line 1's "ok" came back garbled; line 2 failed its checksum.
        peer.send("o\x7fk", "Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok")
        assert await a == []
        assert await peer.expect() == frame(2, "G1 X6 F6000")
        peer.send("ok")
        assert await b == []
        await link.close()

    run_sim(main)


def test_resend_of_a_line_never_sent_is_an_error(peer):
    async def main():
        link = await _link(peer)
        future = link.submit("M114", 10.0)
        await peer.expect()
        peer.send("Resend: 40", "ok")
        with pytest.raises(MarlinError, match="resend line 40"):
            await future
        await link.close()

    run_sim(main)


async def _opened(peer: ScriptedPeer, **params) -> Marlin:
    """A driver through the handshake and homed, with the peer answering by script."""
    peer.start()
    marlin = Marlin(port=str(peer.path), **params)
    opening = asyncio.ensure_future(marlin.open())
    assert await peer.expect() == b""  # ends any partial line left in the controller
    assert await peer.expect() == b"N0 M110 N0*125"
    peer.send("ok")
    assert await peer.expect() == b"N1 M115*39"
    peer.send("FIRMWARE_NAME:Marlin 2.1.2", "ok")
    await opening
    homing = asyncio.ensure_future(marlin.home())
    assert await peer.expect() == frame(2, "G28")
    peer.send("ok")
    assert await peer.expect() == frame(3, "M114")
    peer.send(M114_HOME, "ok")
    await homing
    return marlin


def test_handshake_homing_and_position(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        assert marlin.firmware == "FIRMWARE_NAME:Marlin 2.1.2"
        assert await marlin.position() == Pose(0.0, 0.0, 0.0)
        await marlin.close()

    run_sim(main)


def position(x: float, y: float, z: float, yaw: float) -> str:
    return f"X:{x:.2f} Y:{y:.2f} Z:{z:.2f} A:{yaw:.2f} E:0.00 Count X:0 Y:0 Z:0"


def test_one_g1_per_contact_with_the_pivot_transfer(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=25.0)
        moving = asyncio.ensure_future(marlin.move_to(Pose(50.0, 40.0, 30.0)))
        # x_t = 50 - 25 cos(60 deg) = 37.5; y_t = 40 - 25 + 25 sin(60 deg) = 36.6506
        assert await peer.expect() == frame(4, "G1 X37.5 Y36.6506 A30 F6000")
        assert await peer.expect() == frame(5, "M400")
        peer.send("ok", "ok")
        assert await peer.expect() == frame(6, "M114")  # the end of every move is confirmed
        peer.send(position(37.5, 36.65, 30.0, 30.0), "ok")
        await moving
        here = await marlin.position()
        assert abs(here.x - 50.0) < 1e-4 and abs(here.y - 40.0) < 1e-4
        # Lower the probe, then move again: Z rises alone before the XY/yaw move.
        lowering = asyncio.ensure_future(marlin.move_z(2.0))
        expected = [("G1 Z2 F600", []), ("M400", []),  # going down: no M114 per step
                    ("G1 Z3 F600", []), ("M400", []), ("M114", [position(37.5, 36.65, 3, 30)]),
                    ("G1 X60 Y40 A0 F6000", []), ("M400", []),
                    ("M114", [position(60.0, 40.0, 3.0, 0.0)])]
        for n, (command, replies) in enumerate(expected, start=7):
            if n == 9:
                await lowering
                moving = asyncio.ensure_future(marlin.move_to(Pose(60.0, 40.0, 0.0)))
            assert await peer.expect() == frame(n, command)
            peer.send(*replies, "ok")
        await moving
        await marlin.close()

    run_sim(main)


def test_a_move_that_did_not_happen_is_caught(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        moving = asyncio.ensure_future(marlin.move_to(Pose(20.0, 10.0, 0.0)))
        await peer.expect(), await peer.expect()
        peer.send("ok", "ok")
        assert await peer.expect() == frame(6, "M114")
        peer.send(position(0.0, 0.0, 30.0, 0.0), "ok")  # the controller clamped or lost it
        with pytest.raises(MarlinError, match="reports 0.000: position not trusted"):
            await moving
        assert not marlin.homed
        await marlin.close()

    run_sim(main)


def test_soft_limits_send_nothing(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        for pose, axis in [(Pose(250.0, 10.0, 0.0), "X"), (Pose(10.0, -1.0, 0.0), "Y"),
                           (Pose(10.0, 10.0, 60.0), "YAW")]:
            with pytest.raises(EnvelopeError, match=f"{axis} .* outside the envelope"):
                await marlin.move_to(pose)
        with pytest.raises(EnvelopeError, match="Z -1.000 mm is outside"):
            await marlin.move_z(-1.0)
        await asyncio.sleep(0.05)
        assert peer.pending() == []
        await marlin.close()

    run_sim(main)


def test_no_move_before_homing(peer):
    async def main():
        peer.start()
        marlin = Marlin(port=str(peer.path))
        opening = asyncio.ensure_future(marlin.open())
        await peer.expect(), await peer.expect()
        peer.send("ok")
        await peer.expect()
        peer.send("FIRMWARE_NAME:Marlin", "ok")
        await opening
        with pytest.raises(NotHomedError, match="home it first"):
            await marlin.move_to(Pose(10.0, 10.0, 0.0))
        await asyncio.sleep(0.05)
        assert peer.pending() == []
        await marlin.close()

    run_sim(main)


def test_timeout_comes_from_the_motion_model(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        start = clock.get().now()
        moving = asyncio.ensure_future(marlin.move_to(Pose(100.0, 0.0, 0.0)))
        assert await peer.expect() == frame(4, "G1 X100 Y0 A0 F6000")
        assert await peer.expect() == frame(5, "M400")  # ... and then silence
        with pytest.raises(MarlinTimeout, match="'G1 X100 Y0 A0 F6000' within 3.8 s"):
            await moving
        elapsed = clock.get().now() - start
        # 100 mm at 100 mm/s and 500 mm/s^2 is 1.2 s; times 1.5, plus 2 s of margin.
        modelled = trapezoid_time(100.0, marlin.motion_model.xy)
        assert modelled == pytest.approx(1.2)
        assert elapsed == pytest.approx(modelled * 1.5 + 2.0, abs=1e-6)
        assert not marlin.homed  # a half-done move: trust nothing until homed
        await marlin.close()

    run_sim(main)


def test_a_lost_ok_is_settled_by_a_position_report(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        start = clock.get().now()
        moving = asyncio.ensure_future(marlin.move_to(Pose(100.0, 0.0, 0.0)))
        await peer.expect(), await peer.expect()
        peer.send("ok", "o")  # the M400's ok loses a byte on the way back
        # The controller is talking, so at the deadline the driver asks where it is.
        assert await peer.expect() == frame(6, "M114")
        assert clock.get().now() - start == pytest.approx(3.8, abs=1e-6)
        peer.send(position(100.0, 0.0, 30.0, 0.0), "ok")
        assert await peer.expect() == frame(7, "M114")  # the move's own confirmation
        peer.send(position(100.0, 0.0, 30.0, 0.0), "ok")
        await moving
        assert marlin.homed and marlin._link.syncs == 1  # noqa: SLF001

        # Acknowledged, then silent: the probe goes unanswered too, and the move fails.
        start = clock.get().now()
        moving = asyncio.ensure_future(marlin.move_to(Pose(0.0, 0.0, 0.0)))
        await peer.expect(), await peer.expect()
        peer.send("ok")
        assert await peer.expect() == frame(10, "M114")
        with pytest.raises(MarlinTimeout, match="'M400' within 5.8 s"):
            await moving
        assert clock.get().now() - start == pytest.approx(3.8 + 2.0, abs=1e-6)
        await marlin.close()

    run_sim(main)


def test_busy_keepalives_extend_the_deadline(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        start = clock.get().now()
        moving = asyncio.ensure_future(marlin.move_to(Pose(100.0, 0.0, 0.0)))
        await peer.expect()
        peer.send("ok")
        await peer.expect()
        for _ in range(5):  # a slow controller that keeps saying so, for 10 s
            await asyncio.sleep(2.0)
            peer.send("echo:busy: processing")
        peer.send("ok")
        assert await peer.expect() == frame(6, "M114")
        peer.send(position(100.0, 0.0, 30.0, 0.0), "ok")
        await moving
        assert clock.get().now() - start == pytest.approx(10.0, abs=1e-6)
        assert marlin.homed
        await marlin.close()

    run_sim(main)


def test_emergency_stop_jumps_the_queue(peer):
    async def main():
        marlin = await _opened(peer, r0_mm=0.0)
        moving = asyncio.ensure_future(marlin.move_to(Pose(100.0, 0.0, 0.0)))
        await peer.expect(), await peer.expect()
        await marlin.stop()
        assert await peer.expect() == b"M112"  # unnumbered, ahead of anything queued
        with pytest.raises(MarlinError, match="emergency stop"):
            await moving
        assert not marlin.homed
        with pytest.raises(NotHomedError):
            await marlin.move_to(Pose(10.0, 0.0, 0.0))
        await marlin.close()

    run_sim(main)
