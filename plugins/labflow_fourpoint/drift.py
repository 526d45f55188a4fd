"""The LEDs' intensity over a run, tracked from measurements alone: a reference contact.

The LED board has no photodiode, so the light is measured where it matters, on a film: the
first good contact of each slide is its reference, and every so many contacts the probe goes
back to it and takes a short lit sweep. Its photoconductance now against then is the
intensity now against then (the film itself does not change; the dark conductance does not
depend on the light, so the first visit's serves).

LEDs age while lit, so the intensity is tracked against the LEDs' lit time (which the effector
counts itself): samples relative to the run's first reference contact, and a line through the
latest of them extrapolates to each contact as it is measured. A slide's first reference is
measured at the intensity extrapolated then, which chains the slides: the LEDs do not age
while dark, between slides. Corrections are relative to the LEDs at the run's start (lit time
0), which the first two samples' line gives; the first reference already lit them a while.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from labflow.geometry import Pose
from labflow.protocols import Film


@dataclass(frozen=True)
class Reference:
    """A slide's reference contact: where, and its conductances at intensity 1."""

    film: Film
    pose: Pose
    g_dark_S: float
    g_ph_S: float  # as measured, over the intensity then

    def intensity(self, g_lit_S: float) -> float:
        """The intensity a lit conductance re-measured here means."""
        return (g_lit_S - self.g_dark_S) / self.g_ph_S


class LedDrift:
    """Samples of (lit seconds, intensity relative to the run's first reference).

    :meth:`relative` extrapolates a line through the latest ``window`` of them (no slope from
    one sample, 1.0 before any); :meth:`at` is that relative to the run's start.
    """

    def __init__(self, window: int = 8) -> None:
        self.samples: deque[tuple[float, float]] = deque(maxlen=window)
        self.origin = 1.0  # the intensity at lit time 0, in the samples' terms, once known
        self._origin_known = False

    def add(self, lit_s: float, intensity: float) -> None:
        if math.isfinite(intensity) and intensity > 0:
            self.samples.append((float(lit_s), float(intensity)))
            if not self._origin_known and len(self.samples) >= 2:
                self.origin, self._origin_known = self.relative(0.0), True

    def at(self, lit_s: float) -> float:
        """The intensity at lit time ``lit_s`` relative to the run's start."""
        return self.relative(lit_s) / self.origin

    def relative(self, lit_s: float) -> float:
        """The intensity at lit time ``lit_s`` relative to the run's first reference."""
        if not self.samples:
            return 1.0
        t, y = (np.array(v, float) for v in zip(*self.samples, strict=True))
        if len(t) < 2 or np.ptp(t) <= 0:
            return float(y[-1])
        slope, offset = np.polyfit(t, y, 1)
        return float(slope * lit_s + offset)
