"""The sample surface's height, fitted from touch-off points.

A user (or an automatic current-onset touch-off) records ``(x, y, z)`` where the probe just
touches at three or more places. A plane ``z = a + b x + c y`` needs three; a bilinear surface
``z = a + b x + c y + d x y`` four, and follows a slide that is warped as well as tilted; a
quadratic ``z = a + b x + c y + d x^2 + e x y + f y^2`` six, and follows a bowed one too. The
fit's residual is kept, so touchdown knows how far to trust it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

Fit = Literal["plane", "bilinear", "quadratic"]
MIN_POINTS: dict[str, int] = {"plane": 3, "bilinear": 4, "quadratic": 6}


@dataclass(frozen=True)
class SurfaceMap:
    """Height of the surface a probe touches, as a function of robot X, Y (mm)."""

    kind: Fit
    coeffs: tuple[float, ...]
    rms_mm: float
    points: int

    @classmethod
    def fit(cls, points: Sequence[Sequence[float]], kind: Fit = "plane") -> SurfaceMap:
        p = np.asarray(points, float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError("touch-off points must be [x, y, z] triples")
        need = MIN_POINTS.get(kind)
        if need is None:
            raise ValueError(f"unknown surface fit '{kind}' (choose plane, bilinear or quadratic)")
        if len(p) < need:
            raise ValueError(
                f"a {kind} surface needs at least {need} touch-off points, got {len(p)}"
            )
        design = _design(p[:, 0], p[:, 1], kind)
        if np.linalg.matrix_rank(design) < design.shape[1]:
            raise ValueError(f"the touch-off points do not span a {kind} (are they in a line?)")
        coeffs, *_ = np.linalg.lstsq(design, p[:, 2], rcond=None)
        residual = p[:, 2] - design @ coeffs
        rms = float(np.sqrt(np.mean(residual**2)))
        return cls(kind, tuple(float(c) for c in coeffs), rms, len(p))

    def z_at(self, x: float, y: float) -> float:
        """Estimated surface height (mm) at (x, y)."""
        row = _design(np.array([x]), np.array([y]), self.kind)[0]
        return float(row @ np.asarray(self.coeffs))


def _design(x: np.ndarray, y: np.ndarray, kind: Fit) -> np.ndarray:
    columns = [np.ones_like(x), x, y]
    if kind == "bilinear":
        columns.append(x * y)
    elif kind == "quadratic":
        columns += [x * x, x * y, y * y]
    return np.column_stack(columns)


def load_points(path: str | Path) -> list[list[float]]:
    """Touch-off points from a jog recording (YAML): every entry whose label starts with
    ``touch`` (``touch``, ``touch-1``, ``touchoff A1``...), as ``[x, y, z]``."""
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    entries = data.get("points", []) if isinstance(data, dict) else []
    points = []
    for entry in entries:
        label = str(entry.get("label", ""))
        if label.lower().startswith("touch"):
            points.append([float(entry["x"]), float(entry["y"]), float(entry["z"])])
    return points
