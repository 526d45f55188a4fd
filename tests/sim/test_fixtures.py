"""The calibration fixtures recover the camera they were made with."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labflow_sim.fixtures import checkerboard_views, point_pairs

PATTERN = (9, 6)


@pytest.fixture(scope="module")
def views(camera):
    return checkerboard_views(camera.model, n_views=8, pattern=PATTERN, seed=3)


@pytest.fixture(scope="module")
def detected(views):
    """Corners found in each photo, as a user's calibration script would find them."""
    found = []
    for view in views:
        grey = cv2.cvtColor(view.image, cv2.COLOR_BGR2GRAY)
        ok, corners = cv2.findChessboardCornersSB(grey, PATTERN)
        found.append(corners.reshape(-1, 2) if ok else None)
    return found


def test_corners_are_found_where_the_model_puts_them(views, detected):
    assert all(c is not None for c in detected)
    for view, corners in zip(views, detected, strict=True):
        # OpenCV may start from either end of the board; both orders are the same grid.
        err = min(np.abs(corners - view.image_points).max(),
                  np.abs(corners[::-1] - view.image_points).max())
        assert err < 0.4


def test_calibrate_camera_recovers_the_intrinsics(camera, views, detected):
    obj = [v.object_points.astype(np.float32) for v in views]
    img = [c.astype(np.float32) for c in detected]
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, camera.model.size, None, None)
    true = camera.model.K
    assert rms < 0.3
    assert K[0, 0] == pytest.approx(true[0, 0], rel=0.005)
    assert K[1, 1] == pytest.approx(true[1, 1], rel=0.005)
    assert abs(K[0, 2] - true[0, 2]) < 8 and abs(K[1, 2] - true[1, 2]) < 8
    assert dist.ravel()[0] == pytest.approx(camera.model.dist[0], abs=0.03)
    # The recovered lens straightens lines: robot-frame lines across the field, seen through
    # the true lens, come out straight when undistorted with the recovered one.
    t = np.linspace(0, 1, 40)[:, None]
    for a, b in (([18, 12], [102, 14]), ([20, 76], [100, 74]), ([18, 12], [20, 76])):
        seen = camera.model.robot_to_pixel(np.array(a) + t * (np.array(b) - np.array(a)))
        assert _line_residual(seen) > 0.8  # the distortion is real
        und = cv2.undistortPoints(seen.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
        assert _line_residual(und) < 0.25


def _line_residual(pts: np.ndarray) -> float:
    """Largest distance (px) of points from their best-fit straight line."""
    centred = pts - pts.mean(0)
    normal = np.linalg.svd(centred)[2][1]
    return float(np.abs(centred @ normal).max())


def test_board_poses_vary_enough_to_calibrate(views):
    normals = np.array([v.R[:, 2] for v in views])
    tilts = np.degrees(np.arccos(np.abs(normals[:, 2])))
    assert tilts.min() >= 14 and tilts.max() > 25
    assert len({tuple(np.round(v.origin)) for v in views}) == len(views)


def test_point_pairs_give_the_plane_mapping_within_their_noise(camera):
    m = camera.model
    pairs = point_pairs(m, n=15, noise_mm=0.05, seed=4)
    assert pairs.image_px.shape == (15, 2)
    spread = pairs.image_px.max(0) - pairs.image_px.min(0)
    assert (spread > 0.7 * np.array(m.size)).all()  # around the field, not bunched
    noise = pairs.robot_mm - pairs.robot_true_mm
    assert 0.02 < noise.std() < 0.09
    # Exact on the image side: they are the model's own projections.
    assert np.abs(m.robot_to_pixel(pairs.robot_true_mm) - pairs.image_px).max() < 1e-9
    # With the intrinsics, a homography from the noisy pairs maps pixels to the robot frame
    # to within the noise, everywhere in the field.
    und = cv2.undistortPoints(pairs.image_px.reshape(-1, 1, 2), m.K, m.dist, P=m.K)
    H, _ = cv2.findHomography(und.reshape(-1, 2), pairs.robot_mm, 0)
    rng = np.random.default_rng(5)
    probe = rng.uniform([30, 30], [1370, 870], (200, 2))
    probe_und = cv2.undistortPoints(probe.reshape(-1, 1, 2), m.K, m.dist, P=m.K).reshape(-1, 2)
    mapped = cv2.perspectiveTransform(probe_und.reshape(-1, 1, 2), H).reshape(-1, 2)
    err = np.linalg.norm(mapped - m.pixel_to_robot(probe), axis=1)
    assert err.max() < 0.1 and np.sqrt((err**2).mean()) < 0.05
    # Without undistorting first, the same fit is visibly worse.
    H_raw, _ = cv2.findHomography(pairs.image_px, pairs.robot_mm, 0)
    raw = cv2.perspectiveTransform(probe.reshape(-1, 1, 2), H_raw).reshape(-1, 2)
    assert np.linalg.norm(raw - m.pixel_to_robot(probe), axis=1).max() > 3 * err.max()


def test_fixture_inputs_are_checked(camera):
    with pytest.raises(ValueError, match="at least 4"):
        point_pairs(camera.model, n=3)
    with pytest.raises(ValueError, match="at least one"):
        checkerboard_views(camera.model, n_views=0)
    with pytest.raises(ValueError, match="too large"):
        checkerboard_views(camera.model, n_views=1, square_mm=20.0)
