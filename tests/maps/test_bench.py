"""The maps benchmark's simulated readings: valid, spread contacts reading the truth."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from labflow.errors import UsageError
from labflow.geometry import DEFAULT_RULES, check_contacts
from labflow_maps.bench import MapsBench
from labflow_maps.bench.flags import simulated_slide


def test_simulated_contacts_are_valid_and_read_the_truth_along_their_line():
    slide, films, ms = simulated_slide(3, 3, 0.0, rows=1, cols=4)
    assert [f.id for f in films] == [f.id for f in slide.films]
    assert ms and all(m.valid and m.status == "measured" for m in ms)
    for film in films:
        poses = [m.pose for m in ms if m.film == film.id]
        assert len(poses) <= 3
        assert all(check_contacts(poses, film.region, DEFAULT_RULES))
    for m in ms:
        truth = float(slide.conductance_along(*m.pose.endpoints(4.5))[1])
        assert m.fields["g_ph_S"] == pytest.approx(truth, rel=1e-12)


def test_noise_scatters_readings_at_the_asked_level():
    slide, _, ms = simulated_slide(3, 3, 0.05, rows=1, cols=4)
    ratio = [m.fields["g_ph_S"] / float(slide.conductance_along(*m.pose.endpoints(4.5))[1])
             for m in ms]
    assert 0.01 < np.std(np.log(ratio)) < 0.15


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(UsageError, match="--slides"):
        MapsBench().run(argparse.Namespace(slides=0, seed=0, k=3, noise=0.003))


def test_the_study_floor_fits_a_quadratic_exactly_and_a_plane_does_not():
    from labflow_maps.bench.study import _oracle

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 8, (400, 2))
    field = 1.0 + 0.2 * pts[:, 0] - 0.1 * pts[:, 1] + 0.03 * pts[:, 0] * pts[:, 1]
    assert np.allclose(_oracle(pts, field, 2), field)
    assert not np.allclose(_oracle(pts, field, 1), field, atol=1e-3)


def test_the_study_prints_every_model_and_count_on_one_slide(capsys):
    from labflow_maps.bench.study import COUNTS, MODELS, main

    assert main(["--seed", "1000", "--slides", "1"]) == 0
    out = capsys.readouterr().out
    for model in MODELS:
        for k in COUNTS:
            assert f"{model:9s} k={k}: 0." in out
    assert "truth's own best plane" in out
