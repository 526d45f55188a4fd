"""Segmented films to the recipe's drop-cast layout: which film is which composition.

The layout's grid gives each position's nominal place in the robot frame. A slide is never
put down exactly, so the grid is first registered to the films: a translation found by
voting (robust to missing drops and stray blobs), then a least-squares similarity (shift,
turn, scale) on the confident matches. Each film is then assigned to its nearest position,
unless that would be a guess:

* no position within ``gate`` pitches: the film is not where any drop was cast;
* two positions almost equally near (closer than ``margin`` pitches apart): between drops;
* two films on one position: a split drop, or a satellite droplet.

Such films are reported with the reason, never given a composition. Positions without a film
are missing drops, which are tolerated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from labflow.protocols import Film


@dataclass
class Assignment:
    """The outcome: films renamed to layout ids, films set aside, positions left empty."""

    films: list[Film]
    unassigned: list[tuple[Film, str]] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    shift_mm: tuple[float, float] = (0.0, 0.0)  # of the layout's centre, against the recipe
    rotation_deg: float = 0.0
    scale: float = 1.0

    def summary(self) -> dict[str, Any]:
        return {
            "assigned": len(self.films),
            "unassigned": [{"film": f.id, "centroid_mm": list(f.centroid), "reason": why}
                           for f, why in self.unassigned],
            "missing": self.missing,
            "shift_mm": [round(v, 4) for v in self.shift_mm],
            "rotation_deg": round(self.rotation_deg, 4),
            "scale": round(self.scale, 6),
        }


def positions(layout: Sequence[Any], grid: Any) -> tuple[list[Any], np.ndarray]:
    """The layout entries that have a grid place, and their nominal centres (mm)."""
    placed = [s for s in layout if s.row is not None and s.col is not None]
    if grid is None or not placed:
        return [], np.zeros((0, 2))
    ox, oy = grid.origin_mm
    xy = np.array([[ox + s.col * grid.pitch_mm, oy + s.row * grid.pitch_mm] for s in placed])
    return placed, xy


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation+scale matrix A and shift t with dst ~ src @ A.T + t."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s, d = src - mu_s, dst - mu_d
    denom = float((s * s).sum())
    if len(src) < 2 or denom < 1e-9:
        return np.eye(2), mu_d - mu_s
    a = float((s[:, 0] * d[:, 0] + s[:, 1] * d[:, 1]).sum()) / denom
    b = float((s[:, 0] * d[:, 1] - s[:, 1] * d[:, 0]).sum()) / denom
    A = np.array([[a, -b], [b, a]])
    return A, mu_d - mu_s @ A.T


def _register(nodes: np.ndarray, films: np.ndarray, pitch: float, gate: float,
              max_shift: float) -> tuple[np.ndarray, np.ndarray]:
    """A (2x2) and t so that ``nodes @ A.T + t`` lies on the films."""
    from scipy.spatial import cKDTree

    tree = cKDTree(films)
    shifts = (films[:, None, :] - nodes[None, :, :]).reshape(-1, 2)
    shifts = np.vstack([[0.0, 0.0], shifts[np.linalg.norm(shifts, axis=1) <= max_shift]])
    best, best_key = np.zeros(2), (-1, 0.0)
    for t in shifts:
        d, _ = tree.query(nodes + t, distance_upper_bound=gate * pitch)
        key = (int(np.isfinite(d).sum()), -float(np.hypot(*t)))  # most matches, then least shift
        if key > best_key:
            best, best_key = t, key
    A, t = np.eye(2), best
    for _ in range(3):
        moved = nodes @ A.T + t
        d, j = tree.query(moved, distance_upper_bound=gate * pitch)
        ok = np.isfinite(d)
        if ok.sum() < 1:
            break
        A_new, t_new = _similarity(nodes[ok], films[j[ok]])
        scale = math.sqrt(abs(np.linalg.det(A_new)))
        if ok.sum() >= 3 and 0.9 < scale < 1.1:  # a real slide is not 10 % off its pitch
            A, t = A_new, t_new
        else:
            A, t = np.eye(2), (films[j[ok]] - nodes[ok]).mean(0)
    return A, t


def assign(films: Sequence[Film], layout: Sequence[Any], grid: Any, *, gate: float = 0.3,
           margin: float = 0.15, max_shift: float | None = None) -> Assignment:
    """Assign films to layout positions (see the module doc). Lengths in pitches of the grid."""
    films = list(films)
    specs, nodes = positions(layout, grid)
    if not len(nodes):
        return Assignment([], [(f, "the layout has no grid positions to assign to")
                               for f in films], [s.id for s in layout])
    if not films:
        return Assignment([], [], [s.id for s in specs])
    pitch = float(grid.pitch_mm)
    centroids = np.array([f.centroid for f in films], float)
    shift = 0.5 * pitch if max_shift is None else max_shift
    A, t = _register(nodes, centroids, pitch, gate, shift)
    placed = nodes @ A.T + t
    dist = np.linalg.norm(centroids[:, None, :] - placed[None, :, :], axis=-1)
    order = np.argsort(dist, axis=1)
    nearest = order[:, 0]
    claims: dict[int, list[int]] = {}
    for i, j in enumerate(nearest):
        claims.setdefault(int(j), []).append(i)
    centre = nodes.mean(0)
    moved = centre @ A.T + t - centre  # how far the layout's centre sits from the recipe's
    out = Assignment([], shift_mm=(float(moved[0]), float(moved[1])),
                     rotation_deg=math.degrees(math.atan2(A[1, 0], A[0, 0])),
                     scale=math.sqrt(abs(float(np.linalg.det(A)))))
    taken: set[int] = set()
    for i, film in enumerate(films):
        j = int(nearest[i])
        d1 = float(dist[i, j])
        d2 = float(dist[i, order[i, 1]]) if dist.shape[1] > 1 else math.inf
        spec = specs[j]
        if d1 > gate * pitch:
            out.unassigned.append((film, f"no drop position within {gate * pitch:.2f} mm "
                                         f"(nearest {spec.id} at {d1:.2f} mm)"))
        elif d2 - d1 < margin * pitch:
            other = specs[int(order[i, 1])].id
            out.unassigned.append((film, f"between {spec.id} and {other} "
                                         f"({d1:.2f} and {d2:.2f} mm)"))
        elif len(claims[j]) > 1:
            rivals = ", ".join(films[k].id for k in claims[j] if k != i)
            out.unassigned.append((film, f"shares position {spec.id} with {rivals}"))
        else:
            meta = {**film.metadata, "segment": film.id, "row": spec.row, "col": spec.col,
                    **spec.metadata, "layout_offset_mm": round(d1, 4)}
            out.films.append(replace(film, id=spec.id, metadata=meta))
            taken.add(j)
    rank = {s.id: k for k, s in enumerate(specs)}
    out.films.sort(key=lambda f: rank[f.id])  # layout order, as the recipe lists them
    out.missing = [s.id for k, s in enumerate(specs) if k not in taken]
    out.missing += [s.id for s in layout if s.row is None or s.col is None]
    return out
