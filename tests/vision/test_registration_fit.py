"""The rigid fit behind per-slide registration: exact on clean points, robust to a missing,
an extra and a mis-seen film, and it says why when too few films match."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.geometry import MaskRegion, PixelFrame, Pose
from labflow_vision.registration import RigidMotion, register

GRID = {f"{r}{c}": (30.0 + 10 * c, 25.0 + 10 * i) for i, r in enumerate("ABCDE")
        for c in range(7)}
LIMITS = {"gate_mm": 4.5, "outlier_mm": 0.3, "min_films": 3}


def _seen(motion: RigidMotion, noise_mm: float = 0.0, seed: int = 0) -> np.ndarray:
    pts = motion.apply(np.array(list(GRID.values())))
    return pts + np.random.default_rng(seed).normal(0, noise_mm, pts.shape)


def test_a_clean_motion_is_found_exactly():
    truth = RigidMotion(0.8, (0.3, -0.25))
    found = register(GRID, _seen(truth), **LIMITS)
    assert not isinstance(found, str)
    assert found.motion.rotation_deg == pytest.approx(0.8, abs=1e-9)
    assert np.allclose(found.motion.shift, truth.shift, atol=1e-9)
    assert found.films_matched == 35 and found.residual_mm < 1e-9


def test_missing_extra_and_misplaced_films_do_not_pull_the_fit():
    truth = RigidMotion(-1.0, (-0.4, 0.35))
    seen = _seen(truth, noise_mm=0.01)
    seen = np.delete(seen, [3, 17], axis=0)  # two films the bed camera missed
    seen[10] += [0.9, -0.6]  # one it saw badly (a merged speck)
    seen = np.vstack([seen, [[35.0, 30.0], [200.0, 5.0]]])  # two specks taken for films
    found = register(GRID, seen, **LIMITS)
    assert not isinstance(found, str)
    assert found.films_matched == 32 and found.films_seen == 35
    assert abs(found.motion.rotation_deg - truth.rotation_deg) < 0.02
    assert np.allclose(found.motion.shift, truth.shift, atol=0.02)
    assert found.residual_mm < 0.02


def test_too_few_films_is_one_line_not_a_fit():
    seen = _seen(RigidMotion(0.2, (0.1, 0.1)))[:2]
    why = register(GRID, seen, **LIMITS)
    assert why == "only 2 of 35 imaged films matched on the bed (2 seen; at least 3 needed)"


def test_poses_and_regions_move_together():
    motion = RigidMotion(1.0, (0.4, -0.2))
    frame = PixelFrame((40.0, 30.0), 0.1)
    region = MaskRegion(np.ones((60, 60), bool), frame)  # a 6 mm square
    pose = Pose(43.0, 33.0, 10.0)
    moved = motion.pose(pose)
    assert moved.theta_deg == pytest.approx(11.0)
    a, b = pose.endpoints(4.5)
    ma, mb = moved.endpoints(4.5)
    assert motion.region(region).clearance(ma, mb) == pytest.approx(region.clearance(a, b))
    back = motion.inverse().apply(motion.apply(np.array([[1.0, 2.0]])))
    assert np.allclose(back, [[1.0, 2.0]])


def test_a_moved_mask_region_rasters_where_it_now_lies():
    # A 4 x 2 mm film turned 1 deg and shifted: its raster (for maps) sits where the motion
    # puts it, with the same area.
    frame = PixelFrame((40.0, 30.0), 0.05)
    mask = np.zeros((60, 100), bool)
    mask[10:50, 10:90] = True
    region = MaskRegion(mask, frame)
    motion = RigidMotion(1.0, (0.37, -0.21))
    moved = motion.region(region)
    raster = MaskRegion(moved.mask, moved.frame)
    assert raster.area() == pytest.approx(region.area(), rel=0.01)
    assert np.allclose(raster.centroid(), motion.apply(region.centroid()), atol=0.01)
