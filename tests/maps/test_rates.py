"""flag_rates: the counting of detections and false alarms against a defect truth."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow_maps.rates import defect_loss, flag_rates
from labflow_sim.films import Defect


def _film(fid, defect=None):
    return SimpleNamespace(id=fid, defect=defect)


def _result(fid, poses, flagged, values=None):
    values = values if values is not None else [1.0] * len(poses)
    return {"film": fid, "poses": [p.as_list() for p in poses], "values": values,
            "flagged": flagged}


def test_defect_loss_is_the_share_of_the_line_inside_times_the_drop():
    d = Defect("degraded", np.array([0.0, 0.0]), 0.9, 10.0)
    a, b = Pose(0.0, 0.0, 0.0).endpoints(4.5)
    assert defect_loss(d, a, b, samples=4501) == pytest.approx(1.8 / 4.5 * 0.9, rel=1e-3)
    a, b = Pose(0.0, 2.0, 0.0).endpoints(4.5)
    assert defect_loss(d, a, b) == 0.0


def test_rates_count_each_kind_of_film():
    centre = np.array([0.0, 0.0])
    big = Defect("degraded", centre, 1.0, 10.0)
    through = Pose(0.0, 0.0, 0.0)  # straight through the defect: loses 0.4
    grazing = Pose(0.0, 0.9, 0.0)  # crosses its rim: loses less than 25 %
    away = Pose(0.0, 2.5, 0.0)  # misses it
    truth = SimpleNamespace(films=[
        _film("A", big), _film("B", big), _film("C", big), _film("D", big),
        _film("E"), _film("F"), _film("G"), _film("H"),
    ])
    results = {"films": [
        _result("A", [through, away], True),  # detected, crossed, marked
        _result("B", [grazing, away], False),  # missed, crossed, not marked
        _result("C", [away], False),  # missed, never crossed
        _result("D", [through], False, values=[float("nan")]),  # its only contact not counted
        _result("E", [away], True),  # false alarm
        _result("F", [away], False),
        _result("G", [], False),  # no counted contact: not judged
        _result("Z", [away], True),  # unknown to the truth: ignored
    ]}
    r = flag_rates(results, truth)
    assert r["defect_films"] == 4 and r["detection_rate"] == pytest.approx(1 / 4)
    assert r["crossed_films"] == 2 and r["detection_rate_crossed"] == pytest.approx(1 / 2)
    assert r["marked_films"] == 1 and r["detection_rate_marked"] == 1.0
    assert r["clean_films"] == 2 and r["false_alarm_rate"] == pytest.approx(1 / 2)
    assert r["missed"] == ["B", "C", "D"] and r["false_alarms"] == ["E"]
    assert flag_rates(results["films"], truth) == r  # a list of film results works too


def test_no_defect_film_gives_no_rate():
    truth = SimpleNamespace(films=[_film("E")])
    r = flag_rates({"films": [_result("E", [Pose(0, 0, 0)], False)]}, truth)
    assert r["detection_rate"] is None and r["false_alarm_rate"] == 0.0
