"""What one drop-cast film is, and how each film draws its properties from the fixed ranges.

The ranges come from the simulator's issue and are not parameters: the pipeline is tuned to
the physics, never the physics to the pipeline. ``docs/simulator.md`` tabulates them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from labflow.geometry import PolygonRegion
from labflow.protocols import Film
from labflow_sim.outline import Outline, ShapeDraw, make_outline


@dataclass(frozen=True)
class Ranges:
    """Every fixed range of the slide model (lengths in mm, thickness in um, G in S).

    The drops' sizes are the one choice: see :data:`DROP_DIAMETERS_MM`."""

    max_elongation: float = 1.4
    wobble_rms: tuple[float, float] = (0.01, 0.03)  # fraction of the radius
    wobble_orders: tuple[int, int] = (3, 8)
    dent_share: float = 1 / 8
    dent_depth: tuple[float, float] = (0.12, 0.25)  # fraction of the radius
    dent_half_width_rad: tuple[float, float] = (0.10, 0.22)
    thickness_um: tuple[float, float] = (5.0, 60.0)
    center_thickness_um: tuple[float, float] = (8.0, 25.0)
    ring_thickness_um: tuple[float, float] = (30.0, 60.0)
    ring_inset_mm: tuple[float, float] = (0.25, 0.60)  # ring crest, from the edge
    ring_width_mm: tuple[float, float] = (0.15, 0.35)
    edge_taper_mm: float = 0.15
    bandgap_ev: tuple[float, float] = (2.3, 1.6)  # at composition x = 0 and x = 1
    g_ph_at_narrow_gap_s: float = 2e-7  # film median at 1.6 eV under the white LEDs
    g_ph_decades: float = 1.5  # log10 span of G_ph over the bandgap range (>= 1 by the issue)
    film_scatter_sigma: float = 0.10  # film-to-film lognormal scatter of G_ph
    g_ph_variation: tuple[float, float] = (0.10, 0.20)  # smooth +-variation across a film
    variation_wavelength_mm: tuple[float, float] = (4.0, 14.0)
    defect_share: tuple[float, float] = (0.10, 0.20)
    defect_factor: tuple[float, float] = (5.0, 20.0)  # G_ph falls by this factor
    defect_radius: tuple[float, float] = (0.20, 0.35)  # fraction of the film's radius
    defect_edge_mm: float = 0.15  # soft edge of a defect
    pinholes: tuple[int, int] = (6, 18)
    pinhole_radius_mm: tuple[float, float] = (0.03, 0.09)
    dark_ratio: tuple[float, float] = (0.003, 0.015)  # G_dark / G_ph, under the 2% bound
    surface_p2p_mm: tuple[float, float] = (0.1, 0.3)  # tilt + bow of the glass, peak to peak
    surface_tilt_share: tuple[float, float] = (0.4, 0.8)  # of the shape, the rest is bow


RANGES = Ranges()

# Equivalent diameter (mm, uniform) of the drops, by slide preset. "paper": films like the
# paper's, on which a 4.5 mm probe nearly always fits three contacts (docs/simulator.md has
# the figure); "small-drops": the earlier 4-8 mm range, where about 2 films in 5 hold fewer.
SlidePreset = Literal["paper", "small-drops"]
DROP_DIAMETERS_MM: dict[SlidePreset, tuple[float, float]] = {
    "paper": (6.0, 8.0),
    "small-drops": (4.0, 8.0),
}

DefectKind = Literal["pinholes", "degraded"]


def bandgap_ev(composition: float | np.ndarray) -> float | np.ndarray:
    """Bandgap of MAPb(Br1-xIx)3, linear in x (bowing neglected)."""
    lo_x, hi_x = RANGES.bandgap_ev
    return lo_x + (hi_x - lo_x) * np.asarray(composition, float)


def median_g_ph(composition: float | np.ndarray) -> float | np.ndarray:
    """Expected film median G_ph (S): rises by ``g_ph_decades`` as the bandgap narrows."""
    wide, narrow = RANGES.bandgap_ev
    frac = (np.asarray(bandgap_ev(composition)) - narrow) / (wide - narrow)
    return RANGES.g_ph_at_narrow_gap_s * 10.0 ** (-RANGES.g_ph_decades * frac)


