"""A perceptually ordered colour map for float maps, with NaN drawn transparent."""

from __future__ import annotations

import numpy as np

# Five stops of the viridis map (dark blue, blue, teal, green, yellow), linearly interpolated.
_STOPS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float
)


def colourise(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGBA uint8 of ``values`` mapped from ``lo`` (dark) to ``hi`` (bright); NaN: alpha 0."""
    v = np.asarray(values, dtype=float)
    if not hi > lo:
        raise ValueError(f"colour range must increase, got {lo}..{hi}")
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.0) * (len(_STOPS) - 1)
    i = np.minimum(t.astype(int), len(_STOPS) - 2)
    frac = (t - i)[..., None]
    rgb = _STOPS[i] * (1 - frac) + _STOPS[i + 1] * frac
    alpha = np.where(np.isfinite(v), 255, 0)[..., None]
    return np.concatenate([np.round(rgb), alpha], axis=-1).astype(np.uint8)
