"""Registration: where a slide lies on the bed against where it was imaged, from two looks.

The films' centroids from the imaging station's look (the films the plan was made on) are
matched to the centroids the bed camera sees after the exchange, one to one by mutual nearest
neighbour, and a rigid motion (rotation + shift, no scale) is fitted to the pairs by least
squares. Matches that the fit leaves far off (a film the second look split, merged or missed,
a speck taken for a film) are dropped one at a time and the fit is repeated, so a missing or
extra film does not pull the answer. Both looks go through the same camera and calibration,
so a calibration's own error largely cancels in their difference.

A :class:`RigidMotion` maps imaged robot-frame points to where they lie on the bed: every
planned pose (position and yaw) and every film region moves by it before the first contact.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame, Pose, Region


@dataclass(frozen=True)
class RigidMotion:
    """``p -> R(rotation_deg) p + shift``, in robot mm (yaw from +X toward +Y)."""

    rotation_deg: float = 0.0
    shift: tuple[float, float] = (0.0, 0.0)

    def _rot(self) -> np.ndarray:
        t = math.radians(self.rotation_deg)
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s], [s, c]])

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> RigidMotion:
        """The motion a :meth:`Registration.record` describes (``summary.json``)."""
        c = np.asarray(record["center_mm"], float)
        turn = cls(float(record["rotation_deg"]))
        t = c + [float(record["dx_mm"]), float(record["dy_mm"])] - turn.apply(c)
        return cls(turn.rotation_deg, (float(t[0]), float(t[1])))

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Points (..., 2) moved."""
        return np.asarray(xy, float) @ self._rot().T + np.asarray(self.shift)

    def inverse(self) -> RigidMotion:
        back = -(self._rot().T @ np.asarray(self.shift))
        return RigidMotion(-self.rotation_deg, (float(back[0]), float(back[1])))

    def pose(self, pose: Pose) -> Pose:
        x, y = self.apply(np.array([pose.x, pose.y]))
        return Pose(float(x), float(y), pose.theta_deg + self.rotation_deg)

    def region(self, region: Region) -> Region:
        return MovedRegion(region, self)


