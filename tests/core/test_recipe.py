"""Recipes: each bad recipe gets one line naming the file, the line and the field."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from labflow import recipe
from labflow.cli import main
from labflow.recipe import RecipeError

ROOT = Path(__file__).resolve().parents[2]
DEMO = (ROOT / "recipes" / "demo.yaml").read_text()


def write(tmp_path: Path, text: str | bytes, name: str = "r.yaml") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


def error_for(tmp_path: Path, text: str | bytes) -> RecipeError:
    path = write(tmp_path, text)
    with pytest.raises(RecipeError) as info:
        recipe.load_checked(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    return info.value


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_the_demo_recipe_is_valid(tmp_path):
    loaded = recipe.load_checked(write(tmp_path, DEMO))
    assert loaded.recipe.name == "demo"
    assert len(loaded.recipe.layout.positions()) == 40
    comps = [f.metadata["composition"] for f in loaded.recipe.layout.positions()]
    assert comps[0] == 0.0 and comps[-1] == 1.0


def test_unknown_top_level_key_names_line_and_suggests(tmp_path):
    text = DEMO.replace("pipeline:", "pipline:")
    err = error_for(tmp_path, text)
    assert "unknown key 'pipline'" in err.message and "did you mean 'pipeline'" in err.message
    assert err.line == line_of(text, "pipline:")


def test_wrong_type_names_the_field(tmp_path):
    text = DEMO.replace("seed: 1", "seed: lots")
    err = error_for(tmp_path, text)
    assert err.field == "seed" and err.line == line_of(text, "seed: lots")


def test_unknown_stage_plugin_suggests_the_closest(tmp_path):
    text = DEMO.replace("- stage: measure", "- stage: mesure")
    err = error_for(tmp_path, text)
    assert err.field == "pipeline[1].stage"
    assert "unknown stage 'mesure'" in err.message and "'measure'" in err.message
    assert err.line == line_of(text, "mesure")


def test_unknown_device_plugin(tmp_path):
    text = DEMO.replace("plugin: demo-meter", "plugin: demo-metre")
    err = error_for(tmp_path, text)
    assert err.field == "devices.meter.plugin" and "demo-meter" in err.message


def test_dangling_device_reference(tmp_path):
    text = DEMO.replace(
        "devices: {meter: meter, stage: stage}", "devices: {meter: metre, stage: stage}"
    )
    err = error_for(tmp_path, text)
    assert err.field == "effector.devices.meter"
    assert "'metre' is not declared" in err.message and "did you mean 'meter'" in err.message
    assert err.line == line_of(text, "metre")


def test_plugin_params_are_validated_with_their_model(tmp_path):
    text = DEMO.replace("params: {k: 6, radius_mm: 3}", "params: {k: 0, radius_mm: 3}")
    err = error_for(tmp_path, text)
    assert err.field == "pipeline[0].params.k" and err.line == line_of(text, "k: 0")
    text = DEMO.replace("params: {k: 6, radius_mm: 3}", "params: {kk: 6, radius_mm: 3}")
    err = error_for(tmp_path, text)
    assert "unknown key 'kk'" in err.message and "did you mean 'k'" in err.message


def test_missing_required_field(tmp_path):
    text = "name: x\nseed: 1\n"
    err = error_for(tmp_path, text)
    assert err.field == "pipeline" and "missing" in err.message


def test_layout_list_must_fit_the_grid(tmp_path):
    text = DEMO.replace("composition: {linspace: [0, 1]}", "composition: [0.1, 0.2]")
    err = error_for(tmp_path, text)
    assert "2 values for 40 positions" in err.message and err.field.startswith("layout")


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        (b"\x00\x01\x02binary\xff", "binary"),
        (b"name: \xff\xfe bad utf8", "UTF-8"),
        ("- a\n- b\n", "top level must be a mapping"),
        ("name: x\n\tpipeline: []\n", "\\t"),
        ("name: [unclosed\n", "expected"),
        ("name: x\nname: y\npipeline: [{stage: measure}]\n", "duplicate key 'name'"),
    ],
)
def test_hostile_files_get_one_line(tmp_path, content, expected):
    err = error_for(tmp_path, content)
    assert expected in str(err)


def test_alias_bomb_is_stopped_quickly(tmp_path):
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 12):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    lines.append("name: bomb\npipeline: [{stage: measure}]")
    start = time.monotonic()
    err = error_for(tmp_path, "\n".join(lines))
    assert "alias bomb" in err.message
    assert time.monotonic() - start < 5


def test_python_tags_are_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    text = f"name: !!python/object/apply:os.system ['touch {marker}']\npipeline: []\n"
    err = error_for(tmp_path, text)
    assert "not allowed" in err.message and err.line == 1
    assert not marker.exists()


def test_multi_megabyte_string_is_refused_by_size(tmp_path):
    err = error_for(tmp_path, "name: " + "x" * (3 << 20) + "\npipeline: []\n")
    assert "too large" in err.message


def test_a_long_but_legal_string_still_checks(tmp_path):
    text = DEMO.replace(
        "description: Toy instrument at fixed poses on a 5 x 8 grid",
        "description: " + "y" * 500_000,
    )
    assert recipe.load_checked(write(tmp_path, text)).recipe.description.startswith("yyy")


def test_missing_file_is_one_line(tmp_path):
    with pytest.raises(RecipeError, match="cannot read recipe"):
        recipe.load_checked(tmp_path / "nope.yaml")


def test_check_command_exit_codes(tmp_path, capsys):
    assert main(["check", str(write(tmp_path, DEMO, "ok.yaml"))]) == 0
    bad = write(tmp_path, DEMO.replace("- stage: measure", "- stage: mesure"), "bad.yaml")
    assert main(["check", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.yaml:" in err and "mesure" in err


def test_schema_command_prints_json_schema(capsys):
    import json

    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert "pipeline" in schema["properties"] and "devices" in schema["properties"]


def test_rows_past_z_get_two_letters_and_a_big_grid_has_no_duplicate(tmp_path):
    text = DEMO.replace("rows: 5, cols: 8", "rows: 40, cols: 50")
    assert text != DEMO
    ids = [f.id for f in recipe.load_checked(write(tmp_path, text)).recipe.layout.positions()]
    assert len(ids) == len(set(ids)) == 2000
    assert ids[25 * 50] == "Z1" and ids[26 * 50] == "AA1" and ids[-1] == "AN50"


@pytest.mark.parametrize(
    ("films", "film_id", "first"),
    [
        ("  films:\n    - {id: A1}\n", "A1", "the grid (row 0, column 0)"),
        ("  films:\n    - {id: X9}\n    - {id: Q}\n    - {id: X9}\n", "X9",
         "layout.films[0] on line"),
    ],
)
def test_a_duplicate_film_id_is_refused_with_its_line(tmp_path, films, film_id, first):
    text = DEMO.replace("layout:\n", "layout:\n" + films)
    err = error_for(tmp_path, text)
    assert f"film id '{film_id}' is already used by {first}" in err.message
    last = max(i for i, line in enumerate(text.splitlines(), 1) if f"{{id: {film_id}}}" in line)
    assert err.line == last and err.field == f"layout.films[{text.count('{id:') - 1}].id"


@pytest.mark.parametrize(
    ("row", "letters"), [(0, "A"), (25, "Z"), (26, "AA"), (27, "AB"), (51, "AZ"), (52, "BA"),
                         (701, "ZZ"), (702, "AAA")],
)
def test_row_letters_run_as_spreadsheet_columns(row, letters):
    from labflow.filmids import film_id, row_letters

    assert row_letters(row) == letters and film_id(row, 4) == f"{letters}5"
