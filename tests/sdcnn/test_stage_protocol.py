"""predict_poses works with any PosePredictor: just ``predict(masks, k)``, no extras."""

from __future__ import annotations

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame, Pose, check_contacts
from labflow.placing import PredictorsByScale
from labflow.protocols import Film


class CentreOnly:
    """A minimal third-party predictor: the centre pose, and one far off the film."""

    def predict(self, masks, k):
        out = []
        for m in masks:
            ys, xs = np.nonzero(m)
            out.append([Pose(float(xs.mean()), float(ys.mean()), 10.0), Pose(2.0, 2.0, 10.0)])
        return out


MM = 0.117


def disc_film() -> Film:
    """A 100 px disc film with its 200 x 200 px crop at the predictors' scale."""
    yy, xx = np.mgrid[:200, :200]
    crop = (xx - 99.5) ** 2 + (yy - 99.5) ** 2 < 50**2
    frame = PixelFrame(origin=(40.0, 30.0), mm_per_px=MM)
    return Film("A1", MaskRegion(crop, frame), (40.0 + 99.5 * MM, 30.0 + 99.5 * MM),
                crop=crop, crop_frame=frame)


def test_a_plain_predictor_gets_its_poses_checked_and_mapped():
    from labflow_sdcnn.stage import PredictPosesStage

    film = disc_film()
    stage = PredictPosesStage(predictor="centre-only", k=2)
    stage._predictor = PredictorsByScale(lambda params: CentreOnly(), {})  # not registered
    poses = stage.predict([film])["A1"]
    # The off-film pose is dropped by the core check (default rules); the centre one is
    # mapped to the robot frame.
    assert len(poses) == 1 and all(check_contacts(poses, film.region))
    assert abs(poses[0].x - film.centroid[0]) < 0.01 and abs(poses[0].y - film.centroid[1]) < 0.01


def test_contacts_the_predictor_could_not_place_are_named_with_why():
    from labflow.protocols import Unplaced
    from labflow_sdcnn.stage import PredictPosesStage

    film = disc_film()
    stage = PredictPosesStage(predictor="centre-only", k=4)
    stage._predictor = PredictorsByScale(lambda params: CentreOnly(), {})  # not registered
    poses, unplaced = stage.place([film], batch="2")
    # Of 4 asked: the centre pose kept (index 0), the off-film one failed on the region
    # (index 1), and 2 the predictor never proposed (no room on film).
    assert len(poses["A1"]) == 1
    assert unplaced == [Unplaced("A1", (1,), "failed on the film's region", "2"),
                        Unplaced("A1", (2, 3), "no room on film", "2")]
