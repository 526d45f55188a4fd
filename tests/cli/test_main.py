"""The ``labflow`` command itself: closed pipes, bare ``bench``, and errors that say what to do."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from labflow import cli
from labflow.cli import main

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "recipes" / "demo.yaml"


def labflow_into_closed_pipe(*args: str) -> tuple[int, str]:
    """Run ``labflow ARGS`` into a pipe whose reader has gone (as ``| head`` does once done)."""
    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run([sys.executable, "-m", "labflow", *args], stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    return done.returncode, done.stderr


def labflow_into_head(*args: str) -> tuple[int, str]:
    """``labflow ARGS | head -c 1``: the reader takes one byte, then closes the pipe."""
    proc = subprocess.Popen([sys.executable, "-m", "labflow", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    assert proc.stdout.read(1)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    return proc.wait(timeout=120), err


@pytest.mark.parametrize("args", [("schema",), ("plugins",), ("plugins", "--json"), ("--help",),
                                  ("bench",), ("run", "--help")])
def test_a_closed_pipe_ends_the_command_quietly(args):
    assert labflow_into_closed_pipe(*args) == (0, "")


def test_schema_into_head_ends_quietly():
    """The schema is larger than a pipe's buffer, so this pipe closes mid-write."""
    assert labflow_into_head("schema") == (0, "")


def test_bare_bench_lists_the_benchmarks(capsys):
    assert main(["bench"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["benchmark", "what", "it", "measures"]
    from labflow.plugins import get_registry

    registry = get_registry()
    for name in registry.names("benchmark"):
        row = next(line for line in lines if line.startswith(f"{name} "))
        assert registry.get("benchmark", name).help in row


def test_a_run_folder_that_cannot_be_made_says_which_and_why(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    assert main(["run", str(DEMO), "--out", str(blocker / "run")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"labflow: cannot create run directory '{blocker / 'run'}': "
                   f"'{blocker}' is a file, not a folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_a_run_folder_without_permission_says_so(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert main(["run", str(DEMO), "--out", str(locked / "run")]) == 1
    assert f"no permission to write in '{locked}'" in capsys.readouterr().err


def test_the_recipes_output_dir_is_checked_too(tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    recipe = tmp_path / "demo.yaml"
    recipe.write_text(DEMO.read_text().replace("dir: runs", f"dir: {blocker}/runs"))
    assert main(["run", str(recipe)]) == 1
    assert f"'{blocker}' is a file, not a folder" in capsys.readouterr().err


def test_an_unexpected_error_says_what_failed_never_its_class(monkeypatch, capsys):
    def broken(args):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(cli, "_cmd_plugins", broken)
    monkeypatch.delenv("LABFLOW_DEBUG", raising=False)
    assert main(["plugins"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("labflow: 'labflow plugins' failed: float division by zero "
                   "(LABFLOW_DEBUG=1 shows the traceback)")


def test_an_unexpected_os_error_names_the_file(monkeypatch, capsys):
    def broken(args):
        open("/nonexistent-labflow/x")  # noqa: SIM115

    monkeypatch.setattr(cli, "_cmd_plugins", broken)
    monkeypatch.delenv("LABFLOW_DEBUG", raising=False)
    assert main(["plugins"]) == 1
    err = capsys.readouterr().err.strip()
    assert "Error" not in err
    assert "No such file or directory: '/nonexistent-labflow/x'" in err


def test_an_error_from_a_task_group_says_what_the_task_said(monkeypatch, capsys):
    def broken(args):
        raise ExceptionGroup("unhandled errors in a TaskGroup", [RuntimeError("meter gone")])

    monkeypatch.setattr(cli, "_cmd_plugins", broken)
    monkeypatch.delenv("LABFLOW_DEBUG", raising=False)
    assert main(["plugins"]) == 1
    assert "'labflow plugins' failed: meter gone (" in capsys.readouterr().err


def test_labflow_debug_shows_the_traceback(monkeypatch):
    def broken(args):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(cli, "_cmd_plugins", broken)
    monkeypatch.setenv("LABFLOW_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        main(["plugins"])
