"""The profilometer head: a stylus gauge on the probe head, on a pseudo-terminal.

The stylus sits at the head's contact point. Its free tip hangs ``extension_mm`` below the
probe tips' plane and is pushed up by whatever it rests on, over a travel of ``range_mm``.
A reading is that deflection in mm: 0 with the stylus hanging free, ``range_mm`` at the top of
its travel. The gauge's own stroke drives the stylus along the contact line (the head's yaw
direction), centred on the contact point, for a scan.

Protocol: ASCII lines ending in ``\\n`` (``\\r\\n`` accepted), case-insensitive::

    ID?               -> ID LABFLOW-GAUGE 1.0 RANGE 1.000 STROKE 12.000
    H?                -> H 0.31234       (mm) | H NC (touching nothing) | H OR (over range)
    SCAN <len> <n>    -> SCAN <n> h1,h2,...   n readings over len mm, each as H? gives them
    SPEED <mm/s>      -> OK                   stroke speed of a scan (boot: 1 mm/s)
    SPEED?            -> SPEED 1.000
    errors            -> ERR 1 UNKNOWN COMMAND | ERR 2 BAD ARGUMENT

A reading takes ``sample_s``; a scan takes len / speed plus one reading time. The head should
stand still during a scan (the scan's points are placed where the head was when it began).
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow_sim.gantry import Gantry
from labflow_sim.wire import LineDevice


class GaugeConfig(BaseModel):
    """The ``profilometer`` section of the simulator config."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    range_mm: float = Field(1.0, gt=0, description="stylus travel")
    extension_mm: float = Field(0.5, ge=0, description="free stylus tip below the probe tips")
    stroke_mm: float = Field(12.0, gt=0, description="longest scan")
    max_points: int = Field(2000, ge=2)
    sample_s: float = Field(0.05, gt=0, description="time of one reading")
    noise_um: float = Field(0.2, ge=0, description="reading noise (sigma)")


class Gauge(LineDevice):
    """The gauge's firmware."""

    def __init__(self, config: GaugeConfig, gantry: Gantry, write: Any, seed: int) -> None:
        super().__init__(write)
        self.config = config
        self.gantry = gantry
        self.rng = np.random.default_rng([seed, 0x6A06E])
        self.speed = 1.0

    def start(self) -> None:
        self.speed = 1.0
        self.start_serving()

    def unplugged(self) -> None:
        self.stop_serving()

    def deflection(self, pts: np.ndarray) -> np.ndarray:
        """Stylus deflection (mm) with its tip over each point (..., 2), before noise."""
        z = self.gantry.position()[2]
        return self.gantry.surface_at(pts) - (z - self.config.extension_mm)

    def _format(self, d: np.ndarray) -> list[str]:
        noisy = d + self.rng.normal(0.0, 1e-3 * self.config.noise_um, np.shape(d))
        return ["NC" if v < 0 else "OR" if v > self.config.range_mm else f"{v:.5f}"
                for v in np.atleast_1d(noisy)]

    async def handle(self, text: str) -> None:
        words = text.strip().upper().split()
        cfg = self.config
        if words == ["ID?"]:
            self.write(f"ID LABFLOW-GAUGE 1.0 RANGE {cfg.range_mm:.3f} STROKE {cfg.stroke_mm:.3f}")
        elif words == ["SPEED?"]:
            self.write(f"SPEED {self.speed:.3f}")
        elif words == ["H?"]:
            await asyncio.sleep(cfg.sample_s)
            pose = self.gantry.probe().pose
            self.write("H " + self._format(self.deflection(np.array([pose.x, pose.y])))[0])
        elif words and words[0] == "SPEED" and len(words) == 2:
            value = _number(words[1])
            if value is None or not 0.01 <= value <= 20.0:
                self.write("ERR 2 BAD ARGUMENT")
            else:
                self.speed = value
                self.write("OK")
        elif words and words[0] == "SCAN" and len(words) == 3:
            length, n = _number(words[1]), _number(words[2])
            if (length is None or n is None or not 0 < length <= cfg.stroke_mm
                    or n != int(n) or not 2 <= n <= cfg.max_points):
                self.write("ERR 2 BAD ARGUMENT")
                return
            pose = self.gantry.probe().pose
            a, b = pose.endpoints(length)
            pts = a + np.linspace(0.0, 1.0, int(n))[:, None] * (b - a)
            heights = self.deflection(pts)
            await asyncio.sleep(length / self.speed + cfg.sample_s)
            self.write(f"SCAN {int(n)} " + ",".join(self._format(heights)))
        else:
            self.write("ERR 1 UNKNOWN COMMAND")


def _number(word: str) -> float | None:
    try:
        value = float(word)
    except ValueError:
        return None
    return value if math.isfinite(value) else None
