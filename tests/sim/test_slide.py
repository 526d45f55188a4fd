"""The slide model against its fixed ranges, and its queries against the exact polygons."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.stats import spearmanr

from labflow.geometry import ContactRules, Pose, check_contact
from labflow_sim.films import DROP_DIAMETERS_MM, RANGES, median_g_ph
from labflow_sim.maps import variation
from labflow_sim.slide import Slide, SlideConfig
from labflow_sim.truth import TruthLog, dump_truth, load_slide


def film_cells(slide: Slide, i: int) -> np.ndarray:
    return slide.maps.label == i + 1


# --- layout ---------------------------------------------------------------------------------


def test_rows_past_z_are_named_as_a_recipe_names_them():
    from labflow.recipe import GridSpec, LayoutSpec

    s = Slide.generate(seed=0, rows=28, cols=1, resolution_mm=0.2)
    grid = LayoutSpec(grid=GridSpec(rows=28, cols=1, pitch_mm=10.0))
    assert [f.id for f in s.films] == [f.id for f in grid.positions()]
    assert [f.id for f in s.films[-3:]] == ["Z1", "AA1", "AB1"]



def test_default_layout_is_a_5_by_7_grid_at_10_mm(slide):
    assert len(slide.films) == 35
    assert [f.id for f in slide.films[:8]] == ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "B1"]
    centers = np.array([f.center for f in slide.films]).reshape(5, 7, 2)
    pitch_x = np.diff(centers[..., 0], axis=1)
    pitch_y = np.diff(centers[..., 1], axis=0)
    assert np.allclose(pitch_x, 10.0, atol=2.0) and np.allclose(pitch_y, 10.0, atol=2.0)
    assert np.median(pitch_x) == pytest.approx(10.0, abs=0.3)


def test_composition_runs_0_to_1_along_the_array(slide):
    x = [f.composition for f in slide.films]
    assert x[0] == 0.0 and x[-1] == 1.0
    assert np.all(np.diff(x) > 0)


def test_missing_drops_leave_the_other_films_unchanged(slide):
    gappy = Slide.generate(SlideConfig(seed=0, missing=[[0, 2], [4, 6]]))
    assert len(gappy.films) == 33
    assert "A3" not in {f.id for f in gappy.films}
    same = slide.film("B4"), gappy.film("B4")
    assert np.array_equal(same[0].outline.radii, same[1].outline.radii)
    assert same[0].composition == same[1].composition
    assert len(Slide.generate(seed=0, missing=5, rows=2, cols=4).films) == 3


def test_count_layout_and_pitch_are_configurable():
    small = Slide.generate(seed=4, rows=2, cols=3, pitch_mm=12.0, count=5)
    assert [f.id for f in small.films] == ["A1", "A2", "A3", "B1", "B2"]
    assert small.films[1].center[0] - small.films[0].center[0] == pytest.approx(12.0, abs=1.5)
    with pytest.raises(ValueError, match="not on the grid"):
        Slide.generate(seed=0, rows=2, cols=2, missing=[[3, 3]])


def test_films_never_touch(slide):
    for i, f in enumerate(slide.films):
        for g in slide.films[i + 1:]:
            assert f.outline.min_distance(g.outline) >= 0.5


# --- shape ----------------------------------------------------------------------------------


def test_shapes_stay_within_their_ranges(slides):
    lo, hi = DROP_DIAMETERS_MM["paper"]  # the default preset
    for s in slides:
        for f in s.films:
            assert lo - 1e-9 <= f.outline.equivalent_diameter() <= hi + 1e-9
            assert 1.0 <= f.outline.elongation() <= 1.4 + 1e-9
        elongations = [f.outline.elongation() for f in s.films]
        assert max(elongations) > 1.25  # the range is used, not just allowed


def test_the_small_drops_preset_changes_the_sizes_and_nothing_else(slide):
    small = Slide.generate(seed=0, preset="small-drops")
    assert slide.config.preset == "paper" and DROP_DIAMETERS_MM["small-drops"] == (4.0, 8.0)
    sizes = {name: np.array([f.outline.equivalent_diameter() for f in s.films])
             for name, s in (("paper", slide), ("small-drops", small))}
    assert sizes["paper"].min() >= 6.0 - 1e-9 and sizes["small-drops"].min() < 6.0
    assert sizes["small-drops"].min() >= 4.0 - 1e-9 and sizes["small-drops"].max() <= 8.0 + 1e-9
    for a, b in zip(slide.films, small.films, strict=True):  # the same draws otherwise
        assert (a.id, a.composition, a.g_ph_base_s, a.dented) == (b.id, b.composition,
                                                                b.g_ph_base_s, b.dented)
    with pytest.raises(ValueError, match="preset"):
        SlideConfig(preset="huge")


def test_default_films_hold_three_contacts_and_small_drops_do_not():
    """The default probe (4.5 mm, 0.5 mm clearances, yaw 0-44 deg) and the default predictor
    fit three valid contacts on at least 97 % of default films (docs/simulator.md has the
    figure over 40 slides); on the small-drops preset far fewer."""
    pytest.importorskip("torch")
    from labflow_sdcnn.bench.poses import sim_slide_masks
    from labflow_sdcnn.commands import make_predictor

    predictor = make_predictor("sdcnn")
    share = {}
    for preset in ("paper", "small-drops"):
        masks = [m for seed in (11, 12, 13) for m in sim_slide_masks(seed, preset=preset)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "only 1 of 3 contacts fit": the point here
            placed = [len(p) for p in predictor.predict(masks, 3)]
        share[preset] = np.mean([n == 3 for n in placed])
    assert share["paper"] >= 0.97 and share["small-drops"] < 0.8, share


def _notch(outline) -> float:
    """Deepest inward step of the rim from its convex hull, relative to the radius."""
    v = outline.vertices
    hull = ConvexHull(v)
    inside = -(hull.equations[:, :2] @ v.T + hull.equations[:, 2:3])
    return float(inside.min(0).max()) / (0.5 * outline.equivalent_diameter())


def test_rims_wobble_and_about_one_in_eight_films_is_dented(slides):
    for s in slides:
        dented = [f for f in s.films if f.dented]
        assert len(dented) == round(len(s.films) / 8)
        deep = [_notch(f.outline) for f in dented]
        shallow = [_notch(f.outline) for f in s.films if not f.dented]
        assert min(deep) > 2 * np.median(shallow)
        # A wobbly rim: a few percent of the radius, never a perfect ellipse.
        for f in s.films[:5]:
            r = f.outline.radii
            smooth = np.convolve(np.r_[r[-16:], r, r[:16]], np.ones(33) / 33, "valid")
            rel = np.abs(r / smooth - 1)
            assert 0.002 < rel.max() < 0.12


# --- thickness ------------------------------------------------------------------------------


def test_thickness_is_5_to_60_um_with_a_coffee_ring(slide):
    m = slide.maps
    on = m.label > 0
    assert m.thickness_um[on].min() >= 5.0 and m.thickness_um[on].max() <= 60.0
    assert np.all(m.thickness_um[~on] == 0)
    for f in slide.films:
        c = f.center
        ring_pt = c + (f.outline.radii[0] - f.ring_inset_mm) * np.array([1.0, 0.0])
        ring, centre = slide.thickness_at(np.array([ring_pt, c]))
        assert ring > 1.2 * centre, f.id


# --- photoconductance -----------------------------------------------------------------------


def test_g_ph_rises_with_composition_over_at_least_10x(slides):
    for s in slides:
        medians = np.array([np.median(s.maps.g_ph_s[film_cells(s, i)])
                            for i in range(len(s.films))])
        x = np.array([f.composition for f in s.films])
        assert spearmanr(x, medians).statistic > 0.9
        assert medians[x > 0.9].min() / medians[x < 0.1].max() >= 10
        # The film medians follow the bandgap law, within film-to-film scatter and defects.
        ratio = medians / median_g_ph(x)
        assert np.all((ratio > 0.6) & (ratio < 1.5))


def _smooth_field(slide: Slide, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Each film cell's G_ph against the film's smooth field without defects."""
    f = slide.films[i]
    m = slide.maps
    rows, cols = m.window(f.center, f.outline.r_max + 0.5)
    pts = m.cell_centers(rows, cols)
    on = m.label[rows, cols] == i + 1
    s = variation(f, pts)
    s /= np.abs(s[on]).max()
    smooth = f.g_ph_base_s * (1 + f.g_ph_variation * s)
    return m.g_ph_s[rows, cols][on], smooth[on], pts[on]


