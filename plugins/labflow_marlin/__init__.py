"""Marlin motion over pyserial-asyncio: safe contact, surface finding, bench bring-up.

Modules: ``gcode`` (line format and replies), ``link`` (numbered, flow-controlled I/O with
resends and deadlines), ``driver`` (the ``marlin`` device), ``touchdown`` and ``surface``
(safe contact), ``commands`` and ``jog`` (``labflow motion``). See docs/motion.md.
"""

from __future__ import annotations

from labflow import hookimpl


@hookimpl
def labflow_register_devices() -> dict:
    from labflow_marlin.driver import Marlin

    return {"marlin": Marlin}


@hookimpl
def labflow_register_commands() -> dict:
    from labflow_marlin.commands import MotionCommand

    return {"motion": MotionCommand()}