class MovedRegion:
    """A film region carried by a rigid motion: distances are the original's, exactly.

    For whatever draws or maps a film over a grid, a moved mask region also offers ``mask``
    and ``frame``: its mask resampled onto a grid in the new place, at its own pixel size.
    """

    def __init__(self, region: Region, motion: RigidMotion) -> None:
        self.region, self.motion = region, motion
        self._back = motion.inverse()
        self._raster: tuple[np.ndarray, PixelFrame] | None = None

    def clearance(self, a: np.ndarray, b: np.ndarray) -> float:
        return self.region.clearance(self._back.apply(a), self._back.apply(b))

    def area(self) -> float:
        return self.region.area()

    @property
    def mask(self) -> np.ndarray:
        return self._rastered()[0]

    @property
    def frame(self) -> PixelFrame:
        return self._rastered()[1]

    def _rastered(self) -> tuple[np.ndarray, PixelFrame]:
        import cv2

        if self._raster is None:
            inner = self.region
            if not isinstance(inner, MaskRegion):
                raise AttributeError("only a moved mask region has a mask")
            h, w = inner.mask.shape
            step = inner.frame.mm_per_px
            corners = inner.frame.to_mm(np.array([[-1, -1], [w, -1], [-1, h], [w, h]], float))
            moved = self.motion.apply(corners)
            lo, hi = moved.min(0), moved.max(0)
            frame = PixelFrame((float(lo[0]), float(lo[1])), step)
            shape = (int(math.ceil((hi[1] - lo[1]) / step)) + 1,
                     int(math.ceil((hi[0] - lo[0]) / step)) + 1)
            # New pixel -> mm -> back through the motion -> the original mask's pixel: affine.
            px = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
            src = inner.frame.to_px(self._back.apply(frame.to_mm(px)))
            affine = np.column_stack([src[1] - src[0], src[2] - src[0], src[0]])
            score = cv2.warpAffine(inner.mask.astype(np.float32), affine, shape[::-1],
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            self._raster = (score > 0.5, frame)
        return self._raster


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> RigidMotion:
    """The least-squares rotation and shift taking points ``src`` (n, 2) onto ``dst``."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    # For 2-D the optimum angle has a closed form: atan2 of the summed cross and dot products.
    angle = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
                       float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    motion = RigidMotion(math.degrees(angle))
    t = md - motion.apply(ms)
    return RigidMotion(motion.rotation_deg, (float(t[0]), float(t[1])))


def mutual_nearest(a: np.ndarray, b: np.ndarray, gate_mm: float) -> list[tuple[int, int]]:
    """Pairs (i, j): a[i] and b[j] are each other's nearest, no further apart than the gate."""
    if not len(a) or not len(b):
        return []
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    ab, ba = d.argmin(1), d.argmin(0)
    return [(i, int(j)) for i, j in enumerate(ab) if ba[j] == i and d[i, j] <= gate_mm]


@dataclass(frozen=True)
class Registration:
    """The measured motion of one slide from its imaged pose to the bed, and how well it fits.

    ``dx_mm``, ``dy_mm`` are the shift of ``center_mm`` (the matched films' mean centroid as
    imaged), ``rotation_deg`` the rotation about it; ``residual_mm`` the fit's RMS over the
    ``films_matched`` films kept, of ``films_imaged`` imaged and ``films_seen`` seen on the bed.
    """

    motion: RigidMotion
    center_mm: tuple[float, float]
    residual_mm: float
    films_matched: int
    films_imaged: int
    films_seen: int

    @property
    def shift_at_center(self) -> tuple[float, float]:
        c = np.asarray(self.center_mm)
        d = self.motion.apply(c) - c
        return float(d[0]), float(d[1])

    def record(self) -> dict[str, Any]:
        dx, dy = self.shift_at_center
        return {"dx_mm": round(dx, 4), "dy_mm": round(dy, 4),
                "rotation_deg": round(self.motion.rotation_deg, 4),
                "residual_mm": round(self.residual_mm, 4),
                "films_matched": self.films_matched, "films_imaged": self.films_imaged,
                "films_seen": self.films_seen,
                "center_mm": [round(v, 3) for v in self.center_mm]}


def register(imaged: Mapping[str, tuple[float, float]], seen: np.ndarray, *,
             gate_mm: float, outlier_mm: float, min_films: int) -> Registration | str:
    """Fit the motion from ``imaged`` centroids (by film id) to the ``seen`` ones (m, 2).

    Returns the registration, or one line saying why there is none (too few films matched).
    The first match allows ``gate_mm`` of motion; after a fit, films are re-matched within
    ``outlier_mm`` of where the fit puts them, and the worst are dropped until every kept
    film lies within ``outlier_mm``.
    """
    src_all = np.array([imaged[k] for k in imaged], float).reshape(-1, 2)
    seen = np.asarray(seen, float).reshape(-1, 2)
    pairs = mutual_nearest(src_all, seen, gate_mm)
    motion = RigidMotion()
    for _ in range(3):  # match, fit, and match again where the fit says the films are
        if len(pairs) < min_films:
            break
        motion = fit_rigid(src_all[[i for i, _ in pairs]], seen[[j for _, j in pairs]])
        pairs = mutual_nearest(motion.apply(src_all), seen, 2 * outlier_mm)
    while len(pairs) >= min_films:
        src, dst = src_all[[i for i, _ in pairs]], seen[[j for _, j in pairs]]
        motion = fit_rigid(src, dst)
        err = np.linalg.norm(motion.apply(src) - dst, axis=1)
        worst = int(err.argmax())
        if err[worst] <= outlier_mm or len(pairs) == min_films:
            break
        del pairs[worst]
    if len(pairs) < min_films:
        return (f"only {len(pairs)} of {len(src_all)} imaged films matched on the bed "
                f"({len(seen)} seen; at least {min_films} needed)")
    src, dst = src_all[[i for i, _ in pairs]], seen[[j for _, j in pairs]]
    residual = float(np.sqrt(np.mean(np.sum((motion.apply(src) - dst) ** 2, axis=1))))
    center = src.mean(0)
    return Registration(motion, (float(center[0]), float(center[1])), residual, len(pairs),
                        len(src_all), len(seen))
