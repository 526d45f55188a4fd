"""The simulated slide: layout, films, surface, and the fast physics queries.

Robot frame (DESIGN.md section 5): X, Y in mm, aligned with image x right and y down; heights
Z in mm, up. ``Slide.generate(SlideConfig(seed=N))`` is deterministic. Each grid position draws
from its own random stream, so dropping a film leaves every other film unchanged.

The queries the simulated instruments call per reading are vectorised: pass one segment as
two (2,) points or many as (..., 2) arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from labflow.filmids import film_id
from labflow.geometry import MaskRegion, PixelFrame, PolygonRegion, point_segment_distance
from labflow.protocols import FilmSet
from labflow_sim.films import DROP_DIAMETERS_MM, RANGES, FilmTruth, SlidePreset, draw_film
from labflow_sim.maps import SlideMaps, bilinear, raster_shape, rasterise
from labflow_sim.outline import chord_radius

_GAP_MM = 0.5  # smallest gap between two films' rims
_GLASS_MARGIN_MM = 4.0  # glass beyond the outermost films' cells


class SlideConfig(BaseModel):
    """What may be chosen about a slide: its layout, seed and drop-size preset. The physics
    ranges are fixed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(0, description="random seed; the same seed gives the same slide")
    preset: SlidePreset = Field(
        "paper", description="drop sizes: 'paper' (6.5-8.5 mm, three contacts fit) or "
        "'small-drops' (4-8 mm, many films too small for three)")
    rows: int = Field(5, ge=1, le=99, description="grid rows (ids A, B, ..., Z, AA, ...)")
    cols: int = Field(7, ge=1, le=99, description="grid columns (ids 1, 2, ...)")
    pitch_mm: float = Field(10.0, ge=6.0, le=50.0, description="grid pitch")
    count: int | None = Field(None, ge=1, description="use only the first COUNT grid positions")
    missing: list[tuple[int, int]] | int = Field(
        default_factory=list,
        description="[row, col] positions with no drop, or how many to leave out at random",
    )
    center_mm: tuple[float, float] = Field((60.0, 45.0), description="grid centre, robot frame")
    placement_sigma_mm: float = Field(0.3, ge=0.0, le=1.0, description="pipetting scatter")
    z_mm: float = Field(1.0, description="nominal height of the glass top")
    resolution_mm: float = Field(0.05, ge=0.01, le=0.2, description="raster cell of the maps")

    @field_validator("missing")
    @classmethod
    def _missing_ok(cls, v: list[tuple[int, int]] | int) -> list[tuple[int, int]] | int:
        if isinstance(v, int) and v < 0:
            raise ValueError("missing must be a count >= 0 or a list of [row, col]")
        return v


@dataclass(frozen=True)
class Surface:
    """Height of the glass top: a tilt plus a bow, peak-to-peak ``p2p_mm`` over the glass."""

    z0: float
    center: tuple[float, float]
    half_size: tuple[float, float]
    slope: tuple[float, float]  # mm per normalised unit along X and Y
    bow: float  # mm at the centre relative to the corners' paraboloid
    p2p_mm: float

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = (np.asarray(x, float) - self.center[0]) / self.half_size[0]
        v = (np.asarray(y, float) - self.center[1]) / self.half_size[1]
        bow = self.bow * (1.0 - 0.5 * (u * u + v * v))
        return self.z0 + self.slope[0] * u + self.slope[1] * v + bow

    @staticmethod
    def draw(rng: np.random.Generator, z0: float, glass: tuple[float, float, float, float]
             ) -> Surface:
        x0, y0, x1, y1 = glass
        center, half = ((x0 + x1) / 2, (y0 + y1) / 2), ((x1 - x0) / 2, (y1 - y0) / 2)
        direction = float(rng.uniform(0, 2 * math.pi))
        tilt_share = float(rng.uniform(*RANGES.surface_tilt_share))
        raw = Surface(0.0, center, half, (tilt_share * math.cos(direction),
                                           tilt_share * math.sin(direction)),
                      (1 - tilt_share) * float(rng.choice([-1.0, 1.0])), 1.0)
        u = np.linspace(x0, x1, 201)
        v = np.linspace(y0, y1, 201)
        zz = raw.z(*np.meshgrid(u, v))
        target = float(rng.uniform(*RANGES.surface_p2p_mm))
        k = target / float(zz.max() - zz.min())
        return Surface(float(z0), center, half, (raw.slope[0] * k, raw.slope[1] * k),
                       float(raw.bow * k), target)


