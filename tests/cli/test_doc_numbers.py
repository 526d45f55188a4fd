"""The figures the README and the recipes' comments give, where a quick run can check them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from labflow import recipe as recipes
from labflow.cli import main

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
DEMO = ROOT / "recipes" / "demo.yaml"


def number(text: str) -> float:
    return float(text.replace(",", ""))


def one(pattern: str, text: str) -> re.Match[str]:
    found = list(re.finditer(pattern, text, flags=re.S))
    assert len(found) == 1, f"expected one {pattern!r}"
    return found[0]


@pytest.fixture(scope="module")
def demo_summary(tmp_path_factory) -> dict:
    """The demo recipe, run flat out: simulated time does not depend on the time scale."""
    run_dir = tmp_path_factory.mktemp("demo") / "run"
    assert main(["run", str(DEMO), "--out", str(run_dir), "--time-scale", "inf"]) == 0
    return json.loads((run_dir / "summary.json").read_text())


def test_the_demo_recipe_says_what_it_does(demo_summary):
    text = DEMO.read_text()
    claim = one(r"= (\d+) measurements in (\d+) simulated seconds \(([\d.]+) minutes\), which"
                r"\n# at time_scale (\d+) is about (\d+) s of wall time", text)
    n, sim_s, minutes, scale, wall_s = (number(g) for g in claim.groups())
    assert n == demo_summary["measurements"] == demo_summary["valid"]
    assert sim_s == pytest.approx(demo_summary["sim_s"], rel=0.01)
    assert minutes == pytest.approx(demo_summary["sim_s"] / 60, abs=0.05)
    assert scale == recipes.load(DEMO).recipe.clock.time_scale
    # Wall time at the recipe's own scale: the simulated time over the scale, plus start-up.
    paced = demo_summary["sim_s"] / scale
    assert paced <= wall_s <= 1.15 * paced


def test_the_readme_gives_the_demo_the_same_figures(demo_summary):
    claim = one(r"`recipes/demo.yaml` \([^)]*?: (\d+) measurements in (\d+) simulated seconds,"
                r"\s+about (\d+) s of wall time\)", README)
    n, sim_s, wall_s = (number(g) for g in claim.groups())
    assert n == demo_summary["measurements"]
    assert sim_s == pytest.approx(demo_summary["sim_s"], rel=0.01)
    assert wall_s == number(one(r"about (\d+) s of wall time", DEMO.read_text()).group(1))


def test_the_readme_counts_the_default_recipes_films():
    claim = one(r"campaign \((\d+) drop-cast films", README)
    loaded = recipes.load(ROOT / "recipes" / "photoconductivity.yaml")
    assert number(claim.group(1)) == len(loaded.recipe.layout.positions())


def test_the_campaign_figures_follow_from_its_recipe():
    path = ROOT / "recipes" / "photoconductivity-campaign.yaml"
    r = recipes.load(path).recipe
    slides = next(s.params["count"] for s in r.pipeline if s.stage == "capture")
    k = next(s.params["k"] for s in r.pipeline if s.stage == "predict_poses")
    films = len(r.layout.positions())
    comment = one(r"(\d+) slides x (\d+) films x (\d+) poses, ([\d,]+) contacts asked",
                  path.read_text())
    assert [number(g) for g in comment.groups()] == [slides, films, k, slides * films * k]
    readme = one(r"campaign: (\d+) slides\s+exchanged one after another, ([\d,]+) contacts asked",
                 README)
    assert [number(g) for g in readme.groups()] == [slides, slides * films * k]
