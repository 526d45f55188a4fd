"""hand-poses takes its films from sim-truth, under the param's new name or its old one."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from labflow.plugins import get_registry
from labflow_fourpoint.handposes import HandPosesParams
from labflow_fourpoint.simtruth import SimTruthFilms

POSES = [{"film": "A1"}]


@pytest.mark.parametrize("key", ["films", "segmenter"])
def test_films_come_from_sim_truth_under_either_name(key):
    assert HandPosesParams(poses=POSES, **{key: "sim-truth"}).films == "sim-truth"


def test_a_camera_segmenter_is_refused_with_what_is_accepted():
    with pytest.raises(ValidationError, match="sim-truth"):
        HandPosesParams(poses=POSES, segmenter="classical")


def test_sim_truth_is_no_segmenter_and_refuses_real_hardware():
    assert "sim-truth" not in get_registry().names("segmenter")
    with pytest.raises(ValueError, match="simulation-only"):
        SimTruthFilms().bind(object())
