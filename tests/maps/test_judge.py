"""The pipeline bench's judging against the simulator's truth: defect films, map error, figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from labflow.geometry import Pose
from labflow.protocols import Film
from labflow_maps.bench.judge import (
    coverage,
    defect_share,
    film_kind,
    judge_slide,
    map_rmse,
    relative_rmse,
)
from labflow_maps.bench.pipeline import arm_recipe, figures, judge_run


@pytest.fixture(scope="module")
def slide():
    from labflow_sim.slide import Slide

    return Slide.generate(seed=3000)


def test_a_defect_film_is_one_whose_defect_covers_a_tenth_of_it():
    inside = np.zeros((12, 12), bool)
    inside[1:11, 1:11] = True  # 100 film cells
    weight = np.zeros((12, 12))
    weight[0, :] = 1.0  # off the film: never counts
    weight[1, 1:11] = 1.0  # 10 cells: 10 %
    assert coverage(weight, inside) == pytest.approx(0.10)
    assert film_kind(coverage(weight, inside)) == "defect"
    weight[1, 1] = 0.49  # below half weight: outside the defect's outline
    assert coverage(weight, inside) == pytest.approx(0.09)
    assert film_kind(coverage(weight, inside)) == "minor"
    assert film_kind(None) == "clean"


def test_relative_rmse_counts_only_mapped_cells_on_the_film():
    truth = np.full((4, 4), 2.0)
    mapped = truth * 1.1
    on_film = np.ones((4, 4), bool)
    on_film[0] = False
    mapped[0] = 100.0  # off the true film: ignored
    mapped[1, 0] = np.nan  # no map value there: ignored
    assert relative_rmse(mapped, truth, on_film) == pytest.approx(0.1)
    assert relative_rmse(np.full((4, 4), np.nan), truth, on_film) is None


def test_a_disc_defect_covers_its_radius_share_squared_of_the_film(slide):
    discs = [(i, f) for i, f in enumerate(slide.films)
             if f.defect is not None and f.defect.kind == "pinholes"]
    assert discs
    for i, f in discs:
        r_eq = 0.5 * f.outline.equivalent_diameter()
        assert defect_share(slide, i) == pytest.approx((f.defect.radius / r_eq) ** 2, abs=0.006)
    clean = next(i for i, f in enumerate(slide.films) if f.defect is None)
    assert defect_share(slide, clean) is None


def _truth_map(slide, index: int, scale: float = 1.0, step: float = 0.1) -> dict:
    """A film map on a grid of its own whose cells hold ``scale`` x the truth at their centres."""
    f = slide.films[index]
    r = f.outline.r_max
    origin = (float(f.center[0] - r), float(f.center[1] - r))
    n = int(2 * r / step) + 1
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    pts = np.stack([origin[0] + jj * step, origin[1] + ii * step], axis=-1)
    mask = slide.film_index_at(pts) == index
    values = np.where(mask, scale * slide.g_ph_at(pts), np.nan)
    return {"values": values, "mask": mask, "origin_mm": origin, "mm_per_px": step}


def test_map_rmse_is_zero_for_the_truth_and_the_scale_error_for_a_scaled_truth(slide):
    i = next(i for i, f in enumerate(slide.films) if f.defect is None)
    assert map_rmse(slide, i, _truth_map(slide, i)) == pytest.approx(0.0, abs=1e-6)
    t = _truth_map(slide, i)["values"]
    t = t[np.isfinite(t)]
    rms_over_mean = float(np.sqrt(np.mean(t**2)) / np.mean(t))  # 1 for a uniform film
    assert map_rmse(slide, i, _truth_map(slide, i, 1.2)) == pytest.approx(
        0.2 * rms_over_mean, rel=1e-4)


def test_films_are_judged_by_where_they_lie_not_by_their_names(slide):
    i = next(i for i, f in enumerate(slide.films) if f.defect is not None)
    truth = slide.films[i]
    film = Film("X9", None, tuple(map(float, truth.region.centroid())), {})
    result = {"film": "X9", "flagged": True, "n": 3, "map": _truth_map(slide, i, 1.5)}
    off_slide = Film("Y1", None, (-50.0, -50.0), {})
    rows = judge_slide(slide, [film, off_slide], [result, {**result, "film": "Y1"}])
    assert len(rows) == 1
    row = rows[0]
    assert row["truth_film"] == truth.id
    assert row["kind"] == film_kind(defect_share(slide, i))
    t = _truth_map(slide, i)["values"]
    t = t[np.isfinite(t)]
    assert row["rmse"] == pytest.approx(0.5 * np.sqrt(np.mean(t**2)) / np.mean(t), rel=1e-4)


def test_figures_count_each_kind_and_leave_uncontacted_clean_films_out():
    def row(kind, flagged, counted=3, rmse=0.1, contacts=3):
        return {"kind": kind, "flagged": flagged, "counted": counted, "rmse": rmse,
                "contacts": contacts}

    rows = ([row("defect", True)] * 3 + [row("defect", False, rmse=0.5)]
            + [row("clean", False)] * 9 + [row("clean", True)]
            + [row("clean", True, counted=0, rmse=None, contacts=0)]
            + [row("minor", True, contacts=5)])
    out = figures(rows, {"films": 16, "planned": 52, "extra_contacts": 4, "per_hour": 130.0}, 3)
    assert out["defect_films"] == 4 and out["defect_flagged_rate"] == 0.75
    assert out["clean_films"] == 10 and out["clean_flagged_rate"] == 0.1
    assert out["minor_defect_films"] == 1 and out["minor_flagged_rate"] == 1.0
    assert out["map_rmse_median"] == pytest.approx(0.1)
    assert out["contacts_per_film"] == pytest.approx(47 / 16, abs=1e-3)
    assert out["planned_per_film"] == pytest.approx(52 / 16, abs=1e-3)
    assert out["extra_contacts"] == 4 and out["extra_over_k"] == pytest.approx(4 / 48, abs=1e-4)


def test_the_adaptive_arm_differs_from_the_fixed_arm_only_in_the_measure_stage(tmp_path):
    recipe = Path(__file__).resolve().parents[2] / "recipes" / "photoconductivity-campaign.yaml"
    policy = {"policy": "coverage", "max_extra": 2}
    docs = {arm: yaml.safe_load(arm_recipe(recipe, arm, 3, 3000, tmp_path / arm, policy)
                                .read_text()) for arm in ("fixed", "adaptive")}
    measure = {arm: next(s for s in d["pipeline"] if s["stage"] == "measure")
               for arm, d in docs.items()}
    assert measure["adaptive"]["params"]["adaptive"] == policy
    assert "adaptive" not in measure["fixed"].get("params", {})
    for d in docs.values():
        d["pipeline"] = [s for s in d["pipeline"] if s["stage"] != "measure"]
        lab = d["devices"]["lab"]["params"]
        assert lab["seed"] == 3000
        assert "analysis" not in d and "stream" not in d
        capture = next(s for s in d["pipeline"] if s["stage"] == "capture")
        assert capture["params"]["count"] == 3
    assert docs["fixed"] == docs["adaptive"]


def test_a_real_run_is_judged_film_by_film(small_run):
    run_dir, planned = small_run
    rows = judge_run(run_dir, {"value_field": "g_ph_S"})
    defect_film = planned[0]["film"]
    by_film = {r["film"]: r for r in rows}
    assert set(by_film) >= {p["film"] for p in planned}
    assert by_film[defect_film]["kind"] in ("defect", "minor")
    assert by_film[defect_film]["flagged"]
    for p in planned:
        if not p["defect"]:
            assert by_film[p["film"]]["kind"] == "clean"
    mapped = [r for r in rows if r["contacts"]]
    assert mapped and all(0 < r["rmse"] < 1 for r in mapped if r["kind"] == "clean")


def test_registered_poses_are_taken_back_onto_the_slide_as_imaged():
    from labflow_maps.loader import imaged_from_bed
    from labflow_vision.registration import RigidMotion

    record = {"dx_mm": 0.3, "dy_mm": -0.2, "rotation_deg": 0.8, "center_mm": [60.0, 45.0]}

    class Records:  # what a store holds of each slide's registration
        def slide_records(self):
            return {"registration": {"0": record, "1": {"refused": "too few films"}}}

    back = imaged_from_bed(Records())
    assert set(back) == {"0"}
    imaged = Pose(40.0, 30.0, 20.0)
    on_bed = RigidMotion.from_record(record).pose(imaged)
    assert np.hypot(on_bed.x - imaged.x, on_bed.y - imaged.y) > 0.2
    again = back["0"].pose(on_bed)
    assert again.x == pytest.approx(imaged.x) and again.y == pytest.approx(imaged.y)
    assert again.theta_deg == pytest.approx(imaged.theta_deg)


def _kept_fixed_arm(run_dir: Path, tmp_path: Path) -> Path:
    """A kept bench folder whose fixed arm is ``run_dir`` (seeds 3000-3001), as --keep leaves."""
    import shutil

    recipe = Path(__file__).resolve().parents[2] / "recipes" / "photoconductivity-campaign.yaml"
    arm_recipe(recipe, "fixed", 2, 3000, tmp_path / "kept" / "fixed", {})
    shutil.copytree(run_dir, tmp_path / "kept" / "fixed" / "run",
                    ignore=shutil.ignore_patterns("report"))
    return tmp_path / "kept"


def _judge_again(kept: Path, out: Path, **extra) -> dict:
    """``labflow bench maps --pipeline --judge KEPT --json OUT``; the JSON it wrote."""
    import argparse
    import json

    from labflow_maps.bench import MapsBench

    args = argparse.Namespace(pipeline=True, judge=str(kept), slides=None, seed=None,
                              arm="both", policy="disagreement", max_extra=3, recipe=None,
                              json=str(out), keep=None, **extra)
    assert MapsBench().run(args) == 0
    return json.loads(out.read_text())


def test_kept_runs_are_judged_again_without_running(small_run, tmp_path, capsys):
    run_dir, _ = small_run
    kept = _kept_fixed_arm(run_dir, tmp_path)
    figures_ = _judge_again(kept, tmp_path / "maps.json")
    assert list(figures_) == ["fixed"]
    assert figures_["fixed"]["seeds"] == [3000, 3001]
    assert figures_["fixed"]["films"] == len(judge_run(run_dir, {}))
    assert "judged again from" in capsys.readouterr().out
    assert (kept / "fixed" / "films.json").is_file()


def test_map_model_judges_kept_runs_with_the_asked_map(small_run, tmp_path, capsys):
    run_dir, _ = small_run
    kept = _kept_fixed_arm(run_dir, tmp_path)
    medians = {}
    for model in ("gaussian", "line-gp"):
        figures_ = _judge_again(kept, tmp_path / f"{model}.json", map_model=model)
        assert f"maps: {model}" in capsys.readouterr().out
        medians[model] = figures_["fixed"]["map_rmse_median"]
    rows = judge_run(run_dir, {"map_model": "line-gp"})
    assert medians["line-gp"] == pytest.approx(
        float(np.median([r["rmse"] for r in rows if r["rmse"] is not None])), abs=1e-4)
    assert medians["line-gp"] != medians["gaussian"]