def _positions(cfg: SlideConfig) -> list[tuple[int, int]]:
    n = cfg.rows * cfg.cols if cfg.count is None else min(cfg.count, cfg.rows * cfg.cols)
    return [divmod(i, cfg.cols) for i in range(n)]


def _missing(cfg: SlideConfig, positions: list[tuple[int, int]], rng: np.random.Generator
             ) -> set[tuple[int, int]]:
    if isinstance(cfg.missing, int):
        if cfg.missing >= len(positions):
            raise ValueError(f"missing={cfg.missing} leaves no film of {len(positions)}")
        picks = rng.choice(len(positions), cfg.missing, replace=False)
        return {positions[i] for i in picks}
    gaps = {tuple(m) for m in cfg.missing}
    unknown = gaps - set(positions)
    if unknown:
        raise ValueError(f"missing position {sorted(unknown)[0]} is not on the grid")
    if len(gaps) >= len(positions):
        raise ValueError("every position is missing: no film left")
    return gaps


def _count_share(rng: np.random.Generator, n: int, share: tuple[float, float]) -> int:
    """A count whose share of n lies in ``share``; 0 when no integer does (under 5 films)."""
    lo, hi = math.ceil(share[0] * n), math.floor(share[1] * n)
    return int(rng.integers(lo, hi + 1)) if lo <= hi else 0


@dataclass(frozen=True)
class DamageEvent:
    """A film scratched by probe overtravel; later readings along it see the damage."""

    t_sim: float
    film: str
    a: tuple[float, float]
    b: tuple[float, float]
    overtravel_mm: float


