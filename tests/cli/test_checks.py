"""`labflow check` resolves what only the installed plugins know: plugin names inside stage
params, and ``${device.key}`` against the addresses a device plugin declares."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import pytest
from pydantic import BaseModel, ConfigDict

from labflow import checks, hookimpl
from labflow import recipe as recipes
from labflow.checks import PluginRef
from labflow.cli import main
from labflow.plugins import Registry, make_manager
from labflow.recipe import RecipeError

ROOT = Path(__file__).resolve().parents[2]
PHOTO = (ROOT / "recipes" / "photoconductivity.yaml").read_text()


def write(tmp_path: Path, text: str, name: str = "r.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def edited(old: str, new: str) -> str:
    assert PHOTO.count(old) == 1, old
    return PHOTO.replace(old, new)


def check_error(tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> str:
    path = write(tmp_path, text)
    assert main(["check", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"labflow: {path}:"), err
    return err


def test_the_shipped_recipes_pass(capsys):
    for path in sorted((ROOT / "recipes").glob("*.yaml")):
        assert main(["check", str(path)]) == 0, capsys.readouterr().err


def test_an_unknown_predictor_is_named_with_its_line_and_a_suggestion(tmp_path, capsys):
    text = edited("{k: 3,", "{predictor: sdcnnn, k: 3,")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'sdcnnn')}:" in err
    assert "pipeline[4].params.predictor" in err  # after capture, calibrate, rectify, segment
    assert "unknown pose predictor 'sdcnnn' (did you mean 'sdcnn'?)" in err


def test_an_unknown_segmenter_of_the_segment_stage_is_caught(tmp_path, capsys):
    text = edited("{stage: segment}", "{stage: segment, params: {segmenter: clasical}}")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'segmenter: clasical')}:" in err
    assert "unknown segmenter 'clasical' (did you mean 'classical'?)" in err


def test_a_bad_segmenter_parameter_of_the_register_stage_is_caught(tmp_path, capsys):
    # register segments the bed camera's look with its own segmenter: checked like segment's.
    text = edited("bed_camera}, params: {calibration: auto}}",
                  "bed_camera}, params: {calibration: auto, segmenter_params: {nope: 1}}}")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'nope: 1')}:" in err
    assert "segmenter 'classical': nope" in err


def test_an_unknown_film_source_of_the_hand_poses_stage_is_caught(tmp_path, capsys):
    # hand-poses reads sim-truth, which is no segmenter; its old key 'segmenter' still works.
    text = (ROOT / "recipes" / "probe-smoke.yaml").read_text()
    assert "films: sim-truth" in text
    text = text.replace("films: sim-truth", "segmenter: sim-trut")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'segmenter: sim-trut')}:" in err
    assert "'sim-truth'" in err


def test_a_misspelt_option_of_the_default_predictor_is_named_with_a_suggestion(tmp_path, capsys):
    text = edited("options: {yaw_min_deg", "options: {probe_mmm: 1.2, yaw_min_deg")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'probe_mmm')}:" in err
    assert "pipeline[4].params.options.probe_mmm" in err
    assert "pose_predictor 'sdcnn' has no parameter 'probe_mmm' (did you mean 'probe_mm'?)" in err


def test_an_out_of_range_predictor_option_is_caught(tmp_path, capsys):
    text = edited("options: {yaw_min_deg", "options: {probe_mm: -1, yaw_min_deg")
    err = check_error(tmp_path, text, capsys)
    assert "pipeline[4].params.options.probe_mm: pose_predictor 'sdcnn': " in err
    assert "greater than 0" in err


@pytest.mark.parametrize(("options", "field", "says"), [
    ("{bogus: 1}", "options.bogus", "contact_policy 'disagreement' has no parameter 'bogus'"),
    ("{sigmas: -2}", "options.sigmas", "contact_policy 'disagreement': "),
])
def test_a_bad_contact_policy_option_is_caught_before_the_run(tmp_path, capsys, options, field,
                                                              says):
    text = edited("{stage: measure}", "{stage: measure, params: {adaptive: "
                  f"{{policy: disagreement, options: {options}}}}}}}")
    err = check_error(tmp_path, text, capsys)
    assert f"params.adaptive.{field}: " in err and says in err


def test_a_bad_option_of_the_adaptive_predictor_is_caught(tmp_path, capsys):
    text = edited("{stage: measure}", "{stage: measure, params: {adaptive: {policy: coverage, "
                  "predictor_options: {probe_mm: 0}}}}")
    err = check_error(tmp_path, text, capsys)
    assert "params.adaptive.predictor_options.probe_mm: pose_predictor 'sdcnn': " in err


def test_an_unknown_address_is_named_with_its_line_and_a_suggestion(tmp_path, capsys):
    text = edited("${lab.camera}", "${lab.camra}")
    err = check_error(tmp_path, text, capsys)
    assert f":{line_of(text, 'camra')}:" in err and "devices.camera.params.address" in err
    assert ("device 'lab' (sim-lab) has no address 'camra' (did you mean 'camera'? it has "
            "marlin, keithley, leds, profilometer, camera, bed_camera, truth)") in err


def test_an_address_nothing_is_close_to_lists_the_known_ones(tmp_path, capsys):
    text = edited("${lab.leds}", "${lab.xyz}")
    err = check_error(tmp_path, text, capsys)
    assert "has no address 'xyz' (it has marlin, keithley, leds, profilometer" in err


def test_the_declared_addresses_are_the_ones_an_open_lab_publishes(labflow_sim_lab):
    factory = recipes.get_registry().get("device", "sim-lab")
    assert set(checks.address_keys(factory) or ()) == set(labflow_sim_lab.addresses)


def test_run_refuses_before_anything_opens(tmp_path, capsys):
    text = edited("${lab.marlin}", "${lab.marlim}")
    out = tmp_path / "run"
    assert main(["run", str(write(tmp_path, text)), "--out", str(out)]) == 1
    assert "did you mean 'marlin'?" in capsys.readouterr().err
    assert not out.exists()


# --- a third-party stage declares its own plugin references ---------------------------------


class Step(BaseModel):
    model_config = ConfigDict(extra="forbid")
    planner: Annotated[str, PluginRef("planner")]


class RouteParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    steps: list[Step] = []
    fallback: Annotated[str | None, PluginRef("planner")] = None


class RouteStage:
    Params = RouteParams

    def __init__(self, **params: Any) -> None:
        self.params = params


class ThirdParty:
    @hookimpl
    def labflow_register_stages(self) -> dict:
        return {"route": RouteStage}


ROUTE = """
name: route
pipeline:
  - stage: route
    params:
      fallback: nearest
      steps:
        - {planner: tsp}
        - {planner: genetc}
