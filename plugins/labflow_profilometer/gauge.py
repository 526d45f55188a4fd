"""The ``profilometer-gauge`` device: a stylus gauge on the probe head, over serial.

Line protocol (docs/simulator.md; the simulator's gauge speaks it)::

    ID?               -> ID LABFLOW-GAUGE 1.0 RANGE 1.000 STROKE 12.000
    H?                -> H 0.31234  (mm of stylus deflection) | H NC (touching nothing)
                         | H OR (over range)
    SCAN <len> <n>    -> SCAN <n> h1,h2,...   n readings over len mm along the head's yaw,
                                              centred on the contact point
    SPEED <mm/s>      -> OK
    SPEED?            -> SPEED 1.000
    (errors)          -> ERR 1 UNKNOWN COMMAND | ERR 2 BAD ARGUMENT

A deflection is how far the surface under the stylus pushes it up: 0 hanging free, ``RANGE``
at the top of its travel. ``NC`` and ``OR`` readings become NaN.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.serialio import SerialLine

_ID = re.compile(r"ID\s+(\S+)\s+(\S+)\s+RANGE\s+([\d.]+)\s+STROKE\s+([\d.]+)", re.I)


class GaugeParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="serial port, e.g. /dev/ttyUSB0 or the simulator's pty")
    baudrate: int = Field(115200, gt=0)
    scan_speed_mm_s: float = Field(5.0, ge=0.01, le=20, description="stylus stroke speed")
    timeout_s: float = Field(1.0, gt=0, description="for a reply, beyond a scan's own time")
    retries: int = Field(2, ge=0, le=10)
    boot_s: float = Field(3.0, ge=0, le=60, description="longest boot after the port opens or "
                          "reconnects; 0: never booting")


def reading(word: str) -> float:
    """One reading in mm; NaN for NC (nothing touched) and OR (over range)."""
    if word.upper() in ("NC", "OR"):
        return math.nan
    value = float(word)
    if not math.isfinite(value):
        raise ValueError(word)
    return value


class Gauge:
    Params = GaugeParams

    def __init__(self, port: str, **params: Any) -> None:
        self.p = GaugeParams(port=port, **params)
        self.line = SerialLine(self.p.port, "profilometer-gauge", self.p.baudrate,
                               self.p.timeout_s, self.p.retries, boot_s=self.p.boot_s)
        self.line.on_reconnect = self._apply_speed  # a reset gauge forgets its speed
        self.range_mm = self.stroke_mm = 0.0
        self.firmware = ""

    @staticmethod
    def estimate_scan_s(params: GaugeParams, length_mm: float) -> float:
        """Modelled seconds for a stroke of ``length_mm`` (for dry runs)."""
        return length_mm / params.scan_speed_mm_s

    async def open(self) -> None:
        await self.line.open()
        reply = await self.line.request("ID?", accept=lambda r: bool(_ID.fullmatch(r)))
        m = _ID.fullmatch(reply)
        assert m is not None
        self.firmware = f"{m.group(1)} {m.group(2)}"
        self.range_mm, self.stroke_mm = float(m.group(3)), float(m.group(4))
        await self._apply_speed()

    async def _apply_speed(self) -> None:
        await self.line.request(
            f"SPEED {self.p.scan_speed_mm_s:.3f}", accept=lambda r: r.upper() == "OK"
        )

    async def close(self) -> None:
        await self.line.close()

    async def __aenter__(self) -> Gauge:
        await self.open()
        return self

    async def __aexit__(self, *_: Any) -> None:
        await self.close()

    async def height(self) -> float:
        """The stylus deflection at the contact point, mm (NaN if nothing is touched)."""
        reply = await self.line.request("H?", accept=_parses_height)
        return reading(reply.split()[1])

    async def scan(self, length_mm: float, points: int) -> tuple[np.ndarray, np.ndarray]:
        """(position along the stroke from its centre, deflection) in mm, ``points`` of each."""
        if not 0 < length_mm <= self.stroke_mm:
            raise ValueError(f"a scan of {length_mm:g} mm exceeds the {self.stroke_mm:g} mm stroke")
        if points < 2:
            raise ValueError("a scan needs two or more points")
        wait = length_mm / self.p.scan_speed_mm_s + self.p.timeout_s + 1.0
        reply = await self.line.request(
            f"SCAN {length_mm:.3f} {points:d}",
            accept=lambda r: _parses_scan(r, points),
            timeout_s=wait,
        )
        values = np.array([reading(w) for w in reply.split(None, 2)[2].split(",")])
        positions = np.linspace(-length_mm / 2, length_mm / 2, points)
        return positions, values


def _parses_height(reply: str) -> bool:
    words = reply.split()
    if len(words) != 2 or words[0].upper() != "H":
        return False
    try:
        reading(words[1])
    except ValueError:
        return False
    return True


def _parses_scan(reply: str, points: int) -> bool:
    """A whole, undamaged scan: the header, the count, and that many readings."""
    parts = reply.split(None, 2)
    if len(parts) != 3 or parts[0].upper() != "SCAN" or parts[1] != str(points):
        return False
    try:
        values = [reading(w) for w in parts[2].split(",")]
    except ValueError:
        return False
    return len(values) == points
