"""An LED board that boots when it is plugged in (an Uno resets on open and on a reconnect):
the driver waits for its READY line, through the real pty, in simulated time."""

from __future__ import annotations

import math

import pytest

from labflow import clock
from labflow.serialio import LineError
from labflow_leds.board import LedBoard


def test_a_board_that_takes_2_5_s_to_boot_opens(run_lab):
    async def body(lab):
        t0 = clock.get().now()
        board = LedBoard(lab.addresses["leds"], settle_s=0)
        await board.open()
        opened = clock.get().now() - t0
        await board.set(2, 1.0)
        lit = list(lab.leds.lit)
        await board.line.close()
        return opened, board.channels, lit

    opened, channels, lit = run_lab(body, leds={"boot_s": 2.5})
    assert 2.5 <= opened < 3.0 and channels == 4
    assert lit == [False, True, False, False]


def test_a_reconnect_waits_for_the_boot_again_and_restores_the_light(run_lab):
    async def body(lab):
        board = LedBoard(lab.addresses["leds"], settle_s=0)
        await board.open()
        await board.set(2, 1.0)
        unplugged = clock.get().now()
        lab.ports["leds"].unplug(1.0)  # the USB cable, out for a second: the board reboots
        state = await board.state()  # finds the link gone, reconnects, waits, restores
        back = clock.get().now()
        await board.line.close()
        return state, back - unplugged, board.resets

    state, back_after, resets = run_lab(body, leds={"boot_s": 2.5})
    assert resets == 1 and state[2] == (True, 255) and state[1] == (False, 255)
    assert back_after >= 1.0 + 2.5  # replugged after 1 s, then a whole boot


def test_a_board_that_never_gets_ready_fails_in_one_line_after_the_boot_time(run_lab):
    async def body(lab):
        t0 = clock.get().now()
        with pytest.raises(LineError) as info:
            await LedBoard(lab.addresses["leds"], boot_s=3.0).open()
        return str(info.value), clock.get().now() - t0

    message, failed_after = run_lab(body, leds={"boot_s": math.inf})
    assert message.startswith("led-board: ") and "\n" not in message
    assert "said nothing within its 3 s boot time (boot_s)" in message
    assert 3.0 <= failed_after < 3.5
