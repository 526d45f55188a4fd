"""Predictors place new contacts around fixed ones (contacts already on the film)."""

from __future__ import annotations

import numpy as np
import pytest
from sdcnn_helpers import MM_PER_PX, disc

from labflow.errors import UsageError
from labflow.geometry import ContactRules, Pose, check_contacts
from labflow_sdcnn.framing import film_region

RULES = ContactRules()
PX_RULES = RULES.in_units(1 / MM_PER_PX)


def predictors():
    from labflow_sdcnn.predictors import RandomSearchPredictor, RefinePredictor, SdcnnPredictor

    return [SdcnnPredictor(), RefinePredictor(steps=5), RandomSearchPredictor(n=50)]


def strip(w_mm: float = 5.8, h_mm: float = 2.3):
    """A rectangle film with room for three level contacts stacked, no more: 5.8 mm leaves a
    4.5 mm probe 0.65 mm each side; 2.3 mm holds three rows 0.55 mm apart inside 0.6 mm."""
    m = np.zeros((200, 200), bool)
    w, h = round(w_mm / MM_PER_PX), round(h_mm / MM_PER_PX)
    x0, y0 = 100 - w // 2, 100 - h // 2
    m[y0 : y0 + h, x0 : x0 + w] = True
    top = y0 - 0.5 + 0.6 / MM_PER_PX  # the edge lies half a pixel out from the first row
    rows = [Pose(x0 + (w - 1) / 2, top + i * 0.55 / MM_PER_PX, 0.0) for i in range(3)]
    return m, rows


def all_clear(mask, new, fixed) -> bool:
    return all(check_contacts(new, film_region(mask), PX_RULES, fixed=fixed))


@pytest.mark.parametrize("n_fixed", [1, 2])
def test_new_poses_clear_the_fixed_ones_for_every_predictor(held_out_films, n_fixed):
    masks = [f.mask for f in held_out_films[:6]]
    for predictor in predictors():
        fixed = [p[:n_fixed] for p in predictor.predict(masks, 3)]
        results = predictor.predict_detailed(masks, 2, fixed=fixed)
        for mask, held, r in zip(masks, fixed, results, strict=True):
            assert len(r.poses) <= 2
            assert all_clear(mask, r.poses, held), predictor.name
            assert not set(r.poses) & set(held)  # fixed poses are never returned
        # Large films have room: every one gets both new contacts.
        big = [r for r, f in zip(results, held_out_films, strict=False) if f.diameter_mm > 10]
        assert big and all(len(r.poses) == 2 for r in big), predictor.name


def test_room_for_three_with_two_fixed_gives_one_and_a_full_film_none():
    mask, rows = strip()
    assert all(check_contacts(rows, film_region(mask), PX_RULES))  # the three rows fit
    for predictor in predictors():
        one = predictor.predict_detailed([mask], 3, fixed=[rows[:2]])[0]
        assert len(one.poses) == 1 and all_clear(mask, one.poses, rows[:2]), predictor.name
        assert any("only 1 of 3" in n and "beside 2 fixed" in n for n in one.notes)
        full = predictor.predict_detailed([mask], 1, fixed=[rows[:2] + one.poses])[0]
        assert full.poses == [], predictor.name
        assert any("only 0 of 1" in n for n in full.notes)


def test_more_than_the_network_slots_fall_back_to_the_search():
    from labflow_sdcnn.predictors import MAX_K, SdcnnPredictor

    predictor = SdcnnPredictor()
    mask = disc(85)  # 20 mm across: room for many contacts
    fixed = predictor.predict([mask], 5)
    r = predictor.predict_detailed([mask], 3, fixed=fixed)[0]  # 8 in all, over 6 slots
    assert len(fixed[0]) == 5 and MAX_K < 5 + 3
    assert len(r.poses) == 3 and all_clear(mask, r.poses, fixed[0])


def test_weights_for_one_k_serve_any_count_beside_fixed_contacts():
    from labflow_sdcnn.predictors import ComparisonPredictor

    predictor = ComparisonPredictor("sdcnn-equal")  # trained at k = 3 only
    mask = disc(70)
    with pytest.raises(UsageError, match="k = 3"):
        predictor.predict([mask], 1)
    fixed = predictor.predict([mask], 3)
    r = predictor.predict_detailed([mask], 1, fixed=fixed)[0]
    assert len(r.poses) == 1 and all_clear(mask, r.poses, fixed[0])


def test_a_fixed_pose_off_the_film_is_noted_and_still_kept_clear_of():
    from labflow_sdcnn.predictors import SdcnnPredictor

    mask = disc(40)
    # Half off the film's edge at x = 139.5: it fails on the film, but is physically there.
    off = Pose(141.0, 99.5, 0.0)
    r = SdcnnPredictor().predict_detailed([mask], 3, fixed=[[off]])[0]
    assert any("fixed contact 0 leaves this film" in n for n in r.notes)
    assert r.poses and all_clear(mask, r.poses, [off])


def test_bad_fixed_contacts_get_one_clear_line():
    from labflow_sdcnn.predictors import SdcnnPredictor

    predictor, masks = SdcnnPredictor(), [disc(40), disc(50)]
    with pytest.raises(UsageError, match=r"fixed contacts are given for 1 film\(s\), not the 2"):
        predictor.predict(masks, 2, fixed=[[]])
    with pytest.raises(UsageError, match="film 1: fixed contact 0 is not a finite pose"):
        predictor.predict(masks, 2, fixed=[[], [Pose(float("nan"), 1.0, 0.0)]])
    with pytest.raises(UsageError, match="film 0: fixed contact 0 is not a finite pose"):
        predictor.predict(masks, 2, fixed=[[(1.0, 2.0, 3.0)], []])


def test_no_fixed_contacts_predicts_as_before(held_out_films):
    from labflow_sdcnn.predictors import SdcnnPredictor

    predictor, masks = SdcnnPredictor(), [f.mask for f in held_out_films[:6]]
    plain = predictor.predict(masks, 3)
    assert predictor.predict(masks, 3, fixed=None) == plain
    assert predictor.predict(masks, 3, fixed=[[] for _ in masks]) == plain
