"""The films' spatial fields, rasterised once onto one grid over the glass.

Point queries then cost one bilinear read each. Every field is computed from a film's exact
outline (``Outline.edge_distance``), so a cell is film exactly when its centre is inside the
polygon that the truth region exposes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflow.geometry import PixelFrame, sample_bilinear
from labflow_sim.films import RANGES, FilmTruth

# How far beyond its edge a film's G_ph field is extended, so that bilinear reads at the very
# edge are not dragged down by the glass next to it.
_G_APRON_MM = 0.3
_MOTTLE_SCALES_MM = (0.08, 0.35)


@dataclass(eq=False)
class SlideMaps:
    """Rasters over the glass; cell (row i, col j) is centred at ``frame.to_mm([j, i])``."""

    frame: PixelFrame
    label: np.ndarray  # int16: 0 glass, i + 1 for films[i]
    owner: np.ndarray  # int16: like label, but also over the thin apron just outside a film
    edge_mm: np.ndarray  # float32: radial distance to the film's edge, > 0 inside, -inf far
    thickness_um: np.ndarray  # float32: 0 on glass
    g_ph_s: np.ndarray  # float32: film G_ph (also in a thin apron outside; mask with label)
    pinholes: np.ndarray  # float32: pinhole coverage 0..1 (appearance)
    degraded: np.ndarray  # float32: degradation weight 0..1 (appearance)
    mottle: np.ndarray  # float32: zero-mean, unit-std film texture (appearance)

    @property
    def shape(self) -> tuple[int, int]:
        return self.label.shape

    def cell_centers(self, rows: slice, cols: slice) -> np.ndarray:
        """(h, w, 2) mm coordinates of a window's cell centres."""
        j = np.arange(cols.start, cols.stop)
        i = np.arange(rows.start, rows.stop)
        jj, ii = np.meshgrid(j, i)
        return self.frame.to_mm(np.stack([jj, ii], axis=-1))

    def window(self, center: np.ndarray, reach: float) -> tuple[slice, slice]:
        """Rows and columns of the cells within ``reach`` mm (a square) of ``center``."""
        lo = np.floor(self.frame.to_px(center - reach)).astype(int)
        hi = np.ceil(self.frame.to_px(center + reach)).astype(int) + 1
        h, w = self.shape
        return slice(max(lo[1], 0), min(hi[1], h)), slice(max(lo[0], 0), min(hi[0], w))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _disc_weight(pts: np.ndarray, center: np.ndarray, radius: float, soft: float) -> np.ndarray:
    """1 inside a disc, 0 outside, with a smooth edge ``soft`` mm wide centred on the rim."""
    d = np.hypot(pts[..., 0] - center[0], pts[..., 1] - center[1])
    return _smoothstep((radius - d) / soft + 0.5)


def _defect_weight(rng: np.random.Generator, pts: np.ndarray, center: np.ndarray,
                   radius: float, irregular: bool) -> np.ndarray:
    """1 over a defect, 0 outside: a disc, or for a degraded patch a lobed blob that fits in it.

    Its radius only shrinks (down to 0.6 of the disc's), so the defect stays where it was
    placed, inside the film.
    """
    if not irregular:
        return _disc_weight(pts, center, radius, RANGES.defect_edge_mm)
    rel = pts - center
    phi = np.arctan2(rel[..., 1], rel[..., 0])
    lobes = sum(rng.uniform(0, 1) * np.cos(k * phi + rng.uniform(0, 2 * math.pi))
                for k in (2, 3, 5))
    r = radius * (0.8 + 0.2 * lobes / 3.0)
    d = np.hypot(rel[..., 0], rel[..., 1])
    return _smoothstep((r - d) / RANGES.defect_edge_mm + 0.5)


def variation(film: FilmTruth, pts: np.ndarray) -> np.ndarray:
    """The film's smooth spatial field: a sum of long-wavelength cosines (unnormalised)."""
    rel = pts - film.center
    kx, ky, phase, weight = film.modes.T
    arg = rel[..., 0, None] * kx + rel[..., 1, None] * ky + phase
    return (weight * np.cos(arg)).sum(-1)


