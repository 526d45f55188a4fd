"""Maps of contact values over a film's mask: Gaussian interpolation, or a Gaussian process
fitted to the contacts as line averages.

A contact's value is the average along its segment (a four-point probe reads the line between
its tips), so each map cell weighs a value by its distance to that contact's *segment*, not to
the segment's midpoint: w_i = exp(-d_i^2 / (2 sigma^2)), and the cell holds sum(w_i v_i) /
sum(w_i). The weights are normalised per cell in log space, so far from every contact a cell
tends to the nearest contact's value instead of dividing zero by zero.

:func:`line_average_map` treats each value as what it is, the mean of the field along its
segment, and returns the posterior mean of a Gaussian process (squared-exponential kernel of
``length_mm``, constant mean: the values' mean) given those line averages. It can put a
gradient's high side beyond the contacts, where interpolation stops at the highest contact.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame, Pose, point_segment_distance

APPROX_MM_PER_PX = 0.05
_EDGE_MM = 0.5  # a valid contact keeps this far from the edge


def region_raster(region: Any, mm_per_px: float | None = None) -> tuple[np.ndarray, PixelFrame]:
    """A film region as a boolean mask and its frame, at ``mm_per_px`` (None: the region's own).

    Takes a mask region (``.mask`` and ``.frame``) or a polygon (``.vertices`` and
    ``.contains``); anything else is a ``TypeError``.
    """
    if hasattr(region, "mask") and hasattr(region, "frame"):
        mask, frame = np.asarray(region.mask, bool), region.frame
        if mm_per_px is None or math.isclose(mm_per_px, frame.mm_per_px, rel_tol=1e-6):
            return mask, frame
        return _resample(mask, frame, mm_per_px)
    if hasattr(region, "vertices") and hasattr(region, "contains"):
        v = np.asarray(region.vertices, float)
        return _raster(v.min(axis=0), v.max(axis=0), mm_per_px or 0.1, region.contains)
    raise TypeError(f"cannot map over a {type(region).__name__}: it has no mask or polygon")


def approximate_region(centroid: tuple[float, float], poses: list[Pose],
                       metadata: dict[str, Any], probe_mm: float = 4.5) -> MaskRegion:
    """A disc around ``centroid`` holding every given contact (plus the edge clearance) and
    the segmenter's equivalent diameter when known: for a film whose outline is not known."""
    c = np.asarray(centroid, float)
    radius = 0.5 * float(metadata.get("equivalent_diameter_mm") or 0.0)
    for pose in poses:
        for end in pose.endpoints(probe_mm):
            radius = max(radius, float(np.linalg.norm(end - c)) + _EDGE_MM)
    radius = max(radius, 0.5 * probe_mm + _EDGE_MM)
    step = APPROX_MM_PER_PX
    n = int(math.ceil(radius / step)) + 1
    offsets = np.arange(-n, n + 1) * step
    xx, yy = np.meshgrid(offsets, offsets)
    origin = (float(c[0] - n * step), float(c[1] - n * step))
    return MaskRegion(np.hypot(xx, yy) <= radius, PixelFrame(origin, step))


def _raster(lo: np.ndarray, hi: np.ndarray, step: float, inside: Any
            ) -> tuple[np.ndarray, PixelFrame]:
    """Cells of ``step`` mm covering the box lo..hi, each true where ``inside(centre)`` is."""
    w, h = (max(1, int(math.ceil(float(n)))) for n in (hi - lo) / step)
    frame = PixelFrame((float(lo[0]) + step / 2, float(lo[1]) + step / 2), step)
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    centres = frame.to_mm(np.stack([jj, ii], axis=-1))
    return np.asarray(inside(centres), bool).reshape(h, w), frame


def _resample(mask: np.ndarray, frame: PixelFrame, step: float) -> tuple[np.ndarray, PixelFrame]:
    """The mask's film pixels on a grid of ``step`` mm (nearest source pixel)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return mask, frame
    lo = frame.to_mm(np.array([xs.min() - 0.5, ys.min() - 0.5]))
    hi = frame.to_mm(np.array([xs.max() + 0.5, ys.max() + 0.5]))
    h, w = mask.shape

    def inside(pts: np.ndarray) -> np.ndarray:
        px = np.rint(frame.to_px(pts)).astype(int)
        ok = (px[..., 0] >= 0) & (px[..., 0] < w) & (px[..., 1] >= 0) & (px[..., 1] < h)
        out = np.zeros(pts.shape[:-1], bool)
        out[ok] = mask[px[..., 1][ok], px[..., 0][ok]]
        return out

    return _raster(lo, hi, step, inside)


def gaussian_map(
    mask: np.ndarray,
    frame: PixelFrame,
    segments: np.ndarray,
    values: np.ndarray,
    sigma_mm: float,
) -> np.ndarray:
    """Interpolate ``values`` at contact ``segments`` ((n, 2, 2): ends in mm) over ``mask``.

    Returns a float32 array shaped like ``mask``: NaN outside it, and everywhere when there is
    no value to spread.
    """
    out = np.full(mask.shape, np.nan, np.float32)
    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    vals = np.asarray(values, float).reshape(-1)
    if len(vals) != len(seg):
        raise ValueError(f"{len(seg)} segments but {len(vals)} values")
    keep = np.isfinite(vals)
    seg, vals = seg[keep], vals[keep]
    if sigma_mm <= 0:
        raise ValueError("the Gaussian kernel width must be > 0 mm")
    ii, jj = np.nonzero(mask)
    if len(vals) == 0 or len(ii) == 0:
        return out
    pts = frame.to_mm(np.column_stack([jj, ii]))[:, None, :]  # (cells, 1, 2)
    d = point_segment_distance(pts, seg[None, :, 0], seg[None, :, 1])  # (cells, n)
    logw = -0.5 * (d / sigma_mm) ** 2
    w = np.exp(logw - logw.max(axis=1, keepdims=True))
    out[ii, jj] = (w @ vals) / w.sum(axis=1)
    return out


LINE_POINTS = 9  # quadrature points along a segment for its line average


def line_average_map(
    mask: np.ndarray,
    frame: PixelFrame,
    segments: np.ndarray,
    values: np.ndarray,
    length_mm: float,
    nugget: float = 1e-3,
) -> np.ndarray:
    """The Gaussian-process posterior mean over ``mask`` given ``values`` as averages along
    ``segments`` ((n, 2, 2): ends in mm); ``nugget`` is the measurement noise's variance over
    the field's (prior) variance. NaN outside the mask, and everywhere with no value."""
    out = np.full(mask.shape, np.nan, np.float32)
    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    vals = np.asarray(values, float).reshape(-1)
    if len(vals) != len(seg):
        raise ValueError(f"{len(seg)} segments but {len(vals)} values")
    if length_mm <= 0:
        raise ValueError("the Gaussian process length scale must be > 0 mm")
    if nugget <= 0:
        raise ValueError("the Gaussian process nugget must be > 0")
    keep = np.isfinite(vals)
    seg, vals = seg[keep], vals[keep]
    ii, jj = np.nonzero(mask)
    if len(vals) == 0 or len(ii) == 0:
        return out
    n, q = len(seg), LINE_POINTS
    t = (np.arange(q) + 0.5) / q
    along = (seg[:, None, 0] + t[None, :, None] * (seg[:, 1] - seg[:, 0])[:, None, :])
    along = along.reshape(n * q, 2)
    cells = frame.to_mm(np.column_stack([jj, ii]).astype(float))
    k_lines = _kernel(along, along, length_mm).reshape(n, q, n, q).mean(axis=(1, 3))
    k_cells = _kernel(cells, along, length_mm).reshape(len(cells), n, q).mean(axis=2)
    mean = float(vals.mean())
    weights = np.linalg.solve(k_lines + nugget * np.eye(n), vals - mean)
    out[ii, jj] = mean + k_cells @ weights
    return out


def _kernel(a: np.ndarray, b: np.ndarray, length_mm: float) -> np.ndarray:
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1)
    return np.exp(-0.5 * d2 / length_mm ** 2)
