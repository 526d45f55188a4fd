"""Calibration against a camera whose lens and pose are known exactly (the simulator's)."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.errors import UsageError
from labflow_sim.fixtures import point_pairs
from labflow_vision.calibration import (
    Calibration,
    Intrinsics,
    calibrate,
    calibrate_intrinsics,
    refine_radial,
)
from labflow_vision.mesh import ResidualMesh


def _field_grid(size, margin=40):
    w, h = size
    return np.stack(np.meshgrid(np.linspace(margin, w - margin, 30),
                                np.linspace(margin, h - margin, 20)), -1).reshape(-1, 2)


def test_boards_recover_the_lens(camera, intrinsics):
    true = camera.model
    assert intrinsics.views == 8
    assert intrinsics.rms_px < 0.3
    assert intrinsics.K[0, 0] == pytest.approx(true.K[0, 0], rel=0.005)
    assert intrinsics.K[1, 1] == pytest.approx(true.K[1, 1], rel=0.005)
    # The principal point trades against the camera's tilt, so it is looser than the focus.
    assert np.abs(intrinsics.K[:2, 2] - true.K[:2, 2]).max() < 15
    # Undistorting with the recovered lens agrees with the true lens over the field.
    px = _field_grid(true.size)
    exact = Intrinsics(true.K, true.dist, true.size).undistort(px)
    assert np.abs(intrinsics.undistort(px) - exact).max() < 1.5
    assert np.abs(px - exact).max() > 5  # and there was real distortion to remove


def test_undistort_inverts_distort_exactly(camera):
    lens = Intrinsics(camera.model.K, camera.model.dist, camera.model.size)
    px = _field_grid(camera.model.size, margin=0)
    assert np.abs(lens.distort(lens.undistort(px)) - px).max() < 1e-6
    # The model is OpenCV's: the true camera projects where our distortion says.
    xy = np.random.default_rng(2).uniform([20, 15], [100, 75], (50, 2))
    raw = camera.model.robot_to_pixel(xy)
    und = camera.model.homography() @ np.column_stack([xy, np.ones(len(xy))]).T
    und = (und[:2] / und[2]).T
    assert np.abs(lens.distort(und) - raw).max() < 1e-6


def test_pairs_give_the_robot_frame_within_their_noise(camera, intrinsics):
    m = camera.model
    pairs = point_pairs(m, 15, 0.05, seed=3)
    cal = calibrate(pairs.image_px, pairs.robot_mm, m.size, intrinsics)
    px = _field_grid(m.size)
    err = np.linalg.norm(cal.to_mm(px) - m.pixel_to_robot(px), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.06
    r = cal.report
    assert r["pairs"] == 15
    # Held out, the error is the pairs' own noise (0.05 mm per axis) plus a little.
    assert 0.05 < r["loo_rms_mm"] < 0.12
    assert r["loo_max_mm"] >= r["loo_rms_mm"]
    # Both directions of the map agree.
    assert np.abs(cal.to_px(cal.to_mm(px)) - px).max() < 1e-6


def test_the_plane_model_follows_the_bench(camera, intrinsics):
    """A rigid, metric gantry is fitted as the plane's pose (6 parameters); one whose X axis
    is 2 % long and not square to Y needs the free homography, and gets it."""
    m = camera.model
    pairs = point_pairs(m, 15, 0.02, seed=4)
    rigid = calibrate(pairs.image_px, pairs.robot_mm, m.size, intrinsics, mesh=False)
    assert rigid.report["plane_model"] == "pose"
    gantry = np.array([[1.02, 0.01], [0.0, 1.0]])  # robot mm = gantry @ plane mm
    skewed = pairs.robot_mm @ gantry.T
    cal = calibrate(pairs.image_px, skewed, m.size, intrinsics, mesh=False)
    assert cal.report["plane_model"] == "homography"
    px = _field_grid(m.size)
    err = np.linalg.norm(cal.to_mm(px) - m.pixel_to_robot(px) @ gantry.T, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_radial_refinement_uses_the_pairs_to_fix_a_loose_lens(camera, intrinsics):
    m = camera.model
    # A lens whose k2 is far off but known to be uncertain: the pairs, which reach the
    # corners that the boards did not, pull it back.
    loose = intrinsics.with_radial(intrinsics.dist[0], intrinsics.dist[1] + 0.8)
    loose.radial_sd = (0.01, 0.5)
    pairs = point_pairs(m, 15, 0.05, seed=4)
    refined = refine_radial(loose, pairs.image_px, pairs.robot_mm)
    assert abs(refined.dist[1] - m.dist[1]) < abs(loose.dist[1] - m.dist[1])
    px = _field_grid(m.size)
    truth = m.pixel_to_robot(px)
    errors = []
    for refine in (False, True):
        cal = calibrate(pairs.image_px, pairs.robot_mm, m.size, loose, refine=refine)
        errors.append(np.linalg.norm(cal.to_mm(px) - truth, axis=1))
    assert errors[1].max() < 0.9 * errors[0].max()
    assert np.mean(errors[1] ** 2) < np.mean(errors[0] ** 2)


def _smooth_field(xy: np.ndarray) -> np.ndarray:
    """A known smooth residual (e.g. a gantry out of square, a bowed slide), 0.25 mm peak."""
    x, y = xy[..., 0], xy[..., 1]
    return 0.25 * np.stack([np.sin(2 * np.pi * (x - 20) / 110),
                            np.cos(2 * np.pi * (y - 10) / 90)], axis=-1)


def test_mesh_removes_a_known_smooth_residual(camera):
    m = camera.model
    lens = Intrinsics(m.K, m.dist, m.size)
    pairs = point_pairs(m, 15, 0.05, seed=1)
    robot = pairs.robot_mm + _smooth_field(pairs.robot_true_mm)
    cal = calibrate(pairs.image_px, robot, m.size, lens)
    plain = calibrate(pairs.image_px, robot, m.size, lens, mesh=False)
    assert cal.mesh is not None and plain.mesh is None
    r = cal.report
    assert r["loo_rms_mm"] < 0.7 * r["homography_only_loo_rms_mm"]
    px = _field_grid(m.size, margin=90)  # inside the taught marks
    truth = m.pixel_to_robot(px)
    truth = truth + _smooth_field(truth)
    with_mesh = np.sqrt(np.mean(np.sum((cal.to_mm(px) - truth) ** 2, axis=1)))
    without = np.sqrt(np.mean(np.sum((plain.to_mm(px) - truth) ** 2, axis=1)))
    assert with_mesh < 0.6 * without
    # The inverse map inverts the mesh too.
    assert np.abs(cal.to_px(cal.to_mm(px)) - px).max() < 1e-6


def test_mesh_interpolates_and_inverts():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 100, (20, 2))
    mesh = ResidualMesh(pts, _smooth_field(pts), smoothing=0.0)
    assert np.abs(mesh(pts) - _smooth_field(pts)).max() < 1e-9
    q = rng.uniform(20, 80, (50, 2))
    assert np.abs(mesh.invert(q + mesh(q)) - q).max() < 1e-6


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_a_saved_calibration_maps_exactly_the_same(tmp_path, camera, intrinsics, suffix):
    m = camera.model
    pairs = point_pairs(m, 15, 0.05, seed=2)
    robot = pairs.robot_mm + _smooth_field(pairs.robot_true_mm)
    cal = calibrate(pairs.image_px, robot, m.size, intrinsics)
    loaded = Calibration.load(cal.save(tmp_path / f"cal{suffix}"))
    px = _field_grid(m.size)
    assert np.abs(loaded.to_mm(px) - cal.to_mm(px)).max() < 1e-9
    assert loaded.report == cal.report
    assert (loaded.mesh is None) == (cal.mesh is None)


def test_the_shipped_simulated_bench_calibration_fits_the_simulator(camera, sim_calibration):
    m = camera.model
    assert tuple(sim_calibration.size) == m.size
    px = _field_grid(m.size)
    err = np.linalg.norm(sim_calibration.to_mm(px) - m.pixel_to_robot(px), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.06 and err.max() < 0.2


# --- degenerate input -----------------------------------------------------------------------


def _pairs(n=15, seed=0, camera=None):
    pairs = point_pairs(camera.model, n, 0.05, seed=seed)
    return pairs.image_px, pairs.robot_mm


def test_too_few_pairs_are_refused(camera):
    px, mm = _pairs(5, camera=camera)
    with pytest.raises(UsageError, match="5 point pairs are too few"):
        calibrate(px, mm, camera.model.size)


def test_collinear_pairs_are_refused(camera):
    t = np.linspace(0, 1, 8)[:, None]
    px = np.array([100.0, 100.0]) + t * [1200.0, 700.0]
    mm = np.array([20.0, 15.0]) + t * [80.0, 50.0] + np.random.default_rng(0).normal(0, 1e-3,
                                                                                      (8, 2))
    with pytest.raises(UsageError, match="on one line"):
        calibrate(px, mm, camera.model.size)


def test_a_repeated_mark_is_refused(camera):
    px, mm = _pairs(8, camera=camera)
    px[5] = px[2] + 0.2
    with pytest.raises(UsageError, match="pairs 3 and 6 are the same pixel point"):
        calibrate(px, mm, camera.model.size)


def test_a_photo_without_the_board_is_refused(boards):
    blank = np.random.default_rng(0).normal(128, 3, boards[0].image.shape).astype(np.uint8)
    images = [("board.png", boards[0].image), ("blank.png", blank)]
    with pytest.raises(UsageError, match="blank.png: no 9x6 checkerboard found"):
        calibrate_intrinsics(images, (9, 6), 5.0)
    with pytest.raises(UsageError, match="board.png: no 7x7 checkerboard found"):
        calibrate_intrinsics(images[:1], (7, 7), 5.0)


def test_a_damaged_calibration_file_is_one_line(tmp_path):
    bad = tmp_path / "cal.json"
    bad.write_text('{"format": "labflow-calibration/1", "homography": [[1, 0], [0, 1]]}')
    with pytest.raises(UsageError, match="damaged calibration"):
        Calibration.load(bad)
    (tmp_path / "other.json").write_text("[1, 2, 3]")
    with pytest.raises(UsageError, match="not a labflow calibration"):
        Calibration.load(tmp_path / "other.json")
    with pytest.raises(UsageError, match="no such calibration file"):
        Calibration.load(tmp_path / "missing.json")
