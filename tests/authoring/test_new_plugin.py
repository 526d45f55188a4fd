"""``labflow new-plugin``: every kind generates a package that installs, loads, runs and passes
its own tests, in a throw-away venv; bad names are refused with one line."""

from __future__ import annotations

import json

import pytest

from labflow import cli, scaffold

KINDS = sorted(scaffold.KINDS)


@pytest.mark.parametrize("kind", KINDS)
def test_generated_plugin_installs_lists_runs_and_passes(authoring_plugins, kind):
    built = authoring_plugins
    package = "gen_" + kind.replace("-", "_")  # as the authoring_plugins fixture names it
    for registry_kind in scaffold.KINDS[kind].registry_kinds:
        assert (package, registry_kind, package.replace("_", "-")) in built.listed
    mine = built.results(package)
    assert "test_recipe_runs" in mine, built.output  # its recipe, through the real engine
    assert len(mine) >= 2
    assert not any(mine.values()), built.output
    assert (built.dest / package / "recipes" / f"{package.replace('_', '-')}.yaml").is_file()


def test_the_generated_effector_recipe_runs_from_the_command_line(authoring_plugins,
                                                                 authoring_venv, tmp_path):
    recipe = authoring_plugins.dest / "gen_effector" / "recipes" / "gen-effector.yaml"
    out = tmp_path / "run"
    done = authoring_venv.run(authoring_venv.python, "-m", "labflow", "run", recipe,
                              "--out", out, "--time-scale", "inf")
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    # 4 planned: 3 measured, all valid, and 1 skipped (measurements count touched contacts)
    assert (summary["planned"], summary["measurements"], summary["valid"],
            summary["skipped"]) == (4, 3, 3, 1)


def _refusal(capsys, *args: str) -> str:
    assert cli.main(["new-plugin", *args]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_bad_names_are_refused_with_one_line(tmp_path, capsys):
    d = str(tmp_path)
    assert "not a valid package name" in _refusal(capsys, "My-Probe", "--kind", "effector",
                                                  "--dir", d)
    assert "not a valid package name" in _refusal(capsys, "class", "--kind", "sink", "--dir", d)
    assert "importable module" in _refusal(capsys, "numpy", "--kind", "planner", "--dir", d)
    assert "already installed" in _refusal(capsys, "labflow_sim", "--kind", "device", "--dir", d)
    err = _refusal(capsys, "fourpoint", "--kind", "effector", "--dir", d)
    assert "end effector 'fourpoint' is already registered by 'labflow_fourpoint'" in err
    assert "unknown plugin kind 'probe'" in _refusal(capsys, "ok_name", "--kind", "probe",
                                                     "--dir", d)
    (tmp_path / "taken").mkdir()
    assert "already exists" in _refusal(capsys, "taken", "--kind", "stage", "--dir", d)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # nothing half-written


def test_every_template_placeholder_is_filled(tmp_path):
    for kind in KINDS:
        root = scaffold.generate("fill_" + kind.replace("-", "_"), kind, tmp_path)
        for path in root.rglob("*"):
            if path.is_file():
                assert "{{" not in path.read_text(), path
                assert "PACKAGE" not in str(path) and "NAME" not in str(path), path


def test_generated_code_and_the_walkthrough_are_ruff_clean(authoring_plugins):
    # Each generated pyproject carries labflow's ruff rules, so this checks them as an author
    # would, with the plugin's own configuration.
    import subprocess
    import sys

    roots = [p for p in authoring_plugins.dest.iterdir() if (p / "pyproject.toml").exists()]
    assert len(roots) == len(KINDS) + 1
    done = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", *map(str, roots)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:]


def test_the_serial_device_covers_garbled_replies_timeouts_and_the_film(authoring_plugins):
    mine = authoring_plugins.results("gen_serial_device")
    assert {"test_the_exact_lines_of_a_reading", "test_a_garbled_reply_is_asked_again",
            "test_no_reply_is_tried_again_then_fails_in_one_line",
            "test_recipe_runs"} <= set(mine), authoring_plugins.output
    assert not any(mine.values()), authoring_plugins.output
    assert (authoring_plugins.dest / "gen_serial_device" / "src" / "gen_serial_device"
            / "sim.py").is_file()  # a src/ layout: the project folder cannot shadow it


def test_the_serial_device_recipe_estimates_and_checks_its_roles(authoring_plugins,
                                                                  authoring_venv, tmp_path):
    recipe = authoring_plugins.dest / "gen_serial_device" / "recipes" / "gen-serial-device.yaml"
    dry = authoring_venv.run(authoring_venv.python, "-m", "labflow", "run", recipe, "--dry-run")
    assert dry.returncode == 0, dry.stderr[-2000:]
    assert "estimated duration" in dry.stdout and "unknown" not in dry.stdout, dry.stdout
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(recipe.read_text().replace("devices: {motion: motion, probe: probe}",
                                                "devices: {motion: motion, probe: motion}"))
    done = authoring_venv.run(authoring_venv.python, "-m", "labflow", "check", wrong)
    assert done.returncode == 1
    assert ("effector.devices.probe: device 'motion' (marlin) is not a resistance probe "
            "(lacks read)") in done.stderr, done.stderr
