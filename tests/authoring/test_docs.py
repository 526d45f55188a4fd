"""The authoring guide and the recipe reference: the walkthrough's code runs, and the reference
parts match the code they describe."""

from __future__ import annotations

import re

import pytest

from labflow import hookspecs, protocols, recipe
from labflow.scaffold import reference

GUIDE = reference.DOCS / "plugins.md"
RECIPES = reference.DOCS / "recipes.md"


def test_the_walkthrough_plugin_installs_and_its_tests_pass(authoring_plugins):
    built = authoring_plugins
    assert ("photoprobe", "end_effector", "photoprobe") in built.listed
    results = built.results("test_photoprobe") | built.results("test_wire")
    assert {"test_recipe_runs", "test_one_contact_on_the_led_wire"} <= set(results), built.output
    assert not any(results.values()), built.output


def test_the_guide_is_in_the_order_the_issue_asks():
    heads = re.findall(r"^## (.+)$", GUIDE.read_text(), flags=re.M)
    assert heads == ["What a plugin is", "Walkthrough: a new end effector",
                     "A serial instrument", "Simulating your instrument", "Reference",
                     "Publishing"]


def test_the_guide_quotes_the_serial_scaffold_as_it_is(tmp_path):
    """Each block marked `# from the scaffold: PATH` is a verbatim part of that file as
    `labflow new-plugin srp_probe --kind serial-device` writes it."""
    from labflow import scaffold

    root = scaffold.generate("srp_probe", "serial-device", tmp_path)
    quoted = re.findall(r"^```\w+\n# from the scaffold: (\S+)\n(.*?)^```", GUIDE.read_text(),
                        flags=re.M | re.S)
    assert {path for path, _ in quoted} >= {"tests/test_srp_probe.py", "src/srp_probe/sim.py",
                                            "recipes/srp-probe.yaml"}
    for path, body in quoted:
        text = (root / path).read_text()
        if path.endswith(".yaml"):  # the recipe's devices, quoted without their comments
            text = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
        for part in body.split("\n\n\n"):  # blocks of a file, quoted in order
            assert part.strip("\n") in text, f"{path}: the guide's quote is not in the file"


@pytest.mark.parametrize("doc, tag", [(GUIDE, "reference"), (RECIPES, "schema")])
def test_generated_reference_matches_the_code(doc, tag):
    render = dict(reference.SECTIONS.values())[tag]
    assert reference.section(doc.read_text(), tag) == render(), (
        f"{doc.name} is stale: run python -m labflow.scaffold.reference"
    )


def test_every_hook_protocol_and_recipe_key_is_documented():
    guide, recipes = GUIDE.read_text(), RECIPES.read_text()
    specs = [n for n in dir(hookspecs) if hasattr(getattr(hookspecs, n), "labflow_spec")]
    assert len(specs) >= 14
    for name in specs:
        assert f"`{name}(" in guide, name
    for name in ("Motion", "SourceMeter", "EndEffector", "PosePredictor", "Planner", "Sink",
                 "Stage", "Segmenter", "Analyser", "Command"):
        assert f"**`{name}" in guide and hasattr(protocols, name), name
    for key in recipe.Recipe.model_fields:
        assert f"| `{key}` |" in recipes, key


def test_drift_is_caught(tmp_path):
    stale = tmp_path / "plugins.md"
    text = GUIDE.read_text().replace("labflow_make_safe(run: RunInfo, reason: str)",
                                     "labflow_make_safe(run: RunInfo)")
    stale.write_text(text)
    assert reference.section(stale.read_text(), "reference") != reference.render_plugin_reference()
    assert reference.update(stale, "reference", reference.render_plugin_reference())
    assert reference.section(stale.read_text(), "reference") == reference.section(
        GUIDE.read_text(), "reference")


def test_the_recipe_reference_example_is_a_valid_recipe():
    (example,) = re.findall(r"^```yaml\n(.*?)^```", RECIPES.read_text(), flags=re.M | re.S)
    loaded = recipe.check(recipe.parse(example, "docs/recipes.md"))
    assert loaded.recipe.name == "small-photoconductivity"
    assert [s.stage for s in loaded.recipe.pipeline][-1] == "measure"
