"""Arduino LED relay board over serial.

Device ``led-board`` (:class:`labflow_leds.board.LedBoard`): on/off and level per channel, a
settle wait after switching on, and a decay the caller can overlap with other work. The
board's firmware is ``firmware/leds/leds.ino``. ``labflow.serialio.SerialLine`` is the
request/reply serial layer shared with the profilometer gauge.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_devices() -> dict[str, Any]:
    from labflow_leds.board import LedBoard

    return {"led-board": LedBoard}
