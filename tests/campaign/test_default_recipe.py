"""The default recipe, end to end, on a small slide: checked against the simulator's truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import spearmanr

from labflow.geometry import Pose
from labflow.store import Store
from labflow_sim.truth import load_slide


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, small_slide_recipe, run_labflow):
    tmp = tmp_path_factory.mktemp("campaign")
    # An exact bench: these tests check G_ph and validity against the truth along the
    # intended line (the realistic bench's errors are measured by `labflow bench placement`).
    recipe = small_slide_recipe("photoconductivity.yaml", tmp,
                                {"bench: realistic": "bench: ideal"})
    proc = run_labflow("run", recipe, "--out", tmp / "run")
    assert proc.returncode == 0, proc.stderr
    (tmp / "stdout.txt").write_text(proc.stdout)
    return tmp


@pytest.fixture(scope="module")
def run(run_dir):
    store = Store(run_dir / "run")
    rows = list(store.measurements())
    films = store.films()
    store.close()
    summary = json.loads((run_dir / "run" / "summary.json").read_text())
    stdout = (run_dir / "stdout.txt").read_text()
    return summary, rows, films, load_slide(run_dir / "truth"), stdout


@pytest.fixture(scope="module")
def analysis(run_dir):
    return json.loads((run_dir / "run" / "analysis.json").read_text())


def test_every_film_is_found_and_named(run):
    summary, _, films, slide, _ = run
    assert summary["state"] == "finished" and summary["films"] == 8
    assert sorted(f["id"] for f in films) == sorted(f"{r}{c}" for r in "AB" for c in (1, 2, 3, 4))


def test_every_contact_is_judged_as_the_truth_says(run):
    _, rows, _, slide, _ = run
    assert len(rows) >= 12
    for r in rows:
        a, b = Pose(r["x_mm"], r["y_mm"], r["yaw_deg"]).endpoints(4.5)
        on_film = slide.segment_on_film(a, b, r["film"])
        assert on_film == r["valid"], f"{r['film']}/{r['pose']}: {r['status']} {r['reason']}"


def test_photoconductance_matches_the_truth_along_each_contact(run):
    _, rows, _, slide, _ = run
    valid = [r for r in rows if r["valid"]]
    assert len(valid) >= 12
    errors = []
    for r in valid:
        a, b = Pose(r["x_mm"], r["y_mm"], r["yaw_deg"]).endpoints(4.5)
        truth = float(slide.conductance_along(a, b)[1])
        errors.append(abs(r["fields"]["g_ph_S"] / truth - 1))
    assert max(errors) < 0.05


def test_photoconductance_rises_with_composition(run):
    _, rows, films, _, _ = run
    composition = {f["id"]: f["metadata"]["composition"] for f in films}
    medians = {}
    for fid in composition:
        values = [r["fields"]["g_ph_S"] for r in rows if r["film"] == fid and r["valid"]]
        if values:
            medians[fid] = float(np.median(values))
    rho = spearmanr([composition[f] for f in medians], list(medians.values())).statistic
    assert len(medians) >= 6 and rho >= 0.9


def test_the_run_prints_its_directory_and_a_three_line_summary(run):
    summary, *_, stdout = run
    lines = stdout.strip().splitlines()
    # The counts line (changed on purpose by issue 21) is what summary.json counts.
    assert lines[-3].startswith("run: ")
    assert lines[-2].startswith(f"{summary['planned']} planned: {summary['measurements']} "
                                f"measured ({summary['valid']} valid")
    assert summary["planned"] == 24 and summary["unplaced"] == summary["skipped"] == 0
    assert lines[-1].startswith("time: ")


def test_the_non_uniformity_flag_finds_the_defects_contacts_cross(run, analysis, capsys):
    from labflow_maps.rates import flag_rates

    *_, slide, _ = run
    result = analysis["0"]["film-maps#0"]
    rates = flag_rates(result, slide)
    with capsys.disabled():
        print(f"\nflag rates on the small default run: {rates}")
    # Every defect a contact crossed is found; few clean films are flagged (both reported).
    assert rates["detection_rate_crossed"] in (None, 1.0)
    assert rates["false_alarm_rate"] <= 0.15
    # The per-film maps and the trend came from the run itself, as it went.
    assert len(result["films"]) == 8 and result["trend"]["spearman"] >= 0.9


def test_the_run_keeps_the_bench_truth_and_an_ideal_bench_lands_as_intended(run_dir):
    truth = run_dir / "run" / "sim-truth"
    bench = json.loads((truth / "bench.json").read_text())
    assert set(bench["errors"].values()) == {0.0} and bench["exchanges"] == []
    lines = [json.loads(t) for t in (truth / "contacts.jsonl").read_text().splitlines()]
    events = [json.loads(t) for t in (truth / "events.jsonl").read_text().splitlines()]
    assert len(lines) == sum(e["kind"] == "touchdown" for e in events) >= 12
    for line in lines:
        # The run calibrates itself (calibrate stage): its frame and arm model are fitted
        # from noisy sightings, so even an exact bench lands within the fit's accuracy.
        assert line["actual"][:2] == pytest.approx(line["intended"][:2], abs=0.03)
        assert line["actual"][2] == pytest.approx(line["intended"][2], abs=0.15)
        assert line["poor"] is False and line["contact_ohm"] == 0.0 and line["intensity"] == 1.0
        assert line["overtravel_mm"] > 0


def test_the_slide_already_on_the_bed_registers_where_it_was_imaged(run):
    summary, *_ = run
    reg = summary["registration"]["0"]  # the one-slide recipe registers too: no exchange
    assert reg["films_matched"] == reg["films_imaged"] == 8 and "refused" not in reg
    assert abs(reg["dx_mm"]) < 0.01 and abs(reg["dy_mm"]) < 0.01
    assert abs(reg["rotation_deg"]) < 0.02 and reg["residual_mm"] < 0.02


def test_the_maps_use_each_films_own_outline_after_registration(analysis):
    films = analysis["0"]["film-maps#0"]["films"]
    assert len(films) == 8 and not any(f["map"]["approximate"] for f in films)