@dataclass(frozen=True)
class Defect:
    """A pinhole cluster or a degraded patch: inside ``radius`` of ``center`` G_ph is / factor."""

    kind: DefectKind
    center: np.ndarray
    radius: float
    factor: float
    holes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (m, 3): x, y, r

    def as_dict(self) -> dict:
        return {
            "kind": self.kind,
            "center_mm": self.center.tolist(),
            "radius_mm": self.radius,
            "factor": self.factor,
            "holes": self.holes.tolist(),
        }


@dataclass(frozen=True, eq=False)
class FilmTruth:
    """One film's ground truth. ``index`` is its grid position (row-major), ``id`` e.g. "A1"."""

    id: str
    index: int
    row: int
    col: int
    composition: float
    outline: Outline
    dented: bool
    center_thickness_um: float
    ring_thickness_um: float
    ring_inset_mm: float
    ring_width_mm: float
    g_ph_base_s: float  # the film's G_ph before spatial variation and defects
    g_ph_variation: float  # amplitude of the smooth +-variation
    modes: np.ndarray  # (m, 4): kx, ky (rad/mm), phase, weight of the variation's cosines
    dark_ratio: float
    defect: Defect | None

    @property
    def bandgap_ev(self) -> float:
        return float(bandgap_ev(self.composition))

    @property
    def center(self) -> np.ndarray:
        return self.outline.center

    @property
    def region(self) -> PolygonRegion:
        return PolygonRegion(self.outline.vertices)

    def to_film(self) -> Film:
        """The film as the core's data type, with its exact polygon in the robot frame."""
        c = self.outline.center
        meta = {"composition": self.composition, "row": self.row, "col": self.col}
        return Film(id=self.id, region=self.region, centroid=(float(c[0]), float(c[1])),
                    metadata=meta)

    def summary(self) -> dict:
        """JSON-ready description (the outline as its vertices)."""
        return {
            "id": self.id,
            "index": self.index,
            "row": self.row,
            "col": self.col,
            "composition": self.composition,
            "bandgap_ev": self.bandgap_ev,
            "center_mm": self.center.tolist(),
            "equivalent_diameter_mm": self.outline.equivalent_diameter(),
            "elongation": self.outline.elongation(),
            "dented": self.dented,
            "center_thickness_um": self.center_thickness_um,
            "ring_thickness_um": self.ring_thickness_um,
            "ring_inset_mm": self.ring_inset_mm,
            "ring_width_mm": self.ring_width_mm,
            "g_ph_base_S": self.g_ph_base_s,
            "g_ph_variation": self.g_ph_variation,
            "dark_ratio": self.dark_ratio,
            "defect": self.defect.as_dict() if self.defect else None,
            "polygon_mm": self.outline.vertices.round(5).tolist(),
        }


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _log_uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(lo_hi[0]), math.log(lo_hi[1]))))


def draw_shape(rng: np.random.Generator, dented: bool) -> ShapeDraw:
    lo, hi = RANGES.wobble_orders
    orders = np.arange(lo, hi + 1)
    coeffs = rng.normal(size=(len(orders), 2))
    # Scale so the rim's relative deviation has the drawn RMS: each harmonic adds (c^2+s^2)/2.
    rms = _uniform(rng, RANGES.wobble_rms)
    coeffs *= rms / math.sqrt(0.5 * float((coeffs**2).sum()))
    dent = None
    if dented:
        dent = (
            float(rng.uniform(0, 2 * math.pi)),
            _uniform(rng, RANGES.dent_depth),
            _uniform(rng, RANGES.dent_half_width_rad),
        )
    return ShapeDraw(
        elongation=float(rng.uniform(1.0, RANGES.max_elongation)),
        angle=float(rng.uniform(0, math.pi)),
        wobble=np.column_stack([orders, coeffs]),
        dent=dent,
    )


def shape_outline(center: np.ndarray, diameter: float, shape: ShapeDraw) -> Outline:
    """The outline, its ellipse eased until the measured elongation is within range."""
    outline = make_outline(center, diameter, shape)
    for _ in range(20):  # wobble and dents add a little elongation of their own
        measured = outline.elongation()
        if measured <= RANGES.max_elongation:
            break
        e = max(1.0, shape.elongation * RANGES.max_elongation / measured - 1e-3)
        shape = ShapeDraw(e, shape.angle, shape.wobble, shape.dent)
        outline = make_outline(center, diameter, shape)
    return outline


