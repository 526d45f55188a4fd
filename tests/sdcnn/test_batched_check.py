"""The batched paths the predictors take: the same verdicts, clearances and repairs as the
one-at-a-time core check they stand for."""

from __future__ import annotations

import math

import numpy as np
from sdcnn_helpers import MM_PER_PX

from labflow.geometry import (
    ContactRules,
    MaskRegion,
    PolygonRegion,
    Pose,
    check_contact,
    check_films,
)
from labflow_sdcnn.framing import film_region
from labflow_sdcnn.repair import repair
from labflow_sdcnn.shapes import HELD_OUT_MIX, SIM_LIKE_MIX, make_films

PX_RULES = ContactRules().in_units(1 / MM_PER_PX)


def _poses_on(mask: np.ndarray, rng: np.random.Generator, n: int) -> list[Pose]:
    """Poses around the film: many valid, some off it, clashing, out of yaw or not finite."""
    ys, xs = np.nonzero(mask)
    out = []
    for _ in range(n):
        i = rng.integers(len(xs))
        out.append(Pose(xs[i] + rng.uniform(-1, 1), ys[i] + rng.uniform(-1, 1),
                        rng.uniform(-5, 50)))
    if n > 2 and rng.random() < 0.3:
        out[1] = Pose(out[0].x + 1.0, out[0].y, out[0].theta_deg)  # clashes with the first
    if n and rng.random() < 0.2:
        out[-1] = Pose(math.nan, 0.0, 0.0)
    return out


def _sequential(poses, region, rules, fixed):
    """check_contacts spelled out with the single-pose check: each against those accepted."""
    accepted, verdicts = [], []
    for pose in poses:
        verdict = check_contact(pose, region, accepted, rules, fixed=fixed)
        if verdict:
            accepted.append(pose)
        verdicts.append(verdict)
    return verdicts


def test_a_batch_check_gives_every_films_verdicts_and_reasons():
    rng = np.random.default_rng(3)
    films, fixed = [], []
    for film in make_films(HELD_OUT_MIX, 12, seed=5) + make_films(SIM_LIKE_MIX, 12, seed=6):
        region = film_region(film.mask) if rng.random() < 0.5 else MaskRegion(film.mask)
        films.append((_poses_on(film.mask, rng, int(rng.integers(0, 7))), region))
        fixed.append(_poses_on(film.mask, rng, int(rng.integers(0, 3))))
    # A region without the vectorised read is checked one segment at a time.
    square = PolygonRegion(np.array([[0, 0], [80, 0], [80, 80], [0, 80]], float))
    films.append(([Pose(40, 40, 10), Pose(41, 40, 10), Pose(5, 40, 0)], square))
    fixed.append([Pose(40, 60, 0)])
    got = check_films(films, PX_RULES, fixed)
    want = [_sequential(p, r, PX_RULES, f) for (p, r), f in zip(films, fixed, strict=True)]
    assert got == want
    reasons = {v.reason.split(" ")[0] + (" fixed" if "fixed" in v.reason else "")
               for film in got for v in film}
    assert {"", "contact", "contact fixed", "pose", "yaw"} <= reasons  # every kind was met


def test_many_segments_read_at_once_equal_each_read_alone():
    rng = np.random.default_rng(8)
    for film in make_films(HELD_OUT_MIX, 4, seed=9):
        region = film_region(film.mask)
        a = rng.uniform(0, 200, (25, 2))
        b = a + rng.uniform(-40, 40, (25, 2))
        b[3] = a[3]  # a point: the profilometer reads the field so
        many = region.clearances(a, b)
        for i in range(len(a)):
            n = max(2, math.ceil(np.hypot(*(b[i] - a[i])) * 4) + 1)
            t = np.linspace(0, 1, n)[:, None]
            assert many[i] == region.signed_distance(a[i] + t * (b[i] - a[i])).min()
            assert many[i] == region.clearance(a[i], b[i])


def test_a_repair_told_the_verdicts_returns_what_it_finds_unaided(shipped):
    rng = np.random.default_rng(4)
    first_failures = set()
    films = make_films(HELD_OUT_MIX, 12, seed=12)
    for i, (film, found) in enumerate(zip(films, shipped.predict([f.mask for f in films], 3),
                                          strict=True)):
        region = film_region(film.mask)
        poses = list(found)  # valid, so the first failure is the pose spoilt below
        if i % 4 < 3:
            poses[i % 4] = Pose(-50.0, -50.0, 10.0)  # off the film: the repair must move it
        held = _poses_on(film.mask, rng, 1) if rng.random() < 0.5 else []
        verdicts = check_films([(poses, region)], PX_RULES, [held])[0]
        first_failures.add(next((j for j, v in enumerate(verdicts) if not v), None))
        assert repair(poses, region, PX_RULES, fixed=held, checked=verdicts) == repair(
            poses, region, PX_RULES, fixed=held)
    assert {0, 1, 2} <= first_failures