def test_spatial_variation_is_smooth_and_within_20_percent(slide):
    for i, f in enumerate(slide.films):
        if f.defect is not None:
            continue
        g = slide.maps.g_ph_s[film_cells(slide, i)]
        rel = g / f.g_ph_base_s - 1
        assert np.abs(rel).max() <= 0.2 + 1e-5
        assert np.abs(rel).max() >= 0.1 - 1e-5
        # Smooth: along a 4.5 mm line the field changes by far less than cell-to-cell noise
        # would allow.
        a, b = f.center - [1.5, 0], f.center + [1.5, 0]
        prof = slide.g_ph_at(slide.points_along(a, b, 61))
        assert np.abs(np.diff(prof)).max() / f.g_ph_base_s < 0.02


def test_defect_share_and_depth(slides):
    shares = []
    for s in slides:
        defective = [(i, f) for i, f in enumerate(s.films) if f.defect is not None]
        shares.append(len(defective) / len(s.films))
        for i, f in defective:
            g, smooth, pts = _smooth_field(s, i)
            d = f.defect
            core = np.hypot(*(pts - d.center).T) < 0.5 * d.radius
            assert core.sum() > 10
            drop = smooth[core] / g[core]
            assert np.all((drop > 5 - 1e-3) & (drop < 20 + 1e-3)), f.id
            far = np.hypot(*(pts - d.center).T) > d.radius + 0.3
            assert np.allclose(g[far], smooth[far], rtol=1e-5)
    assert all(0.10 <= share <= 0.20 for share in shares)
    kinds = {f.defect.kind for s in slides for f in s.films if f.defect}
    assert kinds == {"pinholes", "degraded"}