def draw_defect(rng: np.random.Generator, outline: Outline) -> Defect:
    kind: DefectKind = "pinholes" if rng.random() < 0.5 else "degraded"
    r_eq = 0.5 * outline.equivalent_diameter()
    radius = _uniform(rng, RANGES.defect_radius) * r_eq
    # Place it anywhere that keeps the whole defect, soft edge included, inside the film.
    phi = rng.uniform(0, 2 * math.pi)
    dist = float(rng.uniform(0, 1)) ** 0.5 * 0.5 * r_eq
    ring = np.exp(1j * np.linspace(0, 2 * math.pi, 64, endpoint=False))
    rim = (radius + RANGES.defect_edge_mm) * np.column_stack([ring.real, ring.imag])
    while True:
        center = outline.center + dist * np.array([math.cos(phi), math.sin(phi)])
        if dist < 1e-3 or outline.edge_distance(center + rim).min() >= 0.2:
            break
        dist *= 0.5
    holes = np.zeros((0, 3))
    if kind == "pinholes":
        n = int(rng.integers(RANGES.pinholes[0], RANGES.pinholes[1] + 1))
        ang = rng.uniform(0, 2 * math.pi, n)
        rad = radius * np.sqrt(rng.uniform(0, 1, n)) * 0.9
        r_hole = rng.uniform(*RANGES.pinhole_radius_mm, n)
        holes = np.column_stack([center[0] + rad * np.cos(ang), center[1] + rad * np.sin(ang),
                                 r_hole])
    return Defect(kind, center, radius, _log_uniform(rng, RANGES.defect_factor), holes)


def draw_film(
    rng: np.random.Generator,
    *,
    film_id: str,
    index: int,
    row: int,
    col: int,
    composition: float,
    center: np.ndarray,
    dented: bool,
    defective: bool,
    fits: Callable[[Outline], bool],
    diameter_mm: tuple[float, float] = DROP_DIAMETERS_MM["paper"],
) -> FilmTruth:
    """Draw one film. ``fits(outline)`` says whether an outline clears its placed neighbours;
    a film that does not fit turns, then shrinks (within ``diameter_mm``) until it does."""
    diameter = _uniform(rng, diameter_mm)
    shape = draw_shape(rng, dented)
    outline = shape_outline(center, diameter, shape)
    tries = 0
    while not fits(outline):
        tries += 1
        if tries <= 20:
            shape = ShapeDraw(shape.elongation, float(rng.uniform(0, math.pi)), shape.wobble,
                              shape.dent)
        else:
            diameter *= 0.97
            if diameter < diameter_mm[0]:
                raise ValueError(
                    f"film {film_id} cannot fit beside its neighbours: the pitch is too small "
                    f"for {diameter_mm[0]:g}-{diameter_mm[1]:g} mm drops (preset small-drops "
                    "fits tighter pitches)"
                )
        outline = shape_outline(center, diameter, shape)

    n_modes = 5
    wavelength = rng.uniform(*RANGES.variation_wavelength_mm, n_modes)
    direction = rng.uniform(0, 2 * math.pi, n_modes)
    k = 2 * math.pi / wavelength
    modes = np.column_stack([k * np.cos(direction), k * np.sin(direction),
                             rng.uniform(0, 2 * math.pi, n_modes), rng.uniform(0.3, 1.0, n_modes)])
    g_base = float(median_g_ph(composition)) * math.exp(
        rng.normal(0.0, RANGES.film_scatter_sigma)
    )
    defect = draw_defect(rng, outline) if defective else None
    return FilmTruth(
        id=film_id,
        index=index,
        row=row,
        col=col,
        composition=composition,
        outline=outline,
        dented=dented,
        center_thickness_um=_uniform(rng, RANGES.center_thickness_um),
        ring_thickness_um=_uniform(rng, RANGES.ring_thickness_um),
        ring_inset_mm=_uniform(rng, RANGES.ring_inset_mm),
        ring_width_mm=_uniform(rng, RANGES.ring_width_mm),
        g_ph_base_s=g_base,
        g_ph_variation=_uniform(rng, RANGES.g_ph_variation),
        modes=modes,
        dark_ratio=_log_uniform(rng, RANGES.dark_ratio),
        defect=defect,
    )
