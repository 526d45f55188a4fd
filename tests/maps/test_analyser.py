"""The film-maps analyser on synthetic films: statistics, flags, trend, registration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import spearmanr

from labflow_maps.analyser import FilmMaps


def _film_readings(disc_film, reading, three_contacts, fid, values, centre=(10.0, 20.0),
                   **meta):
    film = disc_film(fid, centre=centre, metadata=meta)
    return film, [reading(fid, i, p, v) for i, (p, v) in
                  enumerate(zip(three_contacts(centre), values, strict=True))]


def test_median_spread_and_map_of_one_film(disc_film, reading, three_contacts):
    film, ms = _film_readings(disc_film, reading, three_contacts, "F", [2e-8, 3e-8, 7e-8])
    r = FilmMaps().analyse_film(film, ms)
    assert r["film"] == "F" and r["n"] == 3
    assert r["median"] == pytest.approx(3e-8)
    assert r["spread"] == pytest.approx(1e-8)  # MAD: |2-3|, |3-3|, |7-3| -> median 1
    assert r["spread_kind"] == "MAD"
    m = r["map"]
    assert m["values"].dtype == np.float32 and m["mm_per_px"] == pytest.approx(0.1)
    inside = np.isfinite(m["values"])
    assert inside.sum() * 0.01 == pytest.approx(math.pi * 9, rel=0.05)
    lo, hi = np.nanmin(m["values"]), np.nanmax(m["values"])
    assert lo >= 2e-8 * (1 - 1e-6) and hi <= 7e-8 * (1 + 1e-6) and hi - lo > 1e-8
    # The origin names pixel (0, 0)'s centre: the map's finite cells centre on the film.
    h = m["mm_per_px"]
    centre = np.argwhere(inside).mean(axis=0)[::-1] * h + np.asarray(m["origin_mm"])
    assert np.allclose(centre, (10.0, 20.0), atol=h)


def test_contacts_that_do_not_count_are_skipped(disc_film, reading, three_contacts):
    film = disc_film("F")
    p = three_contacts()
    ms = [reading("F", 0, p[0], 5e-8), reading("F", 1, p[1], 1e-9, status="flagged"),
          reading("F", 2, p[2], math.nan), reading("G", 0, p[0], 1.0),
          reading("F", 3, p[0], 2e-9, status="skipped", valid=False)]
    r = FilmMaps().analyse_film(film, ms)
    assert r["n"] == 1 and r["median"] == pytest.approx(5e-8) and r["spread"] == 0.0
    assert r["pose_index"] == [0, 1, 2, 3]
    assert np.isnan(r["values"][1:]).all()
    assert not r["flagged"]  # one value cannot be non-uniform
    assert np.allclose(r["map"]["values"][np.isfinite(r["map"]["values"])], 5e-8)


def test_a_film_without_values_has_no_median(disc_film):
    r = FilmMaps().analyse_film(disc_film("F"), [])
    assert r["n"] == 0 and r["median"] is None and r["spread"] is None
    assert np.isnan(r["map"]["values"]).all() and not r["flagged"]


def test_the_flag_fires_on_one_low_contact_and_not_on_a_uniform_film(
        disc_film, reading, three_contacts):
    analyser = FilmMaps()
    film, low = _film_readings(disc_film, reading, three_contacts, "F", [1e-7, 0.55e-7, 1.05e-7])
    flagged = analyser.analyse_film(film, low)
    assert flagged["flagged"] and "contact 1" in flagged["flag_reason"]
    film, even = _film_readings(disc_film, reading, three_contacts, "F", [1e-7, 0.93e-7, 1.06e-7])
    assert not analyser.analyse_film(film, even)["flagged"]


def _slide(disc_film, reading, three_contacts, factors, rng):
    """Films along a composition gradient, G_ph rising tenfold; ``factors`` scale all the
    contacts of each film (a film-wide low)."""
    films, ms = [], []
    for i, f in enumerate(factors):
        x = i / (len(factors) - 1)
        g = 1e-8 * 10**x * f * (1 + 0.03 * rng.standard_normal(3))
        film, m = _film_readings(disc_film, reading, three_contacts, f"F{i}", list(g),
                                 centre=(10.0 + 10 * i, 20.0), composition=x)
        films.append(film)
        ms += m
    return films, ms


def test_a_film_low_under_every_contact_is_flagged_against_the_trend(
        disc_film, reading, three_contacts):
    rng = np.random.default_rng(0)
    factors = [1.0] * 12
    factors[7] = 0.4
    films, ms = _slide(disc_film, reading, three_contacts, factors, rng)
    result = FilmMaps().analyse(films, ms)
    flagged = [r["film"] for r in result["films"] if r["flagged"]]
    assert flagged == ["F7"]
    assert "trend" in result["films"][7]["flag_reason"]


def test_trend_points_and_spearman(disc_film, reading, three_contacts):
    rng = np.random.default_rng(1)
    factors = list(np.exp(0.8 * rng.standard_normal(10)))  # noisy enough to break ranks
    films, ms = _slide(disc_film, reading, three_contacts, factors, rng)
    films[3].metadata.pop("composition")  # a film without the key is left out of the trend
    trend = FilmMaps().analyse(films, ms)["trend"]
    assert trend["key"] == "composition"
    xs, meds, ids = zip(*trend["points"], strict=True)
    assert "F3" not in ids and len(ids) == 9 and list(xs) == sorted(xs)
    assert trend["spearman"] == pytest.approx(spearmanr(xs, meds).statistic)
    assert -1 <= trend["spearman"] < 0.99


def test_the_analyser_is_registered_and_checks_its_params():
    from pydantic import ValidationError

    from labflow.plugins import get_registry

    factory = get_registry().get("analyser", "film-maps")
    assert factory.Params.model_validate({"sigma_mm": 0.5}).sigma_mm == 0.5
    assert factory(value_field="g_dark_S").p.value_field == "g_dark_S"
    with pytest.raises(ValidationError):
        factory(sigma=1.0)


def test_a_film_without_an_outline_is_mapped_over_a_disc_round_its_contacts(
        reading, three_contacts):
    from labflow.protocols import Film

    film = Film("F", None, (10.0, 20.0), {})
    ms = [reading("F", i, p, 1e-8 * (i + 1)) for i, p in enumerate(three_contacts())]
    m = FilmMaps().analyse_film(film, ms)["map"]
    assert m["approximate"]
    px = np.rint((np.array([p.endpoints(4.5) for p in three_contacts()]).reshape(-1, 2)
                  - m["origin_mm"]) / m["mm_per_px"]).astype(int)
    assert np.isfinite(m["values"][px[:, 1], px[:, 0]]).all()  # every contact end is mapped


def test_a_within_film_low_must_also_be_low_against_the_trend(
        disc_film, reading, three_contacts):
    # Film F7's first contact reads on the trend and its other two 30 % above it: smooth
    # variation, not a defect. Film F4's first contact reads 30 % below the trend: a defect.
    rng = np.random.default_rng(2)
    films, ms = _slide(disc_film, reading, three_contacts, [1.0] * 12, rng)
    for m in ms:
        if m.film == "F7" and m.pose_index > 0:
            m.fields["g_ph_S"] *= 1.3
        if m.film == "F4" and m.pose_index == 0:
            m.fields["g_ph_S"] *= 0.7
    analyser = FilmMaps(within_ratio=0.85, trend_ratio=0.5, confirm_ratio=0.9)
    alone = {f.id: analyser.analyse_film(f, ms)["flagged"] for f in films}
    assert alone["F7"] and alone["F4"]  # on its own, each film looks non-uniform
    result = analyser.analyse(films, ms)
    assert [r["film"] for r in result["films"] if r["flagged"]] == ["F4"]
    f4 = result["films"][4]
    assert f4["within_ratio"] == pytest.approx(0.7, abs=0.05)
    assert f4["trend_ratio"] == pytest.approx(0.7, abs=0.05)


def test_a_defect_under_several_extra_contacts_is_judged_against_the_upper_half():
    from labflow_maps.analyser import within_ratio

    # Two or three contacts: the lowest against the others, as ever.
    assert within_ratio(np.array([0.7, 1.0])) == pytest.approx(0.7)
    assert within_ratio(np.array([1.1, 0.7, 1.0, math.nan])) == pytest.approx(0.7 / 1.05)
    # Four contacts, three of them over the defect (B3 of seed 1003 with a policy's extra
    # contact): against all the others the lowest reads 0.88x, against the upper half 0.71x.
    values = np.array([1.571, 1.052, 0.948, 0.927])
    assert within_ratio(values) == pytest.approx(0.927 / np.median([1.052, 1.571]))
    assert FilmMaps().p.within_ratio > within_ratio(values)


def test_the_line_gp_map_model_fits_the_contacts_as_line_averages(
        disc_film, reading, three_contacts):
    from labflow.geometry import PixelFrame

    values = [2e-8, 3e-8, 7e-8]
    film, ms = _film_readings(disc_film, reading, three_contacts, "F", values)

    def line_means(params):
        m = FilmMaps(**params).analyse_film(film, ms)["map"]
        frame = PixelFrame(m["origin_mm"], m["mm_per_px"])
        out = []
        for meas in ms:
            a, b = meas.pose.endpoints(4.5)
            pts = a + np.linspace(0.05, 0.95, 19)[:, None] * (b - a)
            px = np.rint(frame.to_px(pts)).astype(int)
            out.append(float(np.mean(m["values"][px[:, 1], px[:, 0]])))
        return np.array(out)

    assert line_means({"map_model": "line-gp"}) == pytest.approx(values, rel=0.05)
    assert line_means({}) != pytest.approx(values, rel=0.05)  # interpolation blurs them
    with pytest.raises(ValueError, match="map_model"):
        FilmMaps(map_model="kriging")