"""


def test_a_third_party_stage_marks_its_own_fields():
    registry = Registry(make_manager(extra=[ThirdParty()]))
    # recipe.check runs labflow.checks too, so every caller refuses what `check` refuses.
    with pytest.raises(RecipeError) as info:
        recipes.check(recipes.parse(ROUTE, "route.yaml"), registry)
    assert str(info.value) == (
        f"route.yaml:{line_of(ROUTE, 'genetc')}: pipeline[0].params.steps[1].planner: "
        "unknown planner 'genetc' (did you mean 'genetic'?)"
    )
    fixed = recipes.parse(ROUTE.replace("genetc", "genetic"))
    assert recipes.check(fixed, registry) is fixed


def test_a_marker_must_name_a_plugin_kind():
    with pytest.raises(ValueError, match="unknown plugin kind 'planer'"):
        PluginRef("planer")


def test_a_missing_address_at_run_time_lists_the_ones_the_device_has():
    from labflow.errors import StageError
    from labflow.recipe import resolve_addresses

    class Sim:
        addresses = {"probe": "/tmp/pty-probe", "truth": "/tmp/truth"}

    with pytest.raises(StageError, match=r"^'\$\{srp_sim\.srp\}': device 'srp_sim' has no "
                       r"address 'srp' \(it has probe, truth\)$"):
        resolve_addresses({"port": "${srp_sim.srp}"}, {"srp_sim": Sim()})
    with pytest.raises(StageError, match=r"has no address 'prob' \(did you mean 'probe'\? it "):
        resolve_addresses({"port": "${srp_sim.prob}"}, {"srp_sim": Sim()})
    with pytest.raises(StageError, match=r"has no address 'srp' \(it publishes none"):
        resolve_addresses({"port": "${srp_sim.srp}"}, {"srp_sim": object()})
