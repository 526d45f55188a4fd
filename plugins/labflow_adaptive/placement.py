"""Where extra contacts add most: far from the film's contacts, or over its uncovered part."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from labflow.geometry import Pose, point_segment_distance

COVER_MM_PER_PX = 0.1  # the raster a film's coverage is judged on


def farthest(candidates: Sequence[Pose], existing: Sequence[Pose], n: int) -> list[Pose]:
    """``n`` of ``candidates``, each in turn the one farthest (centre to centre) from every
    existing contact and every one picked before it."""
    chosen: list[Pose] = []
    left = list(candidates)
    while left and len(chosen) < n:
        taken = [*existing, *chosen]
        if not taken:
            chosen.append(left.pop(0))
            continue
        at = np.array([[p.x, p.y] for p in taken])
        gaps = [float(np.min(np.hypot(at[:, 0] - c.x, at[:, 1] - c.y))) for c in left]
        chosen.append(left.pop(int(np.argmax(gaps))))
    return chosen


def film_points(region: object) -> np.ndarray:
    """Centres (N x 2, mm) of the film's cells on a ``COVER_MM_PER_PX`` raster."""
    from labflow_maps.interpolate import region_raster

    mask, frame = region_raster(region, COVER_MM_PER_PX)
    ys, xs = np.nonzero(mask)
    return frame.to_mm(np.column_stack([xs, ys]).astype(float))


def distance_to_contacts(points: np.ndarray, poses: Sequence[Pose],
                         probe_mm: float) -> np.ndarray:
    """Each point's distance (mm) to the nearest contact segment (inf with none)."""
    best = np.full(len(points), np.inf)
    for pose in poses:
        a, b = pose.endpoints(probe_mm)
        best = np.minimum(best, point_segment_distance(points, a, b))
    return best


def most_cover(candidates: Sequence[Pose], existing: Sequence[Pose], n: int,
               points: np.ndarray, radius_mm: float, probe_mm: float) -> list[Pose]:
    """``n`` of ``candidates``, each in turn the one that brings the most of the film's
    uncovered ``points`` within ``radius_mm`` of a contact (none once nothing is gained)."""
    uncovered = distance_to_contacts(points, existing, probe_mm) > radius_mm
    chosen: list[Pose] = []
    left = list(candidates)
    while left and len(chosen) < n:
        reach = [distance_to_contacts(points, [c], probe_mm) <= radius_mm for c in left]
        gains = [int(np.count_nonzero(r & uncovered)) for r in reach]
        best = int(np.argmax(gains))
        if gains[best] == 0:
            break
        uncovered &= ~reach[best]
        chosen.append(left.pop(best))
    return chosen
