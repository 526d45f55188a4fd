"""Plugin loading, the allow-list, name clashes, and that every hook is documented and used."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest

from labflow import hookimpl, hookspecs
from labflow.cli import main
from labflow.plugins import PluginError, Registry, make_manager

ROOT = Path(__file__).resolve().parents[2]


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    return subprocess.run(
        [sys.executable, "-m", "labflow", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


def test_third_party_plugin_is_listed_through_its_entry_point():
    out = run_cli("plugins")
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines()[2:]]
    assert ["labflow_thirdparty", "end_effector", "fake-effector"] in rows
    assert ["labflow_stages", "stage", "measure"] in rows


def test_allow_list_limits_what_loads(monkeypatch):
    monkeypatch.setenv("LABFLOW_PLUGINS", "labflow_demo, labflow_thirdparty")
    registry = Registry(make_manager())
    assert {e.plugin for e in registry.rows()} == {"labflow_demo", "labflow_thirdparty"}
    monkeypatch.setenv("LABFLOW_PLUGINS", "")
    assert Registry(make_manager()).rows() == []


def test_allow_list_applies_to_the_command(capsys, monkeypatch):
    monkeypatch.setenv("LABFLOW_PLUGINS", "labflow_thirdparty")
    assert main(["plugins"]) == 0
    lines = capsys.readouterr().out.splitlines()[2:]
    assert lines == ["labflow_thirdparty  end_effector  fake-effector"]


class _One:
    @hookimpl
    def labflow_register_planners(self):
        return {"greedy": object}


class _Two:
    @hookimpl
    def labflow_register_planners(self):
        return {"greedy": object}


def test_a_name_registered_twice_names_both_plugins(monkeypatch):
    monkeypatch.setenv("LABFLOW_PLUGINS", "")
    pm = make_manager()
    pm.register(_One(), name="first_plugin")
    pm.register(_Two(), name="second_plugin")
    with pytest.raises(PluginError) as info:
        Registry(pm)
    message = str(info.value)
    assert "planner 'greedy'" in message
    assert "first_plugin" in message and "second_plugin" in message


def test_unknown_name_suggests_the_closest(monkeypatch):
    from labflow.plugins import UnknownPluginError, get_registry

    with pytest.raises(UnknownPluginError, match="did you mean 'measure'"):
        get_registry().get("stage", "measur")


def hook_names() -> list[str]:
    return [
        name
        for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
        if name.startswith("labflow_")
    ]


def test_every_hook_documents_when_it_fires_and_each_argument_and_is_in_the_guide():
    # (This once asked for one-line docs; issue 23 asks for pytest-style docs instead: a
    # summary paragraph, then every argument.)
    guide = (ROOT / "docs" / "plugins.md").read_text()
    documented = set(re.findall(r"`(labflow_[a-z_]+)\(", guide))
    for name in hook_names():
        spec = getattr(hookspecs, name)
        doc = inspect.getdoc(spec)
        assert doc and doc.split("\n\n")[0].rstrip().endswith("."), f"{name} needs a summary"
        for arg in inspect.signature(spec).parameters:
            assert f":param {arg}:" in doc, f"{name} does not document '{arg}'"
        assert name in documented, f"{name} is missing from docs/plugins.md"
    assert documented <= set(hook_names()), "docs/plugins.md names hooks that do not exist"


def test_help_works_for_every_subcommand(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    commands = re.findall(r"^    (\w[\w-]*)\s", capsys.readouterr().out, re.M)
    assert {"plugins", "check", "run", "export", "schema", "bench"} <= set(commands)
    for command in commands:
        with pytest.raises(SystemExit) as info:
            main([command, "--help"])
        assert info.value.code == 0, command
