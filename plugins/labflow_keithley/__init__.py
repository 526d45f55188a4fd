"""Keithley 2400-series source meter over pyvisa.

Device ``keithley2400`` (:class:`labflow_keithley.driver.Keithley2400`): any VISA resource,
point-by-point or buffered I-V sweeps, overflow and compliance flags, and a make-safe that ramps
to 0 V before turning the output off. See docs/instruments.md.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_devices() -> dict[str, Any]:
    from labflow_keithley.driver import Keithley2400

    return {"keithley2400": Keithley2400}
