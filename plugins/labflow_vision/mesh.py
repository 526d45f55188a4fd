"""The calibration mesh: a smooth correction of what the homography leaves, across the field.

After undistortion and a plane homography, a bench still shows a few hundredths of a mm of
structured mismatch (a bowed or tilted slide seen with parallax, a lens the polynomial model
does not quite fit, a gantry that is not perfectly square). The mesh interpolates the residual
vectors measured at the ~15 taught pairs across the whole field.

Why a thin-plate spline: it is the smoothest surface (least bending energy) through scattered
points, needs no grid and no shape parameter to tune, and contains an affine part, so with
few points it degrades gracefully into a plane. Its one knob, ``smoothing``, trades fitting
the pairs for ignoring their jogging noise (sigma ~0.05 mm); it is chosen by leave-one-out
cross-validation, and "no mesh at all" is always one of the candidates, so a mesh is only kept
when held-out pairs say it helps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

# Candidate smoothings, in the spline's own units (mm^2 log mm for lengths in mm).
SMOOTHINGS: tuple[float, ...] = (0.0, 0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)
MIN_PAIRS = 8  # below this a mesh is never fitted: too few held-out checks to trust it


class ResidualMesh:
    """A thin-plate-spline correction: ``xy + mesh(xy)`` is the corrected position (mm)."""

    def __init__(self, points: np.ndarray, residuals: np.ndarray, smoothing: float) -> None:
        from scipy.interpolate import RBFInterpolator

        self.points = np.asarray(points, float)
        self.residuals = np.asarray(residuals, float)
        self.smoothing = float(smoothing)
        self._rbf = RBFInterpolator(self.points, self.residuals, kernel="thin_plate_spline",
                                    smoothing=self.smoothing, degree=1)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)
        flat = xy.reshape(-1, 2)
        return self._rbf(flat).reshape(xy.shape) if len(flat) else np.zeros_like(xy)

    def invert(self, target: np.ndarray, iterations: int = 6) -> np.ndarray:
        """The ``xy`` with ``xy + mesh(xy) = target``; the field is small and smooth, so a
        fixed-point iteration converges in a few steps."""
        target = np.asarray(target, float)
        xy = target.copy()
        for _ in range(iterations):
            xy = target - self(xy)
        return xy


Fit = Callable[[np.ndarray, np.ndarray, float | None], Callable[[np.ndarray], np.ndarray]]


def loo_errors(src: np.ndarray, dst: np.ndarray, fit: Fit, smoothing: float | None
               ) -> np.ndarray:
    """(n, 2) errors at each pair when it is left out of the fit."""
    n = len(src)
    errors = np.empty((n, 2))
    for i in range(n):
        keep = np.arange(n) != i
        predict = fit(src[keep], dst[keep], smoothing)
        errors[i] = predict(src[i:i + 1])[0] - dst[i]
    return errors


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(errors) ** 2, axis=-1))))


def choose_smoothing(src: np.ndarray, dst: np.ndarray, fit: Fit,
                     candidates: Sequence[float] = SMOOTHINGS) -> float | None:
    """The candidate (None: no mesh) with the lowest leave-one-out RMS."""
    if len(src) < MIN_PAIRS:
        return None
    best, best_rms = None, rms(loo_errors(src, dst, fit, None))
    for s in candidates:
        r = rms(loo_errors(src, dst, fit, s))
        if r < best_rms * 0.95:  # a mesh must earn its place: 5 % better held out
            best, best_rms = s, r
    return best
