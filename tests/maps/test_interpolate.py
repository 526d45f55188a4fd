"""Gaussian interpolation over a film's mask, on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.geometry import PixelFrame, PolygonRegion, Pose
from labflow_maps.interpolate import gaussian_map, region_raster


def _square(n: int = 60, step: float = 0.1) -> tuple[np.ndarray, PixelFrame]:
    mask = np.zeros((n, n), bool)
    mask[5:-5, 5:-5] = True
    return mask, PixelFrame((0.0, 0.0), step)


def _segment(pose: Pose) -> np.ndarray:
    return np.array(pose.endpoints(4.5))[None]


def test_one_value_fills_the_mask_and_nothing_else():
    mask, frame = _square()
    out = gaussian_map(mask, frame, _segment(Pose(3.0, 3.0, 0.0)), np.array([2.5e-8]), 1.0)
    assert out.dtype == np.float32 and out.shape == mask.shape
    assert np.allclose(out[mask], 2.5e-8, rtol=1e-6)
    assert np.isnan(out[~mask]).all()


def test_two_values_change_monotonically_between_the_contacts():
    mask, frame = _square()
    seg = np.concatenate([_segment(Pose(3.0, 1.5, 0.0)), _segment(Pose(3.0, 4.5, 0.0))])
    out = gaussian_map(mask, frame, seg, np.array([1.0, 3.0]), 1.0)
    column = out[15:46, 30]  # y from 1.5 to 4.5 mm at x = 3 mm
    assert np.all(np.diff(column) > 0)
    other = np.exp(-0.5 * 3.0**2)  # weight of the contact 3 mm away, sigma 1 mm
    assert column[0] == pytest.approx((1.0 + 3.0 * other) / (1 + other), rel=1e-4)
    assert column[-1] == pytest.approx((3.0 + 1.0 * other) / (1 + other), rel=1e-4)
    assert out[30, 30] == pytest.approx(2.0, abs=1e-4)  # halfway, by symmetry


def test_weights_follow_the_segment_not_its_midpoint():
    # A point 2 mm along one contact's line is nearer that contact's segment than the other's
    # midpoint-to-midpoint geometry would say: it takes that contact's value.
    mask, frame = _square(80)
    seg = np.concatenate([_segment(Pose(4.0, 2.0, 0.0)), _segment(Pose(4.0, 5.0, 0.0))])
    out = gaussian_map(mask, frame, seg, np.array([1.0, 2.0]), 0.5)
    near_first_line_end = out[20, 60]  # (6.0, 2.0): on the first segment, 2 mm from its middle
    assert near_first_line_end == pytest.approx(1.0, abs=1e-3)


def test_nan_values_are_left_out_and_no_value_leaves_an_empty_map():
    mask, frame = _square()
    seg = np.concatenate([_segment(Pose(3.0, 3.0, 0.0))] * 2)
    out = gaussian_map(mask, frame, seg, np.array([np.nan, 4.0]), 1.0)
    assert np.allclose(out[mask], 4.0)
    empty = gaussian_map(mask, frame, seg, np.array([np.nan, np.nan]), 1.0)
    assert np.isnan(empty).all()


def test_a_polygon_is_rasterised_cell_by_cell():
    poly = PolygonRegion(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]))
    mask, frame = region_raster(poly, 0.25)
    assert mask.shape == (12, 16) and mask.all()
    tri = PolygonRegion(np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]))
    mask, frame = region_raster(tri, 0.1)
    assert mask.sum() * 0.01 == pytest.approx(tri.area(), rel=0.05)


def test_a_mask_is_resampled_to_the_asked_resolution():
    from labflow.geometry import MaskRegion

    fine = np.zeros((100, 100), bool)
    yy, xx = np.mgrid[:100, :100]
    fine[np.hypot(xx - 50, yy - 50) < 40] = True
    region = MaskRegion(fine, PixelFrame((5.0, 7.0), 0.05))
    mask, frame = region_raster(region, 0.2)
    assert frame.mm_per_px == 0.2
    assert mask.sum() * 0.04 == pytest.approx(region.area(), rel=0.05)
    centre = frame.to_mm(np.argwhere(mask).mean(axis=0)[::-1])
    assert np.allclose(centre, [5.0 + 50 * 0.05, 7.0 + 50 * 0.05], atol=0.1)


# --- line_average_map: a Gaussian process on the contacts as line averages -----------------


def _cells(mask: np.ndarray, frame: PixelFrame) -> np.ndarray:
    ii, jj = np.nonzero(mask)
    return frame.to_mm(np.column_stack([jj, ii]).astype(float))


def _line_mean(out: np.ndarray, frame: PixelFrame, seg: np.ndarray, n: int = 41) -> float:
    t = np.linspace(0, 1, n)[:, None]
    pts = seg[0] + t * (seg[1] - seg[0])
    px = np.rint(frame.to_px(pts)).astype(int)
    return float(np.mean(out[px[:, 1], px[:, 0]]))


def _four_contacts() -> np.ndarray:
    poses = [Pose(3.0, 1.5, 0.0), Pose(3.0, 4.5, 0.0), Pose(1.6, 3.0, 90.0), Pose(4.4, 3.0, 90.0)]
    return np.concatenate([_segment(p) for p in poses])


def test_line_average_map_recovers_a_linear_field_better_than_interpolation():
    from labflow_maps.interpolate import line_average_map

    mask, frame = _square()
    seg = _four_contacts()
    field = lambda p: 1.0 + 0.1 * p[..., 0] - 0.05 * p[..., 1]  # noqa: E731
    readings = field(seg.mean(axis=1))  # a linear field's line average is its midpoint value
    truth = field(_cells(mask, frame))
    gp = line_average_map(mask, frame, seg, readings, 2.0)[mask]
    interpolated = gaussian_map(mask, frame, seg, readings, 1.0)[mask]
    gp_rmse = float(np.sqrt(np.mean((gp - truth) ** 2)))
    interpolated_rmse = float(np.sqrt(np.mean((interpolated - truth) ** 2)))
    assert gp_rmse < 0.5 * interpolated_rmse
    assert gp_rmse < 0.3 * float(truth.std())  # far better than the best flat map


def test_line_average_map_averages_back_to_each_reading_along_its_segment():
    from labflow_maps.interpolate import line_average_map

    mask, frame = _square()
    seg = _four_contacts()
    readings = np.array([1.0, 1.4, 0.9, 1.2])
    out = line_average_map(mask, frame, seg, readings, 2.0)
    assert [_line_mean(out, frame, s) for s in seg] == pytest.approx(readings, abs=0.02)
    # Interpolation does not: each cell on a line is pulled towards the other contacts.
    blurred = gaussian_map(mask, frame, seg, readings, 1.0)
    misses = [abs(_line_mean(blurred, frame, s) - r) for s, r in zip(seg, readings, strict=True)]
    assert max(misses) > 0.05


def test_line_average_map_one_value_nan_and_empty():
    from labflow_maps.interpolate import line_average_map

    mask, frame = _square()
    seg = np.concatenate([_segment(Pose(3.0, 3.0, 0.0)), _segment(Pose(3.0, 4.0, 0.0))])
    out = line_average_map(mask, frame, seg, np.array([np.nan, 4.0]), 2.0)
    assert np.allclose(out[mask], 4.0) and np.isnan(out[~mask]).all()
    assert np.isnan(line_average_map(mask, frame, seg, np.array([np.nan] * 2), 2.0)).all()
    with pytest.raises(ValueError, match="length scale"):
        line_average_map(mask, frame, seg, np.array([1.0, 2.0]), 0.0)
