"""The real-bench recipe checks as shipped, and on a machine without the bench it stops with
one line naming the first device it cannot reach."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "recipes" / "photoconductivity-bench.yaml"


def labflow(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labflow", *args], capture_output=True,
                          text=True, timeout=120)


def test_the_bench_recipe_checks_and_marks_its_placeholders():
    assert labflow("check", str(BENCH)).returncode == 0
    assert BENCH.read_text().count("PLACEHOLDER") >= 5


def test_without_the_bench_the_run_stops_with_one_line(tmp_path):
    text = BENCH.read_text().replace("source: 0,", f'source: "{tmp_path / "no-camera.mp4"}",')
    recipe = tmp_path / "bench.yaml"
    recipe.write_text(text)
    out = labflow("run", str(recipe), "--out", str(tmp_path / "run"))
    assert out.returncode == 1
    assert "Traceback" not in out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("labflow: ") and "camera" in last, out.stderr