def thickness(film: FilmTruth, edge: np.ndarray) -> np.ndarray:
    """Thickness (um) against distance from the edge: a taper, a plateau and a coffee ring."""
    t_edge = RANGES.thickness_um[0]
    tc, tr = film.center_thickness_um, film.ring_thickness_um
    e = np.maximum(edge, 0.0)
    base = t_edge + (tc - t_edge) * (1.0 - np.exp(-e / RANGES.edge_taper_mm))
    ring = (tr - tc) * np.exp(-(((e - film.ring_inset_mm) / film.ring_width_mm) ** 2))
    return base + ring


def _mottle(rng: np.random.Generator, shape: tuple[int, int], res: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter  # 0.7 s to import: not on every command's start

    out = np.zeros(shape)
    for scale in _MOTTLE_SCALES_MM:
        out += gaussian_filter(rng.normal(size=shape), scale / res, mode="reflect")
    return out / max(float(out.std()), 1e-12)


def rasterise(
    films: list[FilmTruth], frame: PixelFrame, shape: tuple[int, int], seed: np.random.SeedSequence
) -> SlideMaps:
    """Build every field for ``films`` on a grid of ``shape`` cells in ``frame``."""
    f32 = np.float32
    maps = SlideMaps(
        frame=frame,
        label=np.zeros(shape, np.int16),
        owner=np.zeros(shape, np.int16),
        edge_mm=np.full(shape, -np.inf, f32),
        thickness_um=np.zeros(shape, f32),
        g_ph_s=np.zeros(shape, f32),
        pinholes=np.zeros(shape, f32),
        degraded=np.zeros(shape, f32),
        mottle=np.zeros(shape, f32),
    )
    res = frame.mm_per_px
    t_lo, t_hi = RANGES.thickness_um
    for i, (film, ss) in enumerate(zip(films, seed.spawn(len(films)), strict=True)):
        rng = np.random.default_rng(ss)
        rows, cols = maps.window(film.center, film.outline.r_max + _G_APRON_MM + 2 * res)
        pts = maps.cell_centers(rows, cols)
        edge = film.outline.edge_distance(pts)
        # A cell belongs to the film it is deepest inside (never to a neighbour's apron).
        mine = edge > maps.edge_mm[rows, cols]
        inside = mine & (edge >= 0.0)
        apron = mine & (edge > -_G_APRON_MM)

        mottle = _mottle(rng, edge.shape, res)
        s = variation(film, pts)
        s /= max(float(np.abs(s[edge >= 0]).max()), 1e-12)
        g = film.g_ph_base_s * (1.0 + film.g_ph_variation * s)
        t = thickness(film, edge) * (1.0 + 0.04 * mottle)
        holes = np.zeros_like(edge)
        degraded = np.zeros_like(edge)
        if film.defect is not None:
            d = film.defect
            w = _defect_weight(rng, pts, d.center, d.radius, d.kind == "degraded")
            g = g * (1.0 - (1.0 - 1.0 / d.factor) * w)
            for hx, hy, hr in d.holes:
                holes = np.maximum(holes, _disc_weight(pts, np.array([hx, hy]), hr, res))
            t = t + (t_lo - t) * holes
            degraded = (0.5 if d.kind == "degraded" else 0.15) * w

        maps.label[rows, cols][inside] = i + 1
        maps.owner[rows, cols][apron] = i + 1
        maps.edge_mm[rows, cols][mine] = edge[mine]
        maps.thickness_um[rows, cols][inside] = np.clip(t, t_lo, t_hi)[inside]
        maps.g_ph_s[rows, cols][apron] = g[apron]
        maps.pinholes[rows, cols][inside] = holes[inside]
        maps.degraded[rows, cols][inside] = degraded[inside]
        maps.mottle[rows, cols][apron] = mottle[apron]
    return maps


def bilinear(field: np.ndarray, frame: PixelFrame, pts: np.ndarray) -> np.ndarray:
    """Bilinear read of a raster at mm points (..., 2); 0 outside the raster."""
    return sample_bilinear(field, frame, pts, outside=0.0)


def raster_shape(size_mm: tuple[float, float], res: float) -> tuple[int, int]:
    """(rows, cols) of a grid of ``res`` cells covering ``size_mm`` = (width, height)."""
    return (int(math.ceil(size_mm[1] / res)), int(math.ceil(size_mm[0] / res)))
