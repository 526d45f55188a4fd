"""Segmentation, films and crops against the simulator's truth, on several looks."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.geometry import MaskRegion, Pose, check_contact
from labflow_sim.render import LOOKS, SimCamera, random_look
from labflow_sim.slide import Slide, SlideConfig
from labflow_vision.films import CROP_MM_PER_PX, CROP_PX, make_films
from labflow_vision.scoring import mask_iou, score
from labflow_vision.segment import ClassicalSegmenter, fill_holes

SEGMENTER = ClassicalSegmenter()


@pytest.fixture(scope="module")
def found(frame, sim_calibration):
    seg = SEGMENTER.find(frame, 1 / sim_calibration.mm_per_px())
    return seg, make_films(seg, sim_calibration)


def _check(truth: np.ndarray, labels: np.ndarray, median: float, p10: float) -> None:
    s = score(truth, labels)
    assert s.found == truth.max(), f"found {s.found} of {truth.max()} films"
    assert s.spurious == 0
    assert np.median(s.iou) >= median
    assert np.percentile(s.iou, 10) >= p10


def test_default_look_scores_above_the_floors(found, truth):
    seg, _ = found
    _check(truth, seg.labels, 0.98, 0.96)
    assert seg.labels.dtype == np.uint16 and seg.labels.shape == truth.shape


@pytest.mark.parametrize("look", ["dark_bed", "glare", "random"])
def test_other_looks_score_above_the_floors(slide, look):
    style = random_look(np.random.default_rng(21)) if look == "random" else LOOKS[look]
    camera = SimCamera(slide, look=style)
    seg = SEGMENTER.find(camera.frame(seed=9), 14.0)
    _check(camera.label_image(), seg.labels, 0.97, 0.94)


def test_films_that_nearly_touch_are_kept_apart():
    # A 6.5 mm pitch leaves 4-8 mm drops (the small-drops preset) barely 0.5 mm apart.
    slide = Slide.generate(SlideConfig(seed=4, rows=3, cols=4, pitch_mm=6.5,
                                       preset="small-drops"))
    camera = SimCamera(slide)
    gaps = [a.outline.min_distance(b.outline) for i, a in enumerate(slide.films)
            for b in slide.films[i + 1:]]
    assert min(gaps) < 1.0
    seg = SEGMENTER.find(camera.frame(seed=2), 14.0)
    _check(camera.label_image(), seg.labels, 0.97, 0.94)


def test_crops_are_the_films_at_the_predictors_scale(found, slide, truth):
    seg, films = found
    assert len(films) == len(seg.films) == len(slide.films)
    s = score(truth, seg.labels)
    ious = []
    for i, label in enumerate(s.match):
        film = next(f for f in films if f.metadata["label"] == label)
        assert film.crop.shape == (CROP_PX, CROP_PX) and film.crop.dtype == np.uint8
        assert set(np.unique(film.crop)) <= {0, 1}
        assert film.crop_frame.mm_per_px == CROP_MM_PER_PX
        # Centred on the film: the crop's centre pixel is the centroid.
        centre = film.crop_frame.to_mm(np.array([(CROP_PX - 1) / 2] * 2))
        assert np.allclose(centre, film.centroid)
        truth_centre = slide.films[i].outline.vertices.mean(0)
        assert np.hypot(*(np.array(film.centroid) - truth_centre)) < 0.15
        jj, ii = np.meshgrid(np.arange(CROP_PX), np.arange(CROP_PX))
        pts = film.crop_frame.to_mm(np.stack([jj, ii], axis=-1))
        ious.append(mask_iou(slide.film_index_at(pts) == i, film.crop > 0))
    assert np.median(ious) > 0.96 and min(ious) > 0.9


def test_film_regions_judge_contacts_like_the_true_outline(found, slide, truth):
    seg, films = found
    s = score(truth, seg.labels)
    rng = np.random.default_rng(0)
    agree = total = 0
    for i, label in enumerate(s.match):
        film = next(f for f in films if f.metadata["label"] == label)
        assert isinstance(film.region, MaskRegion)
        true_region = slide.films[i].region
        assert film.region.area() == pytest.approx(true_region.area(), rel=0.04)
        cx, cy = film.centroid
        for _ in range(20):
            pose = Pose(cx + rng.normal(0, 1.2), cy + rng.normal(0, 1.2), rng.uniform(0, 44))
            a, b = pose.endpoints(4.5)
            margin = true_region.clearance(a, b) - 0.5
            if abs(margin) < 0.1:
                continue  # too close to call at 0.117 mm per pixel
            total += 1
            agree += bool(check_contact(pose, film.region)) == (margin > 0)
    assert total > 300 and agree == total


def test_fill_holes_respects_the_frame_border():
    ring = np.zeros((20, 20), bool)
    ring[5:15, 5:15] = True
    ring[8:12, 8:12] = False  # a hole
    filled = fill_holes(ring)
    assert filled[8:12, 8:12].all() and filled.sum() == 100  # the outside stays empty
    cup = np.zeros((20, 20), bool)
    cup[10:, 5:15] = True
    cup[14:, 8:12] = False  # open to the bottom edge: a hole only if that edge is the frame's
    assert not fill_holes(cup)[15:, 8:12].any()
    assert fill_holes(cup, closed=(False, True, False, False))[15:, 8:12].all()


def test_no_films_is_an_empty_result_with_a_warning(camera):
    glass = np.full((900, 1400, 3), 190, np.uint8)
    glass = glass + np.random.default_rng(1).normal(0, 2, glass.shape).astype(np.int8)
    seg = SEGMENTER.find(glass.astype(np.uint8), 14.0)
    assert len(seg) == 0 and not seg.labels.any()
    assert "no films found" in seg.warnings
    for level, word in ((0, "black"), (255, "white")):
        seg = SEGMENTER.find(np.full((900, 1400, 3), level, np.uint8), 14.0)
        assert len(seg) == 0 and any(word in w for w in seg.warnings)


def test_every_registered_segmenter_keeps_the_one_core_contract():
    from labflow.plugins import get_registry
    from labflow.protocols import Segmenter

    registry = get_registry()
    names = registry.names("segmenter")
    assert "classical" in names
    for name in names:
        assert isinstance(registry.get("segmenter", name)(), Segmenter), name


def test_the_core_segmenter_contract_gives_films_in_mm(frame, sim_calibration, slide):
    from labflow_vision.pipeline import find_films

    films = find_films(frame, sim_calibration, SEGMENTER).films
    assert len(films) == len(slide.films)
    centres = np.array([f.outline.vertices.mean(0) for f in slide.films])
    for film in films:
        assert np.hypot(*(centres - film.centroid).T).min() < 0.15
