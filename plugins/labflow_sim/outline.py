"""Film outlines: star-shaped polygons with exact, vectorised inside/edge queries.

A drop-cast film is star-shaped about its centre, so its outline is stored as radii at
``N_VERTICES`` equally spaced angles. The polygon through those vertices *is* the film: the
same polygon feeds the truth region (``PolygonRegion``), the rasterised maps and the point
queries, so they agree exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_VERTICES = 256
_STEP = 2.0 * math.pi / N_VERTICES
_ANGLES = np.arange(N_VERTICES) * _STEP


def chord_radius(radii: np.ndarray, phi: np.ndarray, which: np.ndarray | None = None
                 ) -> np.ndarray:
    """Where the ray at angle ``phi`` meets a star polygon's edge, as a distance from its centre.

    ``radii`` is one outline's (N,) vertex radii, or (m, N) for m outlines with ``which``
    naming the outline of each ray. The ray meets the chord between vertices k and k+1 (law
    of sines).
    """
    phi = np.mod(phi, 2.0 * math.pi)
    k = np.minimum((phi / _STEP).astype(int), N_VERTICES - 1)
    t = phi - k * _STEP
    k1 = (k + 1) % N_VERTICES
    if which is None:
        r0, r1 = radii[k], radii[k1]
    else:
        r0, r1 = radii[which, k], radii[which, k1]
    return r0 * r1 * math.sin(_STEP) / (r0 * np.sin(t) + r1 * np.sin(_STEP - t))


@dataclass(frozen=True, eq=False)
class Outline:
    """A star-shaped polygon: ``radii[k]`` (mm) at angle ``2 pi k / N_VERTICES`` from ``center``."""

    center: np.ndarray  # (2,)
    radii: np.ndarray  # (N_VERTICES,)

    @property
    def vertices(self) -> np.ndarray:
        """(N, 2) polygon vertices in mm, counter-clockwise in a y-up view."""
        return self.center + self.radii[:, None] * np.column_stack(
            [np.cos(_ANGLES), np.sin(_ANGLES)]
        )

    @property
    def r_max(self) -> float:
        return float(self.radii.max())

    def boundary_radius(self, phi: np.ndarray) -> np.ndarray:
        """Distance from the centre to the polygon edge along the ray at angle ``phi``."""
        return chord_radius(self.radii, phi)

    def polar(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised radius rho (< 1 inside) and boundary radius at points (..., 2)."""
        d = np.asarray(pts, float) - self.center
        r = np.hypot(d[..., 0], d[..., 1])
        rb = self.boundary_radius(np.arctan2(d[..., 1], d[..., 0]))
        return r / rb, rb

    def contains(self, pts: np.ndarray) -> np.ndarray:
        return self.polar(pts)[0] < 1.0

    def edge_distance(self, pts: np.ndarray) -> np.ndarray:
        """Radial distance (mm) to the edge, positive inside: what a coffee ring follows."""
        rho, rb = self.polar(pts)
        return (1.0 - rho) * rb

    def area(self) -> float:
        r = self.radii
        return 0.5 * math.sin(_STEP) * float(np.dot(r, np.roll(r, -1)))

    def equivalent_diameter(self) -> float:
        return math.sqrt(4.0 * self.area() / math.pi)

    def elongation(self) -> float:
        """sqrt of the ratio of the principal second moments of area (a/b for an ellipse)."""
        v = self.vertices - self.center
        x0, y0 = v[:, 0], v[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        c = x0 * y1 - x1 * y0  # twice each triangle's signed area
        a = 0.5 * c.sum()
        cx = ((x0 + x1) * c).sum() / (6 * a)
        cy = ((y0 + y1) * c).sum() / (6 * a)
        sxx = ((x0**2 + x0 * x1 + x1**2) * c).sum() / 12 - a * cx**2
        syy = ((y0**2 + y0 * y1 + y1**2) * c).sum() / 12 - a * cy**2
        sxy = ((x0 * y1 + 2 * x0 * y0 + 2 * x1 * y1 + x1 * y0) * c).sum() / 24 - a * cx * cy
        lam = np.linalg.eigvalsh(np.array([[sxx, sxy], [sxy, syy]]))
        return math.sqrt(lam[1] / lam[0])

    def min_distance(self, other: Outline) -> float:
        """Smallest vertex-to-vertex gap between two outlines (mm); exact enough at 256 vertices."""
        if np.hypot(*(self.center - other.center)) > self.r_max + other.r_max:
            return np.inf
        d = self.vertices[:, None, :] - other.vertices[None, :, :]
        return float(np.sqrt((d**2).sum(-1)).min())


@dataclass(frozen=True)
class ShapeDraw:
    """The random choices behind one outline, before it is scaled to its equivalent diameter."""

    elongation: float  # a/b of the underlying ellipse
    angle: float  # major axis, radians
    wobble: np.ndarray  # (m, 3): harmonic order, cosine and sine amplitudes (fraction of r)
    dent: tuple[float, float, float] | None  # angle (rad), depth (fraction of r), half-width (rad)


def make_outline(center: np.ndarray, diameter: float, shape: ShapeDraw) -> Outline:
    """An outline with equivalent diameter ``diameter`` exactly, from the drawn shape."""
    phi = _ANGLES - shape.angle
    e = shape.elongation
    a, b = math.sqrt(e), 1.0 / math.sqrt(e)  # unit-area-radius ellipse
    r = a * b / np.sqrt((b * np.cos(phi)) ** 2 + (a * np.sin(phi)) ** 2)
    for order, ca, sa in shape.wobble:
        r = r * (1.0 + ca * np.cos(order * _ANGLES) + sa * np.sin(order * _ANGLES))
    if shape.dent is not None:
        d_angle, depth, width = shape.dent
        off = np.angle(np.exp(1j * (_ANGLES - d_angle)))  # wrapped to [-pi, pi]
        r = r * (1.0 - depth * np.exp(-0.5 * (off / width) ** 2))
    outline = Outline(np.asarray(center, float), r)
    scale = 0.5 * diameter / math.sqrt(outline.area() / math.pi)
    return Outline(outline.center, r * scale)
