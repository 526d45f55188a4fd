"""``labflow calibrate --auto`` as a command: bad input is one line, exit 2, and no file."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_auto_without_a_recipe_is_refused(tmp_path, run_labflow):
    out = tmp_path / "cal.json"
    proc = run_labflow("calibrate", "--auto", "--out", out)
    assert proc.returncode == 1 and not out.exists()  # a usage error, as everywhere
    assert proc.stderr.strip().splitlines() == [
        "labflow: --auto needs --recipe RECIPE (its bed camera and motion devices)"]


def test_tips_out_of_view_stop_it_with_one_line_and_no_file(tmp_path, run_labflow):
    # Travelling 8 mm up, the tips are out of the bed camera's focus in every frame.
    text = (ROOT / "recipes" / "photoconductivity.yaml").read_text()
    edited = text.replace("surface_z_mm: 1.0,", "surface_z_mm: 1.0, travel_z_mm: 8.0,", 1)
    assert edited != text
    recipe = tmp_path / "high.yaml"
    recipe.write_text(edited)
    out = tmp_path / "cal.json"
    proc = run_labflow("calibrate", "--auto", "--recipe", recipe, "--out", out,
                       "--sightings", "8")
    assert proc.returncode == 2, proc.stderr
    assert not out.exists()
    lines = proc.stderr.strip().splitlines()
    assert lines == ["labflow: 0 tip sightings are too few: the fit needs at least 8 (the tips "
                     "were not visible in 8 of 8 frames)"], lines