@dataclass(eq=False)
class Slide:
    """A generated slide: its films, maps and surface, and the truth queries."""

    config: SlideConfig
    films: list[FilmTruth]
    maps: SlideMaps
    surface: Surface
    glass_mm: tuple[float, float, float, float]  # x0, y0, x1, y1
    damage: list[DamageEvent] = field(default_factory=list)
    log: Any = None  # anything with ``record(kind, t_sim, **data)``, e.g. a truth.TruthLog

    def __repr__(self) -> str:
        return f"Slide(seed={self.config.seed}, films={len(self.films)})"

    def __post_init__(self) -> None:
        self._centers = np.array([f.center for f in self.films])
        self._radii = np.stack([f.outline.radii for f in self.films])
        self._dark = np.array([f.dark_ratio for f in self.films])
        self._by_id = {f.id: i for i, f in enumerate(self.films)}
        self._memo: dict[tuple[float, ...], tuple[float, float]] = {}

    # --- construction ---------------------------------------------------------------------

    @classmethod
    def generate(cls, config: SlideConfig | None = None, **overrides: object) -> Slide:
        """Draw a slide. ``Slide.generate(seed=3)`` is short for ``SlideConfig(seed=3)``."""
        cfg = config or SlideConfig()
        if overrides:
            cfg = SlideConfig.model_validate({**cfg.model_dump(), **overrides})
        root = np.random.SeedSequence(cfg.seed)
        s_layout, s_films, s_maps, s_surface = root.spawn(4)
        rng = np.random.default_rng(s_layout)
        positions = _positions(cfg)
        gaps = _missing(cfg, positions, rng)
        present = [(k, rc) for k, rc in enumerate(positions) if rc not in gaps]
        n = len(present)
        dented = set(rng.choice(n, round(n * RANGES.dent_share), replace=False).tolist())
        defective = set(rng.choice(n, _count_share(rng, n, RANGES.defect_share),
                                   replace=False).tolist())

        cx, cy = cfg.center_mm
        grid_origin = np.array([cx - 0.5 * (cfg.cols - 1) * cfg.pitch_mm,
                                cy - 0.5 * (cfg.rows - 1) * cfg.pitch_mm])
        film_streams = s_films.spawn(len(positions))  # one per grid position
        films: list[FilmTruth] = []
        for j, (k, (r, c)) in enumerate(present):
            frng = np.random.default_rng(film_streams[k])
            jitter = np.clip(frng.normal(0, cfg.placement_sigma_mm, 2),
                             -2.5 * cfg.placement_sigma_mm, 2.5 * cfg.placement_sigma_mm)
            center = grid_origin + cfg.pitch_mm * np.array([c, r]) + jitter
            composition = k / (len(positions) - 1) if len(positions) > 1 else 0.0
            films.append(draw_film(
                frng, film_id=film_id(r, c), index=k, row=r, col=c, composition=composition,
                center=center, dented=j in dented, defective=j in defective,
                diameter_mm=DROP_DIAMETERS_MM[cfg.preset],
                fits=lambda o, placed=tuple(films): all(
                    o.min_distance(p.outline) >= _GAP_MM for p in placed),
            ))

        half = 0.5 * cfg.pitch_mm + _GLASS_MARGIN_MM
        x0, y0 = (float(v) for v in grid_origin - half)
        glass = (x0, y0, x0 + (cfg.cols - 1) * cfg.pitch_mm + 2 * half,
                 y0 + (cfg.rows - 1) * cfg.pitch_mm + 2 * half)
        res = cfg.resolution_mm
        frame = PixelFrame(origin=(glass[0] + 0.5 * res, glass[1] + 0.5 * res), mm_per_px=res)
        shape = raster_shape((glass[2] - glass[0], glass[3] - glass[1]), res)
        maps = rasterise(films, frame, shape, s_maps)
        surface = Surface.draw(np.random.default_rng(s_surface), cfg.z_mm, glass)
        return cls(cfg, films, maps, surface, glass)

    # --- films ----------------------------------------------------------------------------

    def film(self, film_id: str) -> FilmTruth:
        try:
            return self.films[self._by_id[film_id]]
        except KeyError:
            raise KeyError(f"no film '{film_id}' on this slide") from None

    def film_set(self) -> FilmSet:
        """The films as the core's ``FilmSet``, each with its exact polygon (robot frame)."""
        return FilmSet([f.to_film() for f in self.films])

    def mask_region(self, film_id: str, margin_mm: float = 1.0) -> MaskRegion:
        """The film as a binary mask on the truth raster, placed in the robot frame."""
        i = self._by_id[film_id]
        f = self.films[i]
        rows, cols = self.maps.window(f.center, f.outline.r_max + margin_mm)
        mask = self.maps.label[rows, cols] == i + 1
        fr = self.maps.frame
        origin = fr.to_mm(np.array([cols.start, rows.start], float))
        return MaskRegion(mask, PixelFrame((float(origin[0]), float(origin[1])), fr.mm_per_px))

    def film_index_at(self, pts: np.ndarray) -> np.ndarray:
        """Index into ``films`` of the film under each point (..., 2), or -1 on bare glass.

        Exact against the film polygons. The raster cell nearest a point names the only film
        that can hold it (a film owns the cells within 0.3 mm of its rim, and films are
        further apart), and that film's polygon decides.
        """
        p = np.asarray(pts, float)
        flat = p.reshape(-1, 2)
        px = np.rint(self.maps.frame.to_px(flat)).astype(int)
        h, w = self.maps.shape
        on_raster = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = np.full(len(flat), -1)
        idx[on_raster] = self.maps.owner[px[on_raster, 1], px[on_raster, 0]].astype(int) - 1
        cand = np.nonzero(idx >= 0)[0]
        which = idx[cand]
        rel = flat[cand] - self._centers[which]
        rb = chord_radius(self._radii, np.arctan2(rel[:, 1], rel[:, 0]), which)
        idx[cand[np.hypot(rel[:, 0], rel[:, 1]) >= rb]] = -1
        return idx.reshape(p.shape[:-1])

    def film_at(self, x: float, y: float) -> FilmTruth | None:
        i = int(self.film_index_at(np.array([x, y])))
        return self.films[i] if i >= 0 else None

    # --- segment queries ------------------------------------------------------------------

    def points_along(self, a: np.ndarray, b: np.ndarray, n: int | None = None) -> np.ndarray:
        """(..., n, 2) points from a to b; by default at most one raster cell apart."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        if n is None:
            longest = float(np.max(np.linalg.norm(b - a, axis=-1), initial=0.0))
            n = max(2, int(math.ceil(longest / self.maps.frame.mm_per_px)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return a[..., None, :] + t * (b - a)[..., None, :]

    def segment_film(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Index of the film that the whole segment a->b lies on, else -1 (vectorised)."""
        idx = self.film_index_at(self.points_along(a, b))
        first = idx[..., 0]
        return np.where(np.all(idx == first[..., None], axis=-1), first, -1)

    def conductance_along(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G_dark, G_ph) in S, averaged along the contact line a->b.

        Both are 0 (an open circuit) where the line does not lie wholly on one film.
        Scalars for one segment given as (2,) points; arrays for (..., 2). A probe that stays
        put reads the same line many times (a sweep), so single lines are memoised.
        """
        a, b = np.asarray(a, float), np.asarray(b, float)
        if a.shape == b.shape == (2,):
            key = (a[0], a[1], b[0], b[1])
            hit = self._memo.get(key)
            if hit is None:
                if len(self._memo) >= 256:
                    self._memo.clear()
                hit = self._memo[key] = self._conductance(a, b)
            return hit
        return self._conductance(a, b)

    def _conductance(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = self.points_along(a, b)
        idx = self.film_index_at(pts)
        first = idx[..., 0]
        closed = np.all(idx == first[..., None], axis=-1) & (first >= 0)
        g_ph = bilinear(self.maps.g_ph_s, self.maps.frame, pts).mean(-1)
        g_ph = np.where(closed, g_ph, 0.0)
        g_dark = np.where(closed, self._dark[np.maximum(first, 0)] * g_ph, 0.0)
        return _scalar(g_dark), _scalar(g_ph)

    def thickness_along(self, a: np.ndarray, b: np.ndarray, n: int = 100) -> np.ndarray:
        """Film thickness (um) at ``n`` points from a to b: 0 on bare glass."""
        pts = self.points_along(a, b, n)
        return self.thickness_at(pts)

    def segment_on_film(self, a: np.ndarray, b: np.ndarray, film_id: str,
                        clearance_mm: float = 0.0) -> bool:
        """Whether segment a->b lies on film ``film_id``, at least ``clearance_mm`` from its edge
        (the core's exact polygon distance)."""
        region: PolygonRegion = self.film(film_id).region
        return region.clearance(np.asarray(a, float), np.asarray(b, float)) >= clearance_mm

    # --- point queries --------------------------------------------------------------------

    def thickness_at(self, pts: np.ndarray) -> np.ndarray:
        """Film thickness (um) at points (..., 2); 0 on bare glass."""
        pts = np.asarray(pts, float)
        on = self.film_index_at(pts) >= 0
        return np.where(on, bilinear(self.maps.thickness_um, self.maps.frame, pts), 0.0)

    def g_ph_at(self, pts: np.ndarray) -> np.ndarray:
        """Local G_ph (S) at points (..., 2); 0 on bare glass."""
        pts = np.asarray(pts, float)
        on = self.film_index_at(pts) >= 0
        return np.where(on, bilinear(self.maps.g_ph_s, self.maps.frame, pts), 0.0)

    def surface_z(self, x: np.ndarray | float, y: np.ndarray | float,
                  include_film: bool = True) -> np.ndarray | float:
        """Height (mm, up) of what a probe tip touches at (x, y): glass top plus film."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        z = self.surface.z(x, y)
        if include_film:
            z = z + 1e-3 * self.thickness_at(np.stack(np.broadcast_arrays(x, y), axis=-1))
        return _scalar(z)

    # --- events ---------------------------------------------------------------------------

    def record_damage(self, a: Sequence[float], b: Sequence[float], overtravel_mm: float,
                      t_sim: float = 0.0, width_mm: float = 0.2, factor: float = 10.0
                      ) -> DamageEvent | None:
        """The probe was driven ``overtravel_mm`` past the surface along a->b: scratch the film.

        G_ph within ``width_mm`` of the line falls by ``factor``, so later readings there see
        it. Returns the logged event, or None off the films.
        """
        a, b = np.asarray(a, float), np.asarray(b, float)
        i = int(self.film_index_at((a + b) / 2))
        if i < 0:
            return None
        f = self.films[i]
        rows, cols = self.maps.window(f.center, f.outline.r_max)
        pts = self.maps.cell_centers(rows, cols)
        hit = point_segment_distance(pts, a, b) < width_mm
        self.maps.g_ph_s[rows, cols][hit] /= factor
        self._memo.clear()
        event = DamageEvent(t_sim, f.id, (float(a[0]), float(a[1])), (float(b[0]), float(b[1])),
                            float(overtravel_mm))
        self.damage.append(event)
        if self.log is not None:
            self.log.record("damage", t_sim, **{k: v for k, v in asdict(event).items()
                                                if k != "t_sim"})
        return event


def _scalar(v: np.ndarray) -> np.ndarray | float:
    return float(v) if np.ndim(v) == 0 else v
