"""`labflow schema`: the recipe's JSON Schema, with each installed plugin's params.

The schema is followed the way an editor does: from the place that names a plugin, through the
``if``/``then`` branch for that name, to the plugin's params schema. When the ``jsonschema``
package is installed, it also validates whole recipes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from labflow import yamlsafe
from labflow.schema import json_schema

ROOT = Path(__file__).resolve().parents[2]
RECIPES = sorted((ROOT / "recipes").glob("*.yaml"))
SPECS = {"devices": ("DeviceSpec", "plugin"), "effector": ("EffectorSpec", "plugin"),
         "pipeline": ("StageSpec", "stage")}


@pytest.fixture(scope="module")
def schema() -> dict[str, Any]:
    done = subprocess.run([sys.executable, "-m", "labflow", "schema"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    return json.loads(done.stdout)


def recipe_data(name: str) -> dict[str, Any]:
    data, _lines = yamlsafe.load((ROOT / "recipes" / name).read_bytes())
    return data


def params_schema(schema: dict[str, Any], spec: str, key: str, name: str) -> dict[str, Any]:
    """The params schema an editor applies where ``key: name`` is written in a ``spec``."""
    defs = schema["$defs"]
    assert name in defs[spec]["properties"][key]["enum"]
    [branch] = [b for b in defs[spec]["allOf"]
                if b["if"]["properties"][key] == {"const": name}]
    ref = branch["then"]["properties"]["params"]["$ref"]
    assert ref.startswith("#/$defs/")
    return defs[ref.removeprefix("#/$defs/")]


def unknown_params(schema: dict[str, Any], data: dict[str, Any]) -> list[str]:
    """Params keys that the schema refuses, over every device, the effector and every stage."""
    places = [("devices", spec) for spec in data.get("devices", {}).values()]
    places += [("effector", data["effector"])] if data.get("effector") else []
    places += [("pipeline", stage) for stage in data["pipeline"]]
    out = []
    for where, spec in places:
        model, key = SPECS[where]
        params = params_schema(schema, model, key, spec[key])
        assert params["additionalProperties"] is False, spec[key]
        out += [f"{spec[key]}.{k}" for k in spec.get("params", {}) if k not in params["properties"]]
    return out


@pytest.mark.parametrize("path", RECIPES, ids=[p.stem for p in RECIPES])
def test_every_shipped_recipe_fits_its_plugins_schemas(schema, path):
    assert unknown_params(schema, recipe_data(path.name)) == []


def test_a_misspelt_fourpoint_param_is_refused(schema):
    data = recipe_data("photoconductivity.yaml")
    data["effector"]["params"]["v_stpo"] = data["effector"]["params"].pop("v_stop")
    assert unknown_params(schema, data) == ["fourpoint.v_stpo"]


def test_an_editor_completes_fourpoint_params(schema):
    fourpoint = params_schema(schema, "EffectorSpec", "plugin", "fourpoint")
    assert {"v_start", "v_stop", "points"} <= set(fourpoint["properties"])
    assert fourpoint["properties"]["points"]["minimum"] == 3
    assert fourpoint["properties"]["v_stop"]["description"]


def test_nested_models_of_a_plugin_resolve(schema):
    hand = params_schema(schema, "StageSpec", "stage", "hand-poses")
    ref = hand["properties"]["poses"]["items"]["$ref"].removeprefix("#/$defs/")
    assert "film" in schema["$defs"][ref]["properties"]


def test_without_plugins_the_schema_is_the_recipe_model_alone():
    """What docs/recipes.md's tables are generated from: installed plugins do not change it."""
    defs = json_schema()["$defs"]
    assert not any("." in name for name in defs)
    assert "allOf" not in defs["EffectorSpec"]


def test_jsonschema_validates_a_recipe_and_refuses_a_misspelt_param(schema):
    jsonschema = pytest.importorskip("jsonschema")
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    validator = cls(schema)
    data = recipe_data("photoconductivity.yaml")
    assert list(validator.iter_errors(data)) == []
    data["effector"]["params"]["v_stpo"] = data["effector"]["params"].pop("v_stop")
    assert not validator.is_valid(data)


def test_a_param_that_names_a_plugin_lists_the_registered_names(schema):
    predict = params_schema(schema, "StageSpec", "stage", "predict_poses")
    assert {"sdcnn", "random-search"} <= set(predict["properties"]["predictor"]["enum"])
    plan = params_schema(schema, "StageSpec", "stage", "plan")
    assert "noisy-dijkstra" in plan["properties"]["planner"]["enum"]
