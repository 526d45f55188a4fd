"""Generated planning graphs for the benchmark: films on a slide, k contact poses per film.

Ranges follow the simulated slide (issue 4): films 4-8 mm across at about 10 mm pitch, and the
poses a pose predictor would give: k per film within a few mm of its centre, at least 0.5 mm
apart, yaw in [0, 44] deg. The start is the robot's position just off the slide's corner.
"""

from __future__ import annotations

import numpy as np

from labflow_planners.graph import Graph

PITCH_MM = 10.0
ORIGIN_MM = (15.0, 15.0)  # first film centre; the start lies in [0, 10] mm x [0, 10] mm
YAW_MAX = 44.0
MIN_SEPARATION_MM = 0.5


def grid_shape(films: int) -> tuple[int, int]:
    """Rows x columns for a slide of ``films``: 5x7 for 35, 8x12 for 96, 16x24 for 384."""
    rows = int(np.floor(np.sqrt(films * 5 / 7)))
    while films % rows:
        rows -= 1
    return rows, films // rows


def grid_centres(rng: np.random.Generator, films: int, jitter_mm: float = 1.0) -> np.ndarray:
    rows, cols = grid_shape(films)
    r, c = np.divmod(np.arange(films), cols)
    centres = np.column_stack([c, r]) * PITCH_MM + np.asarray(ORIGIN_MM)
    return centres + rng.normal(0.0, jitter_mm, centres.shape)


def scattered_centres(rng: np.random.Generator, films: int, spacing_mm: float = 8.0) -> np.ndarray:
    """Film centres thrown at random over the same slide area, no two closer than spacing."""
    rows, cols = grid_shape(films)
    lo = np.asarray(ORIGIN_MM) - PITCH_MM / 2
    hi = lo + np.array([cols, rows]) * PITCH_MM
    centres: list[np.ndarray] = []
    while len(centres) < films:
        p = rng.uniform(lo, hi)
        if all(np.hypot(*(p - q)) >= spacing_mm for q in centres):
            centres.append(p)
    return np.array(centres)


def film_poses(rng: np.random.Generator, centre: np.ndarray, k: int) -> np.ndarray:
    """k poses within a quarter of a 4-8 mm film's diameter of its centre, spaced 0.5 mm."""
    radius = rng.uniform(4.0, 8.0) / 4.0
    poses: list[np.ndarray] = []
    while len(poses) < k:
        r, a = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        xy = centre + r * np.array([np.cos(a), np.sin(a)])
        if all(np.hypot(*(xy - q[:2])) >= MIN_SEPARATION_MM for q in poses):
            poses.append(np.array([xy[0], xy[1], rng.uniform(0.0, YAW_MAX)]))
    return np.array(poses)


def make_graph(seed: int, films: int = 35, k: int = 3, layout: str = "grid") -> Graph:
    """One reproducible graph: ``layout`` is "grid" (jittered slide) or "scattered"."""
    rng = np.random.default_rng(seed)
    if layout == "grid":
        centres = grid_centres(rng, films)
    elif layout == "scattered":
        centres = scattered_centres(rng, films)
    else:
        raise ValueError(f"unknown layout '{layout}'")
    nodes = np.vstack([film_poses(rng, c, k) for c in centres])
    start = np.array([*rng.uniform(0.0, 10.0, 2), rng.uniform(0.0, YAW_MAX)])
    return Graph(start, nodes)
