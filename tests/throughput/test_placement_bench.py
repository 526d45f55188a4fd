"""`labflow bench placement`: its scoring on hand-made truth lines and films whose answers are
worked out by hand, its recipe edits, its one-line errors, and one tiny run end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from labflow.errors import UsageError
from labflow.geometry import MaskRegion, PixelFrame, PolygonRegion, Pose
from labflow_fourpoint.bench.placement import (
    RECIPE,
    as_imaged,
    bench_recipe,
    by_slide,
    column,
    g_ph_errors,
    owners,
    placement_error,
    region_centroid,
    yaw_error,
)

ROOT = Path(__file__).resolve().parents[2]
# The JSON's keys, as DESIGN.md section 5 fixes them.
KEYS = {"contacts", "placement_median_mm", "placement_p95_mm", "placement_max_mm",
        "yaw_p95_deg", "truly_valid_rate", "off_film", "overtravel_p01_mm", "overtravel_p99_mm",
        "poor_rate", "g_ph_error_median", "per_hour"} | {"poor_left_rate", "unclaimed"}  # and more


def line(film="A1", pose=0, intended=(0.0, 0.0, 0.0), actual=(0.0, 0.0, 0.0),
         offset=(0.0, 0.0), margin=1.0, overtravel=0.05, poor=False, **extra):
    """One contacts.jsonl line."""
    return {"film": film, "pose": pose, "intended": list(intended), "actual": list(actual),
            "film_offset_true": list(offset), "edge_margin_mm": margin,
            "overtravel_mm": overtravel, "contact_ohm": 2000.0, "poor": poor,
            "intensity": 1.0, **extra}


# --- labflow's centroid of a stored film ------------------------------------------------------


def test_a_mask_regions_centroid_is_its_pixels_mean_in_mm():
    mask = np.zeros((4, 8), bool)
    mask[1:3, 2:6] = True  # columns 2..5 (mean 3.5), rows 1..2 (mean 1.5)
    region = MaskRegion(mask, PixelFrame((10.0, 20.0), 0.5))
    assert region_centroid(region) == pytest.approx((10 + 0.5 * 3.5, 20 + 0.5 * 1.5))


@pytest.mark.parametrize("vertices", [
    [(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)],  # an L: 2 x 1 and 1 x 1 squares
    [(0, 2), (1, 2), (1, 1), (2, 1), (2, 0), (0, 0)],  # the same L, clockwise
])
def test_a_polygons_centroid_is_its_area_centroid(vertices):
    # (2 * (1, 0.5) + 1 * (0.5, 1.5)) / 3
    assert region_centroid(PolygonRegion(np.array(vertices, float))) == pytest.approx(
        (2.5 / 3, 2.5 / 3))


# --- one touchdown ----------------------------------------------------------------------------


def test_placement_error_compares_the_true_offset_with_the_intended_one():
    # labflow meant 1 mm right of its centroid (10, 10); the midpoint truly landed 1.3 mm
    # right of and 0.4 mm below the true centroid: 0.3 and 0.4 mm off, 0.5 mm in all.
    c = line(intended=(11.0, 10.0, 20.0), offset=(1.3, 0.4))
    assert placement_error(c, (10.0, 10.0)) == pytest.approx(0.5)


def test_placement_error_counts_labflows_own_centroid_error():
    # Perfect mechanics (the midpoint lands at the commanded (11, 10), 1 mm from the true
    # centroid (10, 10)), but segmentation put the film's centroid 0.2 mm to the right.
    c = line(intended=(11.0, 10.0, 0.0), actual=(11.0, 10.0, 0.0), offset=(1.0, 0.0))
    assert placement_error(c, (10.2, 10.0)) == pytest.approx(0.2)
    assert placement_error(c, (10.0, 10.0)) == pytest.approx(0.0)


@pytest.mark.parametrize(("intended", "actual", "error"), [
    (40.0, 40.5, 0.5),
    (44.0, 0.0, -44.0),
    (1.0, 179.0, -2.0),  # a line at 179 deg is the line at -1 deg
    (10.0, 9.0, -1.0),
])
def test_yaw_error_is_the_undirected_lines_angle_difference(intended, actual, error):
    c = line(intended=(0, 0, intended), actual=(0, 0, actual))
    assert yaw_error(c) == pytest.approx(error)


# --- a bench's column -------------------------------------------------------------------------


def row(x, y, film="A1", pose=0, g_ph=1e-8, valid=True, batch="0"):
    """One stored measurement, as ``Store.measurements`` gives it."""
    return {"batch": batch, "film": film, "pose": pose, "x_mm": x, "y_mm": y, "yaw_deg": 10.0,
            "valid": valid, "fields": {"g_ph_S": g_ph}}


def no_truth(slide, pose):
    raise AssertionError("no G_ph truth is needed here")


def four_contacts():
    """Four touchdowns on film A1 (labflow's centroid at the origin), each meant at (x, 0) and
    landing e mm further right: placement errors 0.1, 0.2, 0.3, 0.5 mm."""
    return [
        line(pose=0, intended=(1, 0, 10), actual=(1.1, 0, 10.5), offset=(1.1, 0), margin=1.0,
             overtravel=0.05),
        line(pose=1, intended=(2, 0, 10), actual=(2.2, 0, 9.0), offset=(2.2, 0), margin=0.3,
             overtravel=0.06),
        line(pose=2, intended=(3, 0, 10), actual=(3.3, 0, 12.0), offset=(3.3, 0), margin=0.1,
             overtravel=0.07, poor=True),
        line(pose=3, intended=(4, 0, 10), actual=(4.5, 0, 6.0), offset=(4.5, 0), margin=-0.2,
             overtravel=0.10),
    ]


def test_a_column_from_hand_made_lines():
    # Truth G_ph 1e-8 S everywhere; measured 1.01, 1.03 and 1.02 times it (and one invalid).
    rows = [row(1, 0, g_ph=1.01e-8), row(2, 0, g_ph=1.03e-8), row(3, 0, g_ph=1.02e-8),
            row(4, 0, valid=False)]
    got = column(four_contacts(), rows, {("0", "A1"): (0.0, 0.0)}, lambda s, p: 1e-8, 120.5)
    assert set(got) == KEYS
    # Percentiles interpolate linearly between the sorted values (positions q/100 * (n - 1)).
    assert got == pytest.approx({
        "contacts": 4,
        "unclaimed": 0,
        "placement_median_mm": 0.25,
        "placement_p95_mm": 0.3 + 0.85 * 0.2,
        "placement_max_mm": 0.5,
        "yaw_p95_deg": 2 + 0.85 * 2,  # |errors| 0.5, 1, 2, 4
        "truly_valid_rate": 0.5,  # margins 1.0 and exactly 0.3 count
        "off_film": 1,
        "overtravel_p01_mm": 0.05 + 0.03 * 0.01,
        "overtravel_p99_mm": 0.07 + 0.97 * 0.03,
        "poor_rate": 0.25,
        "poor_left_rate": 0.25,  # the poor touchdown was its measurement's only one
        "g_ph_error_median": 0.02,
        "per_hour": 120.5,
    })


def test_a_touchdown_no_measurement_claims_counts_where_it_landed_not_its_placement():
    # A touch-off 0.4 mm from the only measurement's pose, landing off the film.
    lines = [line(intended=(1, 0, 0), offset=(1, 0)),
             line(pose=None, intended=(1.4, 0, 5), offset=(3, 0), margin=-0.1)]
    got = column(lines, [row(1, 0, g_ph=1e-8)], {("0", "A1"): (0.0, 0.0)},
                 lambda s, p: 1e-8, 100.0)
    assert (got["contacts"], got["unclaimed"], got["off_film"]) == (2, 1, 1)
    assert got["placement_max_mm"] == 0.0 and got["yaw_p95_deg"] == 0.0


def test_a_reseat_that_made_a_good_contact_leaves_no_poor_one():
    # One measurement, two touchdowns at its pose: poor and lifted, then re-seated good.
    lines = [line(intended=(1, 0, 0), offset=(1, 0), poor=True),
             line(intended=(1, 0, 0), offset=(1, 0))]
    got = column(lines, [row(1, 0, g_ph=1e-8)], {("0", "A1"): (0.0, 0.0)},
                 lambda s, p: 1e-8, 100.0)
    assert (got["poor_rate"], got["poor_left_rate"]) == (0.5, 0.0)
    flipped = column(lines[::-1], [row(1, 0, g_ph=1e-8)], {("0", "A1"): (0.0, 0.0)},
                     lambda s, p: 1e-8, 100.0)
    assert flipped["poor_left_rate"] == 1.0  # measured through the poor one


def test_a_column_matches_each_slides_lines_to_that_slides_films():
    # The same film name on two slides of a campaign, labflow's centroids 5 mm apart.
    lines = [line(slide="0", intended=(1, 0, 0), offset=(1, 0)),
             line(slide="1", intended=(6, 0, 0), offset=(1.4, 0))]
    rows = [row(1, 0, valid=False), row(6, 0, valid=False, batch="1")]
    got = column(lines, rows, {("0", "A1"): (0.0, 0.0), ("1", "A1"): (5.0, 0.0)}, no_truth,
                 100.0)
    assert got["placement_median_mm"] == pytest.approx(0.2)
    assert got["placement_max_mm"] == pytest.approx(0.4)
    assert got["g_ph_error_median"] is None  # no valid measurement: no figure, not a zero


def test_a_touchdown_counts_against_the_film_labflow_measured_there():
    # The truth names the film under the midpoint, B1; labflow measured A1 there, and it is
    # A1's centroid (0, 0) the intended offset is taken from: (1, 0) against the true (1.2, 0).
    lines = [line(film="B1", intended=(1, 0, 0), offset=(1.2, 0))]
    centroids = {("0", "A1"): (0.0, 0.0), ("0", "B1"): (-5.0, 0.0)}
    got = column(lines, [row(1.0, 0.0, film="A1")], centroids, lambda s, p: 1e-8, 100.0)
    assert got["placement_max_mm"] == pytest.approx(0.2)


def test_touchdowns_go_to_the_measurement_at_their_intended_midpoint():
    lines = [line(intended=(10.0, 5.0, 0)), line(intended=(10.6, 5.0, 0)),
             line(intended=(10.0, 5.0, 0), slide="1"), line(intended=(20.0, 5.0, 0))]
    rows = [row(10.6, 5.0, pose=1), row(10.0004, 5.0003, pose=0), row(10.0, 5.0, batch="1")]
    got = owners(lines, rows)
    assert got[:3] == [rows[1], rows[0], rows[2]]
    assert got[3] is None  # nothing was measured there


def test_a_touchdown_on_a_film_the_store_lacks_is_named():
    with pytest.raises(ValueError, match="0/B7"):
        column([line(film="B7")], [row(0, 0, film="B7", valid=False)],
               {("0", "A1"): (0.0, 0.0)}, no_truth, 100.0)


def test_g_ph_is_scored_along_the_last_touchdowns_actual_line():
    # Truth: G_ph rises with the actual line's x, 1e-8 S at x = 0.
    seen = []

    def truth_along(slide, pose):
        seen.append((slide, pose))
        return 1e-8 * (1 + pose.x)

    lines = [line(pose=0, intended=(1, 0, 5), actual=(0.0, 0.0, 5.0)),  # re-seated: not this
             line(pose=1, intended=(1, 0, 5), actual=(1.0, 0.0, 5.0)),
             line(pose=2, intended=(3, 0, 5), actual=(3.0, 0.0, 5.0))]
    rows = [row(1, 0, g_ph=2.2e-8), row(3, 0, pose=1, valid=False, g_ph=1e-9)]
    assert g_ph_errors(lines, owners(lines, rows), truth_along) == pytest.approx([0.1])
    assert seen == [("0", Pose(1.0, 0.0, 5.0))]


def test_by_slide_shows_each_slides_systematic_error_and_signed_g_ph():
    # Slide 0: both contacts land 0.1 mm right of their intent; slide 1: 0.2 mm up, and its
    # G_ph reads 2 % low with the LEDs at 98 %.
    lines = [line(intended=(1, 0, 0), offset=(1.1, 0), intensity=0.99),
             line(intended=(2, 0, 0), offset=(2.1, 0), intensity=0.99),
             line(slide="1", intended=(1, 0, 0), offset=(1, 0.2), intensity=0.98)]
    rows = [row(1, 0), row(2, 0), row(1, 0, batch="1", g_ph=0.98e-8)]
    centroids = {("0", "A1"): (0.0, 0.0), ("1", "A1"): (0.0, 0.0)}
    got = by_slide(lines, rows, centroids, lambda s, p: 1e-8)
    assert [g[:5] for g in got] == [("0", 2, 0.1, 0.1, "+0.100, +0.000"),
                                    ("1", 1, 0.2, 0.2, "+0.000, +0.200")]
    assert [g[7:] for g in got] == [("+0.000%", 0.99), ("-2.000%", 0.98)]


def test_a_registered_slides_poses_are_scored_on_the_slide_as_imaged():
    # Slide 1 was registered on the bed 0.5 mm along +x and turned 90 deg about (10, 0): a
    # stored pose at (10.5, 1) yaw 95 was meant at (11, 0) yaw 5 on the slide as imaged.
    reg = {"1": {"dx_mm": 0.5, "dy_mm": 0.0, "rotation_deg": 90.0, "center_mm": [10.0, 0.0]},
           "2": {"refused": "too few films", "films_imaged": 3, "films_seen": 0}}
    contacts = [line(intended=(10.5, 1.0, 95.0), slide="1"),
                line(intended=(3.0, 4.0, 5.0), slide="2")]
    rows = [{"batch": "1", "x_mm": 10.5, "y_mm": 1.0, "yaw_deg": 95.0},
            {"batch": "2", "x_mm": 3.0, "y_mm": 4.0, "yaw_deg": 5.0}]
    moved, stored = as_imaged(contacts, rows, reg)
    assert moved[0]["intended"] == pytest.approx([11.0, 0.0, 5.0])
    assert (stored[0]["x_mm"], stored[0]["y_mm"], stored[0]["yaw_deg"]) == pytest.approx(
        (11.0, 0.0, 5.0))
    assert moved[1]["intended"] == [3.0, 4.0, 5.0] and stored[1] == rows[1]  # not registered


# --- the recipe it runs -----------------------------------------------------------------------


def test_the_bench_recipe_sets_the_bench_and_seed_and_drops_sinks(tmp_path):
    path = bench_recipe(RECIPE, "ideal", 2, 7, tmp_path)
    doc = yaml.safe_load(path.read_text())
    lab = doc["devices"]["lab"]["params"]
    assert (lab["bench"], lab["seed"]) == ("ideal", 7)
    assert "truth_dir" not in lab  # each run's truth is its own sim-truth/
    capture = next(s for s in doc["pipeline"] if s["stage"] == "capture")
    assert capture["params"]["count"] == 2
    assert "stream" not in doc and "analysis" not in doc
    assert [s["stage"] for s in doc["pipeline"]] == [
        s["stage"] for s in yaml.safe_load(RECIPE.read_text())["pipeline"]]


def test_several_slides_of_a_one_slide_recipe_is_one_clear_error(tmp_path):
    with pytest.raises(UsageError, match="needs a campaign recipe"):
        bench_recipe(ROOT / "recipes" / "photoconductivity.yaml", "ideal", 2, 0, tmp_path)
    with pytest.raises(UsageError, match="one sim-lab device"):
        bench_recipe(ROOT / "recipes" / "photoconductivity-bench.yaml", "ideal", 1, 0,
                     tmp_path)


@pytest.mark.parametrize(("args", "message"), [
    (["--slides", "0"], "--slides must be between 1 and 29"),
    (["--recipe", "nowhere.yaml"], "nowhere.yaml: no such recipe"),
    (["--json", "no/such/dir/out.json"], "its folder does not exist"),
])
def test_bad_arguments_get_one_line(run_labflow, args, message):
    proc = run_labflow("bench", "placement", *args, timeout=120)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_keep_refuses_a_folder_that_holds_a_run_already(tmp_path, run_labflow):
    (tmp_path / "ideal").mkdir()
    proc = run_labflow("bench", "placement", "--bench", "ideal", "--keep", tmp_path,
                       timeout=120)
    assert proc.returncode != 0 and "exists already" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


# --- end to end -------------------------------------------------------------------------------


def test_one_small_slide_on_the_ideal_bench(tmp_path, small_slide_recipe, run_labflow):
    recipe = small_slide_recipe("photoconductivity-campaign.yaml", tmp_path)
    out, keep = tmp_path / "placement.json", tmp_path / "keep"
    proc = run_labflow("bench", "placement", "--recipe", recipe, "--slides", "1",
                       "--bench", "ideal", "--json", out, "--keep", keep, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert (keep / "ideal" / "store.sqlite").exists()
    assert json.loads((keep / "ideal" / "sim-truth" / "bench.json").read_text())
    got = json.loads(out.read_text())
    assert list(got) == ["ideal"]
    ideal = got["ideal"]
    assert set(ideal) == KEYS
    assert ideal["contacts"] >= 12
    # The ideal bench: only calibration and segmentation move a contact off its intent.
    assert ideal["placement_median_mm"] < 0.2
    assert ideal["placement_max_mm"] < 0.5
    assert ideal["yaw_p95_deg"] < 0.1
    assert ideal["truly_valid_rate"] > 0.9 and ideal["off_film"] == 0
    assert ideal["poor_rate"] == 0
    assert 0 < ideal["overtravel_p01_mm"] <= ideal["overtravel_p99_mm"] < 0.2
    assert ideal["g_ph_error_median"] < 0.05
    assert 100 < ideal["per_hour"] < 200
    assert "truly valid" in proc.stdout and "by slide:" in proc.stdout
