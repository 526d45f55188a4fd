"""Rectification: camera frames and pixels to the robot frame and back."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.errors import UsageError
from labflow.geometry import PixelFrame
from labflow.protocols import Image
from labflow_vision.rectify import Rectifier
from labflow_vision.scoring import score
from labflow_vision.segment import ClassicalSegmenter


@pytest.fixture(scope="module")
def rectifier(sim_calibration):
    return Rectifier(sim_calibration, mm_per_px=0.1)


def test_pixels_round_trip_and_the_axes_are_the_robots(rectifier, camera):
    px = np.random.default_rng(0).uniform([30, 30], [1370, 870], (200, 2))
    assert np.abs(rectifier.to_camera(rectifier.to_rectified(px)) - px).max() < 1e-6
    # One mm along robot X is 10 rectified pixels along x, and nothing along y.
    xy = np.array([[40.0, 30.0], [41.0, 30.0], [40.0, 31.0]])
    r = rectifier.frame.to_px(xy)
    assert np.allclose(r[1] - r[0], [10, 0]) and np.allclose(r[2] - r[0], [0, 10])
    # And a rectified pixel lands where the true camera sees that robot point.
    seen = camera.model.robot_to_pixel(rectifier.frame.to_mm(np.array([[300.0, 200.0]])))
    assert np.abs(rectifier.to_camera(np.array([[300.0, 200.0]])) - seen).max() < 1.5


def test_a_rectified_frame_shows_each_film_where_the_robot_finds_it(rectifier, frame, slide):
    out = rectifier.rectify_image(Image(frame))
    assert isinstance(out.frame, PixelFrame) and out.frame.mm_per_px == 0.1
    assert out.pixels.shape[:2] == rectifier.shape and out.pixels.dtype == np.uint8
    seg = ClassicalSegmenter().find(out.pixels, 10.0)
    # Truth in the rectified grid: the film under each pixel's robot point.
    h, w = rectifier.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    truth = slide.film_index_at(out.frame.to_mm(np.stack([jj, ii], axis=-1))) + 1
    s = score(truth.astype(np.uint16), seg.labels)
    assert s.found == len(slide.films) and s.spurious == 0
    assert np.median(s.iou) > 0.97
    for i, label in enumerate(s.match):
        rows, cols = np.nonzero(seg.labels == label)
        centre = out.frame.to_mm(np.array([cols.mean(), rows.mean()]))
        true_centre = slide.films[i].outline.vertices.mean(0)
        assert np.hypot(*(centre - true_centre)) < 0.15


def test_bad_scales_are_refused(sim_calibration):
    with pytest.raises(UsageError, match="positive"):
        Rectifier(sim_calibration, mm_per_px=0.0)
    with pytest.raises(UsageError, match="too large"):
        Rectifier(sim_calibration, mm_per_px=0.001)
    with pytest.raises(UsageError, match="empty"):
        Rectifier(sim_calibration, 0.1, bounds_mm=(10, 10, 5, 20))
