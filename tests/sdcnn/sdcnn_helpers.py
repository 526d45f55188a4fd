"""Small helpers for the pose-predictor tests."""

from __future__ import annotations

import numpy as np

MM_PER_PX = 0.117


def disc(radius_px: float, size: int = 200, centre: tuple[float, float] | None = None):
    """A binary disc mask."""
    c = centre or ((size - 1) / 2, (size - 1) / 2)
    ys, xs = np.mgrid[0:size, 0:size]
    return (xs - c[0]) ** 2 + (ys - c[1]) ** 2 <= radius_px**2
