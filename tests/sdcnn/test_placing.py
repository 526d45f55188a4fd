"""labflow.placing: new robot-frame contacts on a film beside the ones it already holds."""

from __future__ import annotations

import numpy as np
import pytest
from sdcnn_helpers import MM_PER_PX, disc

from labflow.errors import UsageError
from labflow.geometry import MaskRegion, PixelFrame, Pose, check_contacts
from labflow.placing import FAILED_ON_REGION, NO_CROP, NO_ROOM, place_extra, place_on_films
from labflow.protocols import Film, Unplaced


def film(radius_px: float = 50, fid: str = "A1", crop: bool = True) -> Film:
    """A disc film with its 200 x 200 px crop at the predictors' scale, placed on a slide."""
    mask = disc(radius_px)
    frame = PixelFrame(origin=(40.0, 30.0), mm_per_px=MM_PER_PX)
    centre = (40.0 + 99.5 * MM_PER_PX, 30.0 + 99.5 * MM_PER_PX)
    if not crop:
        return Film(fid, MaskRegion(mask, frame), centre)
    return Film(fid, MaskRegion(mask, frame), centre, crop=mask, crop_frame=frame)


@pytest.fixture(scope="module")
def sdcnn():
    from labflow_sdcnn.predictors import SdcnnPredictor

    return SdcnnPredictor()


def test_extra_contacts_clear_the_fixed_ones_on_the_films_own_region(sdcnn):
    f = film(60)
    first = place_on_films(sdcnn, [f], 3)[0]
    assert len(first.poses) == 3 and first.shortfall == []
    extra = place_extra(sdcnn, f, 2, first.poses)
    assert len(extra.poses) == 2 and extra.shortfall == []
    # Robot mm, on the film's region, clear of the fixed ones; no fixed one comes back.
    assert all(check_contacts(extra.poses, f.region, sdcnn.rules, fixed=first.poses))
    assert not set(extra.poses) & set(first.poses)
    assert all(abs(p.x - f.centroid[0]) < 7 and abs(p.y - f.centroid[1]) < 7
               for p in extra.poses)


def test_a_full_film_gets_no_extra_and_says_why(sdcnn):
    f = film(24)  # 5.6 mm across: room for very few contacts
    fixed = place_on_films(sdcnn, [f], 6)[0].poses
    extra = place_extra(sdcnn, f, 2, fixed)
    assert extra.poses == [] and extra.shortfall == [(2, NO_ROOM)] and extra.unplaced == 2
    # As items for the run's counts: the extras follow the film's own contacts.
    assert extra.unplaced_items("A1", first=len(fixed), batch="1") == [
        Unplaced("A1", (len(fixed), len(fixed) + 1), NO_ROOM, "1")]
    assert any("only 0 of 2" in n for n in extra.notes)


def test_a_film_without_a_crop_is_counted_not_predicted(sdcnn):
    placed = place_extra(sdcnn, film(crop=False), 2, [])
    assert placed.poses == [] and placed.shortfall == [(2, NO_CROP)]


class CentreOnly:
    """A third-party predictor that knows nothing of fixed contacts."""

    def predict(self, masks, k):
        out = []
        for m in masks:
            ys, xs = np.nonzero(m)
            out.append([Pose(float(xs.mean()), float(ys.mean()), 10.0), Pose(2.0, 2.0, 10.0)])
        return out


def test_a_predictor_without_fixed_support_gets_one_clear_line():
    f = film()
    with pytest.raises(UsageError, match="cannot place contacts beside fixed ones") as err:
        place_extra(CentreOnly(), f, 1, [Pose(f.centroid[0], f.centroid[1] + 2.0, 0.0)])
    assert "\n" not in str(err.value) and "CentreOnly" not in str(err.value)
    # With nothing fixed it is ordinary prediction, which it serves; the off-film pose fails
    # on the region and the third contact found no room.
    placed = place_extra(CentreOnly(), f, 3, [])
    assert len(placed.poses) == 1 and placed.shortfall == [(1, FAILED_ON_REGION), (1, NO_ROOM)]


def test_a_third_party_pose_too_close_to_a_fixed_one_is_judged_out():
    class Accepting(CentreOnly):
        def predict(self, masks, k, fixed=None):  # takes fixed, but ignores it
            return super().predict(masks, k)

    f = film()
    centre = Pose(f.centroid[0], f.centroid[1], 10.0)
    placed = place_extra(Accepting(), f, 1, [Pose(centre.x, centre.y + 0.2, 10.0)])
    # Only the one asked for counts (its second, off-film pose is ignored).
    assert placed.poses == [] and placed.shortfall == [(1, FAILED_ON_REGION)]


def test_a_predictor_at_another_scale_is_refused(sdcnn):
    f = film()
    f.crop_frame = PixelFrame(origin=(40.0, 30.0), mm_per_px=0.05)
    with pytest.raises(UsageError, match="crop is at 0.05 mm/px but the pose predictor works "
                                         "at 0.117 mm/px"):
        place_extra(sdcnn, f, 1, [])


def test_a_predictor_is_made_once_per_crop_scale_with_that_scale():
    from labflow.placing import PredictorsByScale

    made: list[dict] = []
    by_scale = PredictorsByScale(lambda params: made.append(params) or len(made), {"k": 1})
    assert [by_scale(0.05), by_scale(0.05), by_scale(np.float64(0.1)), by_scale(0.05)] \
        == [1, 1, 2, 1]
    assert made == [{"k": 1, "mm_per_px": 0.05}, {"k": 1, "mm_per_px": 0.1}]
