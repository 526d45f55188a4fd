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
