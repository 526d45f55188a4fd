"""Framing, synthetic films, repair and metrics: the plumbing around the network."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sdcnn_helpers import MM_PER_PX, disc

from labflow.geometry import ContactRules, MaskRegion, Pose, check_contact, check_contacts
from labflow_sdcnn.framing import GRID, film_region, frame_mask
from labflow_sdcnn.metrics import hull_coverage, score_film, summarise
from labflow_sdcnn.repair import repair
from labflow_sdcnn.shapes import HELD_OUT_MIX, TRAIN_MIX, make_films

RULES = ContactRules()
PX_RULES = RULES.in_units(1 / MM_PER_PX)


def test_framing_maps_back_and_forth_and_keeps_the_scale():
    mask = disc(40, centre=(120.0, 80.0))
    f = frame_mask(mask, MM_PER_PX, RULES)
    pts = np.array([[120.0, 80.0], [100.5, 93.25]])
    assert np.allclose(f.to_input(f.to_canonical(pts)), pts)
    centre = f.to_canonical(np.array([120.0, 80.0]))
    assert np.allclose(centre, (GRID - 1) / 2, atol=1.0)  # the film sits in the middle
    assert f.probe_px == pytest.approx(RULES.contact_length / MM_PER_PX * f.scale)
    # Occupancy is 1 inside, 0 far outside; the prior is highest in the middle.
    assert f.image[0, 32, 32] == 1.0 and f.image[0, 0, 0] == 0.0
    assert f.prior.max() == f.prior[14:18, 14:18].max() and f.prior[0, 0] == 0.0


def test_framing_an_empty_mask_gives_none_and_picks_the_largest_blob():
    assert frame_mask(np.zeros((50, 50), bool), MM_PER_PX, RULES) is None
    two = disc(30, centre=(60.0, 60.0)) | disc(8, centre=(170.0, 170.0))
    f = frame_mask(two, MM_PER_PX, RULES)
    assert f.components == 2
    assert f.area_px == pytest.approx(disc(30, centre=(60.0, 60.0)).sum())


def test_synthetic_films_are_deterministic_sized_and_distinct():
    a = make_films(TRAIN_MIX, 12, seed=5)
    b = make_films(TRAIN_MIX, 4, seed=5, start=8)
    assert all(np.array_equal(x.mask, y.mask) for x, y in zip(a[8:], b, strict=True))
    for f in a:
        area_mm2 = f.mask.sum() * MM_PER_PX**2
        assert area_mm2 == pytest.approx(math.pi * f.diameter_mm**2 / 4, rel=0.05)
        assert not f.mask[0].any() and not f.mask[:, -1].any()  # inside the crop
    held = make_films(HELD_OUT_MIX, 60, seed=5)
    assert {"egg", "peanut"} & {f.kind for f in held}  # families never trained on
    assert not np.array_equal(held[0].mask, a[0].mask)


def test_the_cut_region_gives_the_same_verdicts_as_the_whole_mask():
    films = make_films(HELD_OUT_MIX, 6, seed=11)
    rng = np.random.default_rng(0)
    for film in films:
        whole, cut = MaskRegion(film.mask), film_region(film.mask)
        ys, xs = np.nonzero(film.mask)
        for _ in range(40):
            i = rng.integers(len(xs))
            pose = Pose(xs[i] + rng.uniform(-1, 1), ys[i] + rng.uniform(-1, 1),
                        rng.uniform(-5, 50))
            assert bool(check_contact(pose, whole, (), PX_RULES)) == bool(
                check_contact(pose, cut, (), PX_RULES))


def test_repair_moves_invalid_poses_a_little_and_keeps_valid_ones():
    mask = disc(60)
    region = film_region(mask)
    good = Pose(99.5, 80.0, 10.0)
    too_close = Pose(99.5, 81.0, 10.0)  # 1 px from the first: breaks the separation rule
    off_edge = Pose(150.0, 99.5, 0.0)  # its end leaves the film
    assert [bool(v) for v in check_contacts([good, too_close, off_edge], region, PX_RULES)] == [
        True, False, False]
    fixed = repair([good, too_close, off_edge], region, PX_RULES)
    assert len(fixed) == 3 and fixed[0] == good
    assert all(check_contacts(fixed, MaskRegion(mask), PX_RULES))
    assert math.hypot(fixed[1].x - too_close.x, fixed[1].y - too_close.y) < 8
    assert math.hypot(fixed[2].x - off_edge.x, fixed[2].y - off_edge.y) < 20


def test_repair_replaces_non_finite_poses_and_drops_what_cannot_fit():
    big = film_region(disc(60))
    fixed = repair([Pose(float("nan"), 0.0, 0.0)], big, PX_RULES)
    assert len(fixed) == 1 and all(check_contacts(fixed, big, PX_RULES))
    # A 4 mm film: no 4.5 mm contact fits with 0.5 mm clearance.
    small = film_region(disc(2.0 / MM_PER_PX))
    assert repair([Pose(99.5, 99.5, 0.0)], small, PX_RULES) == []


def test_hull_coverage_and_scores_on_a_hand_made_case():
    # Two parallel contacts 10 px apart, 20 px long: a 20 x 10 rectangle.
    poses = [Pose(50.0, 50.0, 0.0), Pose(50.0, 60.0, 0.0)]
    assert hull_coverage(poses, 20.0, 400.0) == pytest.approx(200.0 / 400.0)
    assert hull_coverage(poses[:1], 20.0, 400.0) == 0.0
    mask = disc(60)
    inside = Pose(99.5, 90.0, 0.0)
    outside = Pose(190.0, 99.5, 0.0)
    s = score_film(mask, [inside, outside], 3, MM_PER_PX, RULES)
    assert (s.k, s.valid, s.angular_var) == (3, 1, 0.0)  # the missing third counts invalid
    summary = summarise([s, score_film(mask, [inside], 1, MM_PER_PX, RULES)])
    assert summary.valid_rate == pytest.approx(2 / 4) and summary.all_valid_rate == 0.5


def test_repair_finds_the_few_poses_that_fit_a_film_with_barely_room():
    import cv2

    # A 5.6 x 2.6 mm ellipse at 22 deg: only contacts close to its long axis fit, between
    # the coarse search grid's 4-degree steps.
    mask = np.zeros((200, 200), np.uint8)
    cv2.ellipse(mask, (100, 100), (24, 11), 22, 0, 360, 1, -1)
    fixed = repair([Pose(100.0, 100.0, 0.0)], film_region(mask), PX_RULES)
    assert len(fixed) == 1 and all(check_contacts(fixed, MaskRegion(mask), PX_RULES))
    assert abs(fixed[0].theta_deg - 22) < 3


def test_repair_does_not_repeat_a_fine_search_that_found_nothing(monkeypatch):
    import labflow_sdcnn.repair as repair_module

    # A 4 mm film holds no contact: each pose gets its coarse search, but the fine search
    # (by depth, the same for every pose while nothing is accepted) runs once.
    calls = []
    real = repair_module._first_passing
    monkeypatch.setattr(repair_module, "_first_passing",
                        lambda *a: calls.append(1) or real(*a))
    small = film_region(disc(2.0 / MM_PER_PX))
    assert repair([Pose(99.5, 99.5, 0.0)] * 3, small, PX_RULES) == []
    assert len(calls) == 3 + 1
