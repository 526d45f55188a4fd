"""The built-in contact policies on crafted evidence: when each fires, and where it adds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import PolygonRegion, Pose
from labflow.protocols import ContactPolicy, Film, FilmEvidence, Measurement
from labflow_adaptive.policies import (
    AnyPolicy,
    CoveragePolicy,
    DisagreementPolicy,
    TrendPolicy,
)


def disc(film_id="F1", centre=(0.0, 0.0), radius=4.0, composition=0.5) -> Film:
    a = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    ring = np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])
    return Film(film_id, PolygonRegion(ring), centre, {"composition": composition})


def contacts(film: Film, values, poses=None, status="measured", **fields) -> list[Measurement]:
    cx, cy = film.centroid
    poses = poses or [Pose(cx, cy + dy, 10.0) for dy in (-2.0, 0.0, 2.0)][:len(values)]
    return [Measurement(film.id, i, p, status, True, fields={"g_ph_S": v, **fields})
            for i, (p, v) in enumerate(zip(poses, values, strict=True))]


class Placer:
    """Hands out the candidates it was given, as many as asked for, and counts the asks."""

    def __init__(self, candidates):
        self.candidates, self.asked = list(candidates), []

    def __call__(self, n):
        self.asked.append(n)
        return self.candidates[:n]


CANDIDATES = [Pose(0.5, 0.5, 10.0), Pose(0.0, 3.0, 10.0), Pose(3.0, 0.0, 10.0),
              Pose(-2.5, -2.5, 10.0)]


def test_every_builtin_is_a_contact_policy():
    for policy in (DisagreementPolicy(), CoveragePolicy(), TrendPolicy(), AnyPolicy()):
        assert isinstance(policy, ContactPolicy)


def test_disagreement_fires_beyond_the_spread_and_adds_the_farthest_candidates():
    film = disc()
    policy = DisagreementPolicy(rel_spread=0.3)
    agree = FilmEvidence(film, contacts(film, [1e-7, 1.1e-7, 0.95e-7]))
    assert policy.extra_contacts(agree, Placer(CANDIDATES), 3) == []
    disagree = FilmEvidence(film, contacts(film, [1e-7, 1e-7, 0.4e-7]))
    place = Placer(CANDIDATES)
    extra = policy.extra_contacts(disagree, place, 2)
    # Two of them, the farthest first: (3, 0) is 3.6 mm from the nearest contact at (0, 2)...
    assert extra == [Pose(3.0, 0.0, 10.0), Pose(-2.5, -2.5, 10.0)]
    assert place.asked == [6]  # candidates to pick from, more than the two it keeps


def test_disagreement_within_the_noise_is_not_disagreement():
    film = disc()
    values = [1e-7, 1e-7, 0.7e-7]  # 30 % apart
    policy = DisagreementPolicy(rel_spread=0.1, noise_field="g_ph_err_S")
    noisy = FilmEvidence(film, contacts(film, values, g_ph_err_S=1e-8))
    quiet = FilmEvidence(film, contacts(film, values, g_ph_err_S=1e-9))
    assert policy.extra_contacts(noisy, Placer(CANDIDATES), 3) == []
    assert len(policy.extra_contacts(quiet, Placer(CANDIDATES), 3)) == 3


def test_a_film_left_with_one_counted_contact_gets_more():
    film = disc()
    ms = contacts(film, [1e-7, 1e-7, 1e-7])
    ms[1].valid = ms[2].valid = False
    assert len(DisagreementPolicy().extra_contacts(FilmEvidence(film, ms), Placer(CANDIDATES),
                                                   1)) == 1
    assert DisagreementPolicy(min_counted=0).extra_contacts(
        FilmEvidence(film, ms), Placer(CANDIDATES), 1) == []


def test_coverage_fires_on_a_film_far_from_its_contacts_and_covers_the_gap():
    big = disc(radius=8.0)
    one = contacts(big, [1e-7], poses=[Pose(-4.0, 0.0, 10.0)])
    policy = CoveragePolicy(radius_mm=1.5, max_uncovered=0.4)
    far_side = [Pose(-4.0, 2.5, 10.0), Pose(4.0, 0.0, 10.0), Pose(-4.0, -2.5, 10.0)]
    extra = policy.extra_contacts(FilmEvidence(big, one), Placer(far_side), 1)
    assert extra == [Pose(4.0, 0.0, 10.0)]  # the one that covers the most of the gap
    small = disc(radius=2.5)
    covered = contacts(small, [1e-7, 1e-7, 1e-7],
                       poses=[Pose(0, dy, 0.0) for dy in (-1.2, 0.0, 1.2)])
    assert policy.extra_contacts(FilmEvidence(small, covered), Placer(far_side), 3) == []


def slide(values_by_film: dict[str, float]) -> list[tuple[Film, list[Measurement]]]:
    out = []
    for i, (fid, v) in enumerate(values_by_film.items()):
        film = disc(fid, (10.0 * i, 0.0), composition=i / 10)
        out.append((film, contacts(film, [v, v, v])))
    return out


def test_trend_fires_on_a_film_off_the_slides_trend_so_far():
    # G_ph rising tenfold along the composition; film X sits at composition 0.45.
    others = slide({f"F{i}": 1e-8 * 10 ** (i / 10) for i in range(10)})
    film = disc("X", composition=0.45)
    on = 1e-8 * 10 ** 0.45
    policy = TrendPolicy(ratio=0.8)
    assert policy.extra_contacts(FilmEvidence(film, contacts(film, [on, on, on]), others),
                                 Placer(CANDIDATES), 2) == []
    low = FilmEvidence(film, contacts(film, [on, 0.6 * on, on]), others)
    assert len(policy.extra_contacts(low, Placer(CANDIDATES), 2)) == 2
    # Too few films measured so far to know the trend: no judgement.
    assert policy.extra_contacts(FilmEvidence(film, low.measurements, others[:2]),
                                 Placer(CANDIDATES), 2) == []


def test_any_asks_each_policy_in_turn():
    film = disc()
    policy = AnyPolicy(disagreement={"rel_spread": 0.3}, trend=None)
    calm = FilmEvidence(film, contacts(film, [1e-7, 1e-7, 1e-7]))
    odd = FilmEvidence(film, contacts(film, [1e-7, 1e-7, 0.3e-7]))
    assert policy.extra_contacts(calm, Placer(CANDIDATES), 3) == []
    assert len(policy.extra_contacts(odd, Placer(CANDIDATES), 3)) == 3


def test_count_and_max_extra_cap_what_a_policy_asks_for():
    film = disc()
    odd = FilmEvidence(film, contacts(film, [1e-7, 1e-7, 0.3e-7]))
    assert len(DisagreementPolicy(count=1).extra_contacts(odd, Placer(CANDIDATES), 3)) == 1
    assert len(DisagreementPolicy().extra_contacts(odd, Placer(CANDIDATES), 2)) == 2


def test_an_unknown_option_is_refused_by_name():
    with pytest.raises(ValueError, match="rel_sprad"):
        DisagreementPolicy(rel_sprad=0.2)
