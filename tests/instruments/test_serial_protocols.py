"""The LED board and gauge drivers' lines, exactly, against scripted pty peers (no simulator)."""

from __future__ import annotations

import math

import pytest

from labflow import clock as clocks
from labflow.serialio import LineError
from labflow_leds.board import LedBoard, duty


class Board:
    """Just enough firmware to answer: four channels, OK to every well-formed command."""

    def __init__(self) -> None:
        self.garble_next = 0  # answer this many commands as if they arrived corrupted

    def __call__(self, line: str) -> str:
        if line == "ID?":
            return "ID LABFLOW-LEDS 1.0 CHANNELS 4"
        if line == "STATE?":
            return "STATE 1:ON:255 2:ON:128 3:OFF:255 4:OFF:255"
        if self.garble_next:
            self.garble_next -= 1
            return "ERR 1 UNKNOWN COMMAND"
        return "OK"


def sim_run(main):
    return clocks.SimClock(math.inf).run(main)


def test_switching_lines_and_the_settle_wait(scripted_pty):
    peer = scripted_pty(Board())

    async def main():
        clock = clocks.get()
        async with LedBoard(peer.port, settle_s=1.5, decay_s=2.0) as leds:
            t0 = clock.now()
            await leds.set_all(1.0)
            settled = clock.now() - t0
            await leds.set(2, 0.5)
            await leds.set_many({3: 0.0, 4: 0.25})
            await leds.off()
            t1 = clock.now()
            await clock.sleep(0.5)  # e.g. the lift and part of the next move
            waited = await leds.wait_dark()
            dark_at = clock.now() - t1
            state = await leds.state()
        return settled, waited, dark_at, state, leds.channels

    settled, waited, dark_at, state, channels = sim_run(main)
    assert peer.lines == [
        "ID?",
        "OFF ALL",
        "LEVEL ALL 255",
        "ON ALL",
        "LEVEL 2 128",
        "ON 2",
        "OFF 3",
        "LEVEL 4 64",
        "ON 4",
        "OFF ALL",
        "STATE?",
        "OFF ALL",  # close() leaves the board dark
    ]
    assert channels == 4
    assert settled == pytest.approx(1.5)
    assert waited == pytest.approx(1.5) and dark_at == pytest.approx(2.0)
    assert state[2] == (True, 128) and state[3] == (False, 255)


def test_the_settle_waited_apart_and_a_query_sent_early(scripted_pty):
    """``set_all(level, settle=False)`` switches at once; ``wait_lit`` then waits what is
    left of the settle (less ``early_s``), and nothing for a switch that changed nothing;
    ``wait_dark(early_s)`` likewise for the decay."""
    peer = scripted_pty(Board())

    async def main():
        clock = clocks.get()
        async with LedBoard(peer.port, settle_s=1.0, decay_s=1.0) as leds:
            t0 = clock.now()
            await leds.set_all(1.0, settle=False)
            switched = clock.now() - t0
            await clock.sleep(0.4)  # e.g. the dark readings coming back
            waited = await leds.wait_lit(early_s=0.03)
            lit_at = clock.now() - t0
            await leds.set_all(1.0)  # changes nothing: waits only the settle's last 0.03 s
            again = clock.now() - t0 - lit_at
            await leds.off()
            t1 = clock.now()
            dark = await leds.wait_dark(early_s=0.03)
            return switched, waited, lit_at, again, dark, clock.now() - t1

    switched, waited, lit_at, again, dark, dark_at = sim_run(main)
    assert switched == pytest.approx(0.0) and waited == pytest.approx(0.57)
    assert lit_at == pytest.approx(0.97) and again == pytest.approx(0.03)
    assert dark == pytest.approx(0.97) and dark_at == pytest.approx(0.97)


def test_a_garbled_command_is_sent_again(scripted_pty):
    board = Board()
    peer = scripted_pty(board)

    async def main():
        async with LedBoard(peer.port, settle_s=0) as leds:
            board.garble_next = 1
            await leds.set(1, 1.0)
            return leds.line.recovered

    recovered = sim_run(main)
    assert peer.lines[2:5] == ["LEVEL 1 255", "LEVEL 1 255", "ON 1"]
    assert recovered == 1


def test_a_board_that_keeps_refusing_fails_clearly(scripted_pty):
    board = Board()
    peer = scripted_pty(board)

    async def main():
        async with LedBoard(peer.port, settle_s=0, retries=1) as leds:
            board.garble_next = 2
            await leds.set(1, 1.0)

    with pytest.raises(LineError, match=r"'LEVEL 1 255': unexpected reply .* \(2 tries\)"):
        sim_run(main)


def test_bad_channels_and_levels_never_reach_the_wire(scripted_pty):
    peer = scripted_pty(Board())

    async def main():
        async with LedBoard(peer.port) as leds:
            with pytest.raises(ValueError, match="channel 5 does not exist"):
                await leds.set(5, 1.0)
            with pytest.raises(ValueError, match="outside"):
                await leds.set(1, 1.5)

    sim_run(main)
    assert peer.lines == ["ID?", "OFF ALL", "OFF ALL"]
    assert duty(0.5) == 128 and duty(0.0) == 0


def test_a_missing_port_is_one_line():
    from labflow.errors import UsageError

    async def main():
        await LedBoard("/dev/does-not-exist-labflow").open()

    with pytest.raises(UsageError, match="led-board: cannot open /dev/does-not-exist-labflow"):
        sim_run(main)


def test_gauge_scan_and_height_lines(scripted_pty):
    from labflow_profilometer.gauge import Gauge

    def gauge(line: str) -> str:
        if line == "ID?":
            return "ID LABFLOW-GAUGE 1.0 RANGE 1.000 STROKE 12.000"
        if line.startswith("SPEED "):
            return "OK"
        if line == "H?":
            return "H NC"
        if line == "SCAN 2.000 5":
            return "SCAN 5 0.50000,0.51000,OR,0.52000,0.50000"
        return "ERR 1 UNKNOWN COMMAND"

    peer = scripted_pty(gauge)

    async def main():
        async with Gauge(peer.port, scan_speed_mm_s=4) as g:
            s, h = await g.scan(2.0, 5)
            free = await g.height()
            with pytest.raises(ValueError, match="exceeds the 12 mm stroke"):
                await g.scan(13.0, 5)
        return s, h, free

    s, h, free = sim_run(main)
    assert peer.lines == ["ID?", "SPEED 4.000", "SCAN 2.000 5", "H?"]
    assert s.tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert h[[0, 1, 3, 4]].tolist() == [0.5, 0.51, 0.52, 0.5] and math.isnan(h[2])
    assert math.isnan(free)


def test_a_booting_gauge_is_waited_for_and_its_ready_line_is_no_reply(scripted_pty):
    from labflow_profilometer.gauge import Gauge

    heard = []

    def booting(line: str) -> str | None:
        heard.append(line)
        if len(heard) <= 2:
            return None  # in its bootloader: deaf
        if len(heard) == 3:
            return "READY LABFLOW-GAUGE 1.0"  # the sketch starts (and missed this ID?)
        return "ID LABFLOW-GAUGE 1.0 RANGE 1.000 STROKE 12.000" if line == "ID?" else "OK"

    peer = scripted_pty(booting)

    async def main():
        async with Gauge(peer.port) as g:
            return g.stroke_mm, g.line.recovered

    stroke, recovered = sim_run(main)
    assert peer.lines == ["ID?", "ID?", "ID?", "ID?", "SPEED 5.000"]
    assert stroke == 12.0 and recovered == 0
