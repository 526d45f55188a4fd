"""Height tracking: where the surface is now, from the heights the probe last found it at.

A touch-off map fitted at the start of a slide goes stale: the probe's tips drift in Z with
time (tens of µm an hour on a real bench), and a plane fitted to a few touch-offs misses a
bowed slide and the film's own thickness between them. Every sensed touchdown (current onset)
measures the height where the probe really touched, so each one is fed back here, and the next
touchdown starts from

    estimate(x, y) = base(x, y) + recent + near(x, y)

* ``base``: the touch-off map (or the nominal height) the tracker was started with;
* ``recent``: the mean of every residual ``z - base`` found so far, weighted by
  ``exp(-age / memory_s)`` (ages counted from the newest): the drift, which moves every
  height alike;
* ``near``: the residuals left after ``recent``, weighted by age and by
  ``exp(-d^2 / 2 length_mm^2)`` with distance, against a prior weight of ``prior``: the local
  shape the map misses (a bow, a thicker film), learned from the contacts around it.

It never extrapolates a slope from a few close points, so one odd film cannot tilt it. How far
it was off at recent touchdowns (``error_rms_mm``), and how little it knows near the next one
(``nearness``), set how wide that touchdown's search window must be.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Base = Callable[[float, float], float]  # (x, y) mm -> surface height mm


@dataclass(frozen=True)
class Touch:
    """A height where the probe found the surface: robot X, Y, Z (mm) at clock time ``t``,
    and how far above the base it was (``residual``, mm)."""

    x: float
    y: float
    z: float
    residual: float
    t: float


class HeightTracker:
    """A running estimate of the surface height, fed with sensed touch heights."""

    def __init__(self, base: Base, length_mm: float = 6.0, memory_s: float = 900.0,
                 prior: float = 0.5, keep: int = 400, errors: int = 12) -> None:
        if length_mm <= 0 or memory_s <= 0 or prior <= 0:
            raise ValueError("tracking length, memory and prior must be positive")
        self.base, self.length_mm, self.memory_s, self.prior = base, length_mm, memory_s, prior
        self.touches: deque[Touch] = deque(maxlen=keep)
        self.errors: deque[float] = deque(maxlen=errors)  # estimate misses at recent touches

    def restart(self, base: Base, expected_error_mm: float | None = None) -> None:
        """Start over on a new surface (a new map): forget every touch and miss. The misses to
        expect until touchdowns tell, when known (a fit's residual), seed the window."""
        self.base = base
        self.touches.clear()
        self.errors.clear()
        if expected_error_mm is not None:
            self.errors.append(expected_error_mm)

    def add(self, x: float, y: float, z: float, t: float, scored: bool = True) -> float:
        """Record a sensed height; return how far the estimate was off there (z - estimate).
        ``scored``: whether that miss says how good the estimate is (a touch-off's does not)."""
        miss = z - self.z_at(x, y)
        if scored:
            self.errors.append(miss)
        self.touches.append(Touch(x, y, z, z - self.base(x, y), t))
        return miss

    def z_at(self, x: float, y: float) -> float:
        """Estimated surface height (mm) at (x, y), as of the newest touch."""
        return self._estimate(x, y)[0]

    def nearness(self, x: float, y: float) -> float:
        """How much of the estimate at (x, y) rests on touches near it: 0 (none) to 1."""
        return self._estimate(x, y)[1]

    def _estimate(self, x: float, y: float) -> tuple[float, float]:
        base = self.base(x, y)
        if not self.touches:
            return base, 0.0
        p = np.array([(c.x, c.y, c.residual, c.t) for c in self.touches])
        residual = p[:, 2]
        fresh = self._freshness()
        recent = float(fresh @ residual / fresh.sum())
        d2 = (p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2
        w = fresh * np.exp(-d2 / (2 * self.length_mm**2))
        share = float(w.sum() / (self.prior + w.sum()))
        near = float(w @ (residual - recent) / (self.prior + w.sum()))
        return base + recent + near, share

    def _freshness(self) -> np.ndarray:
        """Each touch's weight by age; ages count from the newest touch, so that after a pause
        the last heights still lead."""
        t = np.array([c.t for c in self.touches])
        return np.exp(-(t.max() - t) / self.memory_s)

    def level(self) -> float | None:
        """The recent mean height found, wherever it was (None before any): where a new slide
        of the same nominal height is to be looked for, drift included."""
        if not self.touches:
            return None
        fresh = self._freshness()
        return float(fresh @ np.array([c.z for c in self.touches]) / fresh.sum())

    def missed(self, window_mm: float) -> None:
        """A touchdown found no surface within ``window_mm`` of the estimate: score a miss of
        twice that, so that the next windows widen (a stale estimate recovers)."""
        self.errors.append(2.0 * window_mm)

    @property
    def error_rms_mm(self) -> float | None:
        """RMS of the estimate's misses at recent touches (None before any)."""
        if not self.errors:
            return None
        return math.sqrt(sum(e * e for e in self.errors) / len(self.errors))

    def window(self, x: float, y: float, least_mm: float, most_mm: float,
               sigmas: float = 3.0) -> float:
        """How far above (and below) the estimate at (x, y) a sensed touchdown should search:
        ``sigmas`` recent misses, at least ``least_mm``, and up to ``least_mm`` more where no
        touch is near (the misses were mostly made near earlier touches); at most
        ``most_mm``, which is also the answer before anything is known."""
        rms = self.error_rms_mm
        if rms is None:
            return most_mm
        wide = max(sigmas * rms, least_mm) + (1.0 - self.nearness(x, y)) * least_mm
        return min(wide, most_mm)
