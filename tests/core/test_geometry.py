"""The contact-validity check on hand-made cases, in mm and in pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import (
    ContactRules,
    MaskRegion,
    PixelFrame,
    PolygonRegion,
    Pose,
    check_contact,
    check_contacts,
    segment_distance,
)

SQUARE = PolygonRegion(np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float))
RULES = ContactRules()  # 4.5 mm probe, 0.5 mm edge and separation, yaw [0, 44]


def test_centred_contact_is_valid():
    assert check_contact(Pose(5, 5, 0), SQUARE, rules=RULES).ok


def test_clearance_is_exact_at_the_limit():
    # Ends at x = 5 +- 2.25; the segment sits 0.5 mm from the bottom edge: just valid.
    assert check_contact(Pose(5, 0.5, 0), SQUARE).ok
    too_close = check_contact(Pose(5, 0.49, 0), SQUARE)
    assert not too_close.ok and "edge" in too_close.reason


def test_edge_touching_and_crossing_contacts_are_invalid():
    touching = check_contact(Pose(5, 0.0, 0), SQUARE)  # lies on the edge
    crossing = check_contact(Pose(9.5, 5, 0), SQUARE)  # pokes out through x = 10
    outside = check_contact(Pose(20, 20, 0), SQUARE)
    assert not touching.ok and not crossing.ok and not outside.ok
    assert "leaves" in crossing.reason and "leaves" in outside.reason


def test_yaw_range_is_enforced_both_ways():
    assert check_contact(Pose(5, 5, 44.0), SQUARE).ok
    assert check_contact(Pose(5, 5, 0.0), SQUARE).ok
    for yaw in (44.01, -0.5, 90.0):
        verdict = check_contact(Pose(5, 5, yaw), SQUARE)
        assert not verdict.ok and "yaw" in verdict.reason


def test_non_finite_pose_is_invalid():
    assert not check_contact(Pose(math.nan, 5, 0), SQUARE).ok


def test_concave_dent_is_respected():
    # A U shape: the notch comes down from the top between x = 4 and 6 to y = 3.
    u = PolygonRegion(
        np.array([[0, 0], [10, 0], [10, 10], [6, 10], [6, 3], [4, 3], [4, 10], [0, 10]], float)
    )
    assert check_contact(Pose(5, 1.5, 0), u).ok  # under the notch
    crossing_notch = check_contact(Pose(5, 6, 0), u)  # midpoint in the notch: outside
    assert not crossing_notch.ok
    # Both ends inside the arms, middle crossing the notch: still invalid.
    assert not check_contact(Pose(5, 6, 0), u, rules=ContactRules(contact_length=8.0)).ok


def test_separation_between_contacts():
    first = Pose(5, 5, 0)
    assert check_contact(Pose(5, 5.5, 0), SQUARE, [first]).ok  # 0.5 apart: allowed
    near = check_contact(Pose(5, 5.3, 0), SQUARE, [first])
    assert not near.ok and "contact 0" in near.reason
    crossing = check_contact(Pose(5, 5, 40), SQUARE, [first])  # crosses at the centre
    assert not crossing.ok


def test_check_contacts_keeps_the_earlier_of_two_clashing_poses():
    verdicts = check_contacts([Pose(5, 5, 0), Pose(5, 5.2, 0), Pose(5, 7, 0)], SQUARE)
    assert [v.ok for v in verdicts] == [True, False, True]


def test_fixed_contacts_are_obstacles_the_check_names():
    fixed = [Pose(5, 5, 0)]
    # Too close to the fixed contact: invalid, and the reason says it was the fixed one.
    near = check_contact(Pose(5, 5.3, 0), SQUARE, rules=RULES, fixed=fixed)
    assert not near.ok and "fixed contact 0" in near.reason
    # check_contacts judges every pose against the fixed ones too, and gives them no verdict.
    verdicts = check_contacts([Pose(5, 5.2, 0), Pose(5, 7, 0), Pose(5, 7.3, 0)], SQUARE,
                              RULES, fixed=fixed)
    assert [v.ok for v in verdicts] == [False, True, False]
    assert "fixed contact" in verdicts[0].reason and "fixed" not in verdicts[2].reason
    # Without fixed contacts the same poses pass as before.
    assert check_contacts([Pose(5, 5.2, 0)], SQUARE, RULES)[0].ok


def test_segment_distance_cases():
    a, b = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    assert segment_distance(a, b, np.array([0.0, 1.0]), np.array([1.0, 1.0])) == pytest.approx(1)
    assert segment_distance(a, b, np.array([0.5, -1.0]), np.array([0.5, 1.0])) == 0.0
    assert segment_distance(a, b, np.array([2.0, 0.0]), np.array([3.0, 0.0])) == pytest.approx(1)


def _disc_mask(n: int, radius_px: float) -> np.ndarray:
    yy, xx = np.mgrid[0:n, 0:n]
    c = (n - 1) / 2
    return ((xx - c) ** 2 + (yy - c) ** 2 <= radius_px**2).astype(np.uint8)


def test_mask_region_agrees_with_the_polygon_it_rasterises():
    # A 6 mm disc at 0.117 mm/px (the predictor scale), checked in pixels.
    mm_per_px = 0.117
    n, r_px = 200, 3.0 / mm_per_px
    mask_region = MaskRegion(_disc_mask(n, r_px))
    c = (n - 1) / 2
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    poly = PolygonRegion(np.column_stack([c + r_px * np.cos(t), c + r_px * np.sin(t)]))
    rules = RULES.in_units(1 / mm_per_px)
    rng = np.random.default_rng(0)
    disagree = 0
    for _ in range(300):
        pose = Pose(c + rng.uniform(-30, 30), c + rng.uniform(-30, 30), rng.uniform(0, 44))
        a = mask_region.clearance(*pose.endpoints(rules.contact_length))
        b = poly.clearance(*pose.endpoints(rules.contact_length))
        if b >= 0:  # inside: the distances agree within the rasterisation
            assert a == pytest.approx(b, abs=0.75)
        else:  # partly outside: both say so (a negative value's size is not specified)
            assert a < 0.75
        disagree += (
            check_contact(pose, mask_region, rules=rules).ok
            != check_contact(pose, poly, rules=rules).ok
        )
    assert disagree <= 6  # only poses within a pixel of the clearance limit may differ


def test_mask_region_in_a_frame_works_in_mm():
    frame = PixelFrame(origin=(100.0, 50.0), mm_per_px=0.1)
    region = MaskRegion(_disc_mask(101, 40), frame)  # r = 4 mm around (105, 55)
    assert check_contact(Pose(105, 55, 10), region).ok
    assert not check_contact(Pose(108, 55, 0), region).ok
    assert region.area() == pytest.approx(math.pi * 16, rel=0.02)


def test_rules_scale_to_pixels():
    px = ContactRules().in_units(1 / 0.117)
    assert px.contact_length == pytest.approx(4.5 / 0.117)
    assert px.yaw_max_deg == 44.0


def test_exact_distance_transform_equals_scipy_and_repeats():
    from scipy.ndimage import distance_transform_edt

    from labflow.geometry import exact_edt

    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[:120, :130]
    for _ in range(20):
        cx, cy, r = rng.uniform(20, 100), rng.uniform(20, 100), rng.uniform(3, 50)
        mask = np.pad(((xx - cx) ** 2 + (yy - cy) ** 2 < r**2) ^ (rng.random(xx.shape) < 0.03), 1)
        for binary in (mask, ~mask):
            ours = exact_edt(binary.astype(np.uint8))
            assert np.array_equal(ours, distance_transform_edt(binary))
            assert np.array_equal(ours, exact_edt(binary.astype(np.uint8)))


def test_empty_mask_region_is_outside_everywhere():
    region = MaskRegion(np.zeros((10, 10), bool))
    assert (region.signed_distance(np.array([[5.0, 5.0], [0.0, 0.0]])) < -100).all()


def test_grid_read_equals_the_point_read_everywhere():
    yy, xx = np.mgrid[:40, :50]
    region = MaskRegion((xx - 25) ** 2 + (yy - 20) ** 2 < 15**2, PixelFrame((3.0, -2.0), 0.25))
    xs = np.linspace(1.0, 18.0, 37)  # runs past both edges of the raster
    ys = np.linspace(-3.5, 9.0, 29)
    grid = np.stack(np.meshgrid(xs, ys), -1)
    assert np.array_equal(region.signed_distance_grid(xs, ys), region.signed_distance(grid))


def test_a_region_knows_its_area_centroid():
    # An L of two unit squares and one more: the centroid is pulled towards the long arm.
    ell = PolygonRegion(np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float))
    assert ell.centroid() == pytest.approx([5 / 6, 5 / 6])
    # The same L as a mask, 10 px per unit, in a frame whose origin is offset.
    mask = np.zeros((20, 20), bool)
    mask[:10, :] = True
    mask[:, :10] = True
    frame = PixelFrame(origin=(5.0, 3.0), mm_per_px=0.1)
    # 5/6 of a unit from the L's outer edges, which lie half a pixel before pixel 0's centre.
    at = 0.1 * (10 * 5 / 6 - 0.5)
    assert MaskRegion(mask, frame).centroid() == pytest.approx([5.0 + at, 3.0 + at])
    with pytest.raises(ValueError, match="no centroid"):
        MaskRegion(np.zeros((3, 3), bool)).centroid()
