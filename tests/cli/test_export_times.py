"""`labflow export`: each row says when it was committed, on which clock, in which session."""

from __future__ import annotations

import csv
import sqlite3
import time
from datetime import UTC, datetime
from pathlib import Path

from labflow.cli import main

ROOT = Path(__file__).resolve().parents[2]
DEMO = (ROOT / "recipes" / "demo.yaml").read_text()
OLD_COLUMNS = ["batch", "film", "pose", "x_mm", "y_mm", "yaw_deg", "valid", "status", "reason",
               "composition", "reading", "spread"]


def small_demo(tmp_path: Path, simulated: bool = True) -> Path:
    text = DEMO.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 1, cols: 3,")
    text = text.replace("{latency_s: 0.2, noise: 0.01}", "{latency_s: 0.01, noise: 0.01}")
    text = text.replace("params: {samples: 5}", "params: {samples: 1}")
    if not simulated:  # and quick on the wall clock: instant moves and readings
        text = text.replace("  simulated: true\n  time_scale: 25\n", "  simulated: false\n")
        text = text.replace("latency_s: 0.01", "latency_s: 0")
        text = text.replace("    plugin: demo-stage\n", "    plugin: demo-stage\n    params: "
                            "{speed_mm_s: 1e6, accel_mm_s2: 1e9, yaw_speed_deg_s: 1e6, "
                            "yaw_accel_deg_s2: 1e9}\n")
        assert "simulated: false" in text and "yaw_speed_deg_s" in text
    assert text.count("cols: 3") == 1 and "samples: 1" in text
    path = tmp_path / "demo.yaml"
    path.write_text(text)
    return path


def run_and_export(tmp_path: Path, simulated: bool = True) -> tuple[list[dict], Path]:
    run_dir = tmp_path / "run"
    scale = ["--time-scale", "inf"] if simulated else []
    assert main(["run", str(small_demo(tmp_path, simulated)), "--out", str(run_dir), *scale]) == 0
    out = tmp_path / "out.csv"
    assert main(["export", str(run_dir), "--out", str(out)]) == 0
    with out.open() as fh:
        return list(csv.DictReader(fh)), run_dir


def test_rows_carry_commit_time_simulated_time_and_session(tmp_path):
    before = time.time()
    rows, run_dir = run_and_export(tmp_path)
    after = time.time()
    assert list(rows[0]) == [*OLD_COLUMNS, "committed_utc", "t_sim_s", "session"]
    assert len(rows) == 18
    db = sqlite3.connect(run_dir / "store.sqlite")
    stored = db.execute("SELECT t_sim, t_wall FROM measurements ORDER BY id").fetchall()
    for row, (t_sim, t_wall) in zip(rows, stored, strict=True):
        stamp = row["committed_utc"]
        assert stamp.endswith("Z")
        when = datetime.fromisoformat(stamp)
        assert when.tzinfo is not None and when.utcoffset().total_seconds() == 0
        assert before - 1 <= when.timestamp() <= after + 1
        assert abs(when.timestamp() - t_wall) < 0.001
        assert float(row["t_sim_s"]) == t_sim
        assert row["session"] == "1"
    sims = [float(r["t_sim_s"]) for r in rows]
    assert sims == sorted(sims) and sims[-1] > 10  # modelled time: 0.01 s reads, moves, ...
    stamps = [datetime.fromisoformat(r["committed_utc"]) for r in rows]
    assert stamps == sorted(stamps) and stamps[0].tzinfo == UTC


def test_a_real_clock_run_has_no_simulated_time(tmp_path):
    rows, _ = run_and_export(tmp_path, simulated=False)
    assert rows and all(r["t_sim_s"] == "" for r in rows)
    assert all(r["committed_utc"] and r["session"] == "1" for r in rows)