def test_dark_conductance_is_under_2_percent_of_g_ph(slide):
    for f in slide.films:
        a, b = f.center - [1.0, 0.5], f.center + [1.0, 0.5]
        g_dark, g_ph = slide.conductance_along(a, b)
        assert 0 < g_dark < 0.02 * g_ph


# --- surface --------------------------------------------------------------------------------


def test_surface_is_tilted_and_bowed_by_0_1_to_0_3_mm(slides):
    for s in slides:
        x0, y0, x1, y1 = s.glass_mm
        xx, yy = np.meshgrid(np.linspace(x0, x1, 80), np.linspace(y0, y1, 60))
        z = s.surface_z(xx, yy, include_film=False)
        assert 0.1 - 1e-6 <= z.max() - z.min() <= 0.3 + 1e-6
        # A fitted plane has a real slope, and the residual is the bow.
        design = np.column_stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])
        coef, *_ = np.linalg.lstsq(design, z.ravel(), rcond=None)
        tilt = math.hypot(coef[0], coef[1]) * math.hypot(x1 - x0, y1 - y0)
        assert tilt > 0.02
        # So a fixed touchdown height is wrong somewhere among the films.
        tops = np.array([s.surface_z(*f.center) for f in s.films])
        assert tops.max() - tops.min() > 0.05


def test_surface_height_includes_the_film(slide):
    f = slide.films[3]
    x, y = f.center
    film_top = slide.surface_z(x, y)
    glass = slide.surface_z(x, y, include_film=False)
    assert film_top - glass == pytest.approx(1e-3 * slide.thickness_at(f.center), rel=1e-9)
    gx, gy = slide.glass_mm[0] + 1, slide.glass_mm[1] + 1
    assert slide.surface_z(gx, gy) == slide.surface_z(gx, gy, include_film=False)


# --- queries --------------------------------------------------------------------------------


def test_film_lookup_matches_the_exact_polygons(slide):
    rng = np.random.default_rng(7)
    pts = np.concatenate([
        rng.uniform(slide.glass_mm[:2], slide.glass_mm[2:], (4000, 2)),
        # and points hugging the rims, where a sloppy lookup would fail
        np.concatenate([f.outline.vertices * 1.0 + rng.normal(0, 0.02, (256, 2))
                        for f in slide.films[:6]]),
    ])
    idx = slide.film_index_at(pts)
    for i, f in enumerate(slide.films):
        assert np.array_equal(idx == i, f.region.contains(pts)), f.id
    assert np.any(idx == -1) and np.any(idx >= 0)


def test_conductance_along_the_contact_line(slide):
    i = 17
    f = slide.films[i]
    a, b = f.center - [2.0, 0.3], f.center + [2.0, 0.3]
    g_dark, g_ph = slide.conductance_along(a, b)
    samples = slide.g_ph_at(slide.points_along(a, b, 400))
    assert g_ph == pytest.approx(samples.mean(), rel=2e-3)
    assert g_dark == pytest.approx(f.dark_ratio * g_ph)
    # Off the film, half off, or bridging two films: an open circuit.
    glass = np.array(slide.glass_mm[:2]) + 1.0
    assert slide.conductance_along(glass, glass + [4.5, 0]) == (0.0, 0.0)
    edge = f.outline.vertices[0]
    assert slide.conductance_along(edge - [2, 0], edge + [2, 0]) == (0.0, 0.0)
    nxt = slide.films[i + 1].center
    assert slide.conductance_along(f.center, nxt) == (0.0, 0.0)


