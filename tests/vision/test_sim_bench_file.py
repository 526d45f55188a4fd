"""The shipped ``simulated-bench`` calibration is what its documented commands make today."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from labflow.cli import main
from labflow_vision.pipeline import SIM_BENCH_FILE

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "calibration.md").read_text()


def documented_commands() -> list[list[str]]:
    """The commands under 'It was made exactly as a user would make one:'."""
    block = DOC.split("It was made exactly as a user would make one:", 1)[1].split("\n\n")[1]
    return [shlex.split(c)[1:] for c in block.replace("\\\n", " ").splitlines() if c.strip()]


def documented_table() -> list[str]:
    block = re.search(r"```\n(   calibration +value\n.*?)   ```", DOC, re.S)[1]
    return [line.strip() for line in block.splitlines()]


def close(a, b, path: str = "") -> None:
    """Equal, floats to 1e-9 relative (OpenCV's threads may change the last bits)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


def test_the_documented_commands_reproduce_the_shipped_file_and_table(tmp_path, capsys):
    fixtures, out = tmp_path / "fixtures", tmp_path / "sim_bench.json"
    commands = documented_commands()
    assert [c[:2] for c in commands] == [["sim", "fixtures"], ["calibrate", "--boards"]]
    assert commands[1][-1] == "plugins/labflow_vision/sim_bench.json"
    for argv in commands:  # the same commands, on a temporary folder
        argv = [str(out) if a == "plugins/labflow_vision/sim_bench.json"
                else a.replace("fixtures/", f"{fixtures}/") for a in argv]
        assert main(argv) == 0
    made, shipped = json.loads(out.read_text()), json.loads(SIM_BENCH_FILE.read_text())
    made.pop("created"), shipped.pop("created")
    close(made, shipped)
    printed = [line.strip() for line in capsys.readouterr().out.splitlines()]
    table = documented_table()
    start = printed.index(table[0])
    assert printed[start:start + len(table)] == table
