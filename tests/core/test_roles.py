"""`labflow check` (and `labflow run`) refuse a device that cannot do what its role needs."""

from __future__ import annotations

from pathlib import Path

import pytest

from labflow import cli, recipe
from labflow.plugins import get_registry
from labflow.protocols import SourceMeter
from labflow.roles import device_class, lacking, role_problems

ROOT = Path(__file__).resolve().parents[2]
RECIPES = sorted((ROOT / "recipes").glob("*.yaml"))

# The demo lab with a Marlin where the demo probe expects its meter (line 12: the role).
MARLIN_AS_METER = """\
name: wrong-meter
seed: 0
clock: {simulated: true}
devices:
  stage:
    plugin: marlin
    params: {port: /dev/labflow-no-such-port}
effector:
  plugin: demo-probe
  devices:
    stage: stage
    meter: stage
pipeline:
  - stage: demo-targets
  - stage: measure
"""


def _stderr_lines(capsys: pytest.CaptureFixture[str]) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_a_marlin_as_the_demo_probes_meter_fails_check_with_one_line(tmp_path, capsys):
    path = tmp_path / "recipe.yaml"
    path.write_text(MARLIN_AS_METER)
    assert cli.main(["check", str(path)]) == 1
    assert _stderr_lines(capsys) == [
        f"labflow: {path}:12: effector.devices.meter: device 'stage' (marlin) is not a point "
        "meter (lacks read)"
    ]


def test_run_refuses_it_with_the_same_line_before_any_device_opens(tmp_path, capsys):
    path = tmp_path / "recipe.yaml"
    path.write_text(MARLIN_AS_METER)
    assert cli.main(["check", str(path)]) == 1
    expected = _stderr_lines(capsys)
    out = tmp_path / "run"
    # Opening the Marlin would fail on its missing port with another message.
    assert cli.main(["run", str(path), "--out", str(out)]) == 1
    assert _stderr_lines(capsys) == expected
    assert not out.exists()


def test_a_missing_role_is_named_with_what_it_needs(tmp_path):
    text = (ROOT / "recipes" / "probe-smoke.yaml").read_text()
    text = text.replace("devices: {motion: motion, meter: meter, light: light}",
                        "devices: {motion: motion, meter: meter}")
    line = text.splitlines().index("  devices: {motion: motion, meter: meter}") + 1
    loaded = recipe.parse(text, "probe.yaml")
    (problem,) = role_problems(loaded, get_registry())
    assert str(problem) == (f"probe.yaml:{line}: effector.devices: fourpoint needs a device "
                            "for role 'light' (a light)")


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.name)
def test_every_shipped_recipe_binds_devices_that_fit_their_roles(path):
    assert role_problems(recipe.load(path), get_registry()) == []


class _Meter:
    async def sweep(self, voltages):
        return voltages

    async def make_safe(self) -> None:
        return None


def _meter_factory(**params) -> _Meter:
    return _Meter()


def test_a_factory_function_is_judged_by_what_it_declares():
    assert device_class(_meter_factory) is _Meter
    assert lacking(device_class(_meter_factory), SourceMeter) == []

    def undeclared(**params):
        return _Meter()

    assert device_class(undeclared) is None  # nothing to judge: never a false refusal
    undeclared.provides = object  # type: ignore[attr-defined]
    assert lacking(device_class(undeclared), SourceMeter) == ["sweep", "make_safe"]