def test_queries_are_vectorised_and_agree_with_single_calls(slide):
    rng = np.random.default_rng(3)
    f = slide.films[10]
    mids = f.center + rng.uniform(-2, 2, (50, 2))
    yaw = np.radians(rng.uniform(0, 44, 50))
    half = 2.25 * np.column_stack([np.cos(yaw), np.sin(yaw)])
    g_dark, g_ph = slide.conductance_along(mids - half, mids + half)
    assert g_ph.shape == (50,)
    for k in range(0, 50, 7):
        gd, gp = slide.conductance_along(mids[k] - half[k], mids[k] + half[k])
        assert gp == pytest.approx(g_ph[k], rel=1e-6) and gd == pytest.approx(g_dark[k],
                                                                             rel=1e-6)
    z = slide.surface_z(mids[:, 0], mids[:, 1])
    assert z.shape == (50,) and z[4] == pytest.approx(slide.surface_z(*mids[4]))
    assert slide.thickness_along(mids[0] - half[0], mids[0] + half[0], 25).shape == (25,)


def test_valid_contacts_by_the_core_check_always_close_the_circuit(slide):
    rules = ContactRules()
    rng = np.random.default_rng(11)
    checked = closed = 0
    for f in slide.films:
        region = f.region
        for _ in range(20):
            pose = Pose(*(f.center + rng.uniform(-1.2, 1.2, 2)), rng.uniform(0, 44))
            if not check_contact(pose, region, rules=rules):
                continue
            checked += 1
            a, b = pose.endpoints(rules.contact_length)
            assert slide.segment_on_film(a, b, f.id, clearance_mm=0.5)
            closed += slide.conductance_along(a, b)[1] > 0
    assert checked > 100 and closed == checked


def test_truth_regions_plug_into_the_core(slide):
    films = slide.film_set().films
    assert [f.id for f in films] == [f.id for f in slide.films]
    assert films[0].metadata["composition"] == 0.0
    truth = slide.films[5]
    mask = slide.mask_region(truth.id)
    assert mask.area() == pytest.approx(truth.region.area(), rel=0.01)
    a, b = truth.center - [1.5, 0.2], truth.center + [1.5, 0.2]
    assert mask.clearance(a, b) == pytest.approx(truth.region.clearance(a, b), abs=0.05)


def test_same_seed_same_slide_other_seed_other_slide(slide):
    again = Slide.generate(seed=0)
    for name in ("label", "thickness_um", "g_ph_s", "mottle"):
        assert np.array_equal(getattr(again.maps, name), getattr(slide.maps, name))
    other = Slide.generate(seed=1, rows=2, cols=2)
    assert not np.allclose(other.films[0].outline.radii, slide.films[0].outline.radii)


def test_damage_lowers_g_ph_along_the_scratch_and_is_logged(tmp_path):
    s = Slide.generate(seed=5, rows=1, cols=2)
    s.log = TruthLog(tmp_path / "events.jsonl")
    f = s.films[0]
    a, b = f.center - [1.5, 0], f.center + [1.5, 0]
    before = s.conductance_along(a, b)[1]
    event = s.record_damage(a, b, overtravel_mm=0.7, t_sim=12.5)
    assert event is not None and event.film == f.id
    assert s.conductance_along(a, b)[1] < 0.2 * before
    line = (tmp_path / "events.jsonl").read_text().splitlines()
    assert len(line) == 1 and '"damage"' in line[0] and '"t_sim": 12.5' in line[0]
    glass = np.array(s.glass_mm[:2]) + 0.5
    assert s.record_damage(glass, glass + 1, 0.7) is None


def test_truth_dump_round_trips(tmp_path):
    s = Slide.generate(seed=6, rows=2, cols=3)
    dump_truth(s, tmp_path)
    maps = np.load(tmp_path / "maps.npz")
    assert set(np.unique(maps["label"])) == set(range(len(s.films) + 1))
    on = maps["label"] > 0
    assert np.all(maps["g_dark_S"][on] < 0.02 * maps["g_ph_S"][on])
    assert np.all(maps["g_ph_S"][~on] == 0)
    again = load_slide(tmp_path)
    assert np.array_equal(again.maps.g_ph_s, s.maps.g_ph_s)
    (tmp_path / "slide.json").write_text("{}")
    with pytest.raises(ValueError, match="not a slide truth file"):
        load_slide(tmp_path)


def test_fixed_ranges_meet_the_issue():
    assert RANGES.dark_ratio[1] < 0.02
    assert RANGES.g_ph_decades >= 1.0
    assert RANGES.bandgap_ev == (2.3, 1.6)
