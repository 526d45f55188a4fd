"""Crash soaks on the simulated lab: ``labflow run`` killed at random moments, then resumed.

The stack is the real one (the engine, the Marlin, Keithley and LED drivers on their wires,
the ``fourpoint`` effector) on hand-placed poses from ``throughput.contact_poses``, so a soak
needs no vision models. Used by ``tests/soak`` (a short soak) and by
``labflow bench campaign --soak-kills N`` (a long one).
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

Row = tuple[int, str, float | None]  # (row id, status, wall time of the commit)


def write_recipe(path: Path, films: int, truth_dir: Path, seed: int = 0,
                 time_scale: float = 1000.0) -> set[tuple[str, int]]:
    """A soak recipe on the first ``films`` films; returns the (film, index) of every pose."""
    from labflow_fourpoint.bench.simrecipe import (
        SWEEP,
        offsets_from_centroids,
        write_hand_poses_recipe,
    )
    from labflow_fourpoint.bench.throughput import contact_poses

    targets = contact_poses(seed, films=films)
    expected, counts = set(), {}
    for film, _ in targets:
        counts[film] = counts.get(film, -1) + 1
        expected.add((film, counts[film]))
    write_hand_poses_recipe(path, "soak", offsets_from_centroids(targets, seed), seed=seed,
                            time_scale=time_scale, home_on_open=True, truth_dir=truth_dir,
                            effector_params=SWEEP)
    return expected


def labflow(*args: str, **kw: Any) -> subprocess.Popen:
    """``labflow ARGS`` in a child process, as a user starts it."""
    return subprocess.Popen([sys.executable, "-m", "labflow", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ), **kw)


def committed(run_dir: Path) -> dict[tuple[str, int], Row]:
    """Every committed measurement: (film, index) -> (row id, status, commit wall time)."""
    db_path = run_dir / "store.sqlite"
    if not db_path.exists():
        return {}
    db = sqlite3.connect(db_path)
    try:
        rows = db.execute("SELECT film, idx, id, status, t_wall FROM measurements").fetchall()
    except sqlite3.OperationalError:  # killed before the schema was written
        rows = []
    finally:
        db.close()
    return {(f, i): (rid, status, t) for f, i, rid, status, t in rows}


def _await_commit(proc: subprocess.Popen, run_dir: Path, before: int,
                  timeout_s: float = 120.0) -> None:
    """Until the run has committed more than ``before`` measurements (or has ended)."""
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        if len(committed(run_dir)) > before:
            return
        time.sleep(0.02)


@dataclass
class SoakReport:
    kills: int = 0
    committed_at_kill: list[int] = field(default_factory=list)
    lost: list[tuple[str, int]] = field(default_factory=list)  # committed, then gone
    rewritten: list[tuple[str, int]] = field(default_factory=list)  # committed twice
    final: dict[tuple[str, int], Row] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    resume_rc: int | None = None
    resume_err: str = ""


def kill_soak(recipe: Path, run_dir: Path, delays_s: list[float],
              final_scale: str = "1e6", after_commit: list[bool] | None = None) -> SoakReport:
    """Start (or resume) the run and SIGKILL it after each delay; then resume to the end.

    A delay counts from the start, or, where ``after_commit`` says so, from the session's
    first new commit: a start-up's length depends on the host, so kills timed from the start
    alone may all land before the first contact on a slow one.
    After every kill, each measurement committed before it must still be there, unchanged
    (same row, same commit time): nothing committed is lost or measured again.
    """
    report = SoakReport()
    seen: dict[tuple[str, int], Row] = {}
    for n, delay in enumerate(delays_s):
        # A run killed before it made its directory is started afresh, as a user would.
        where = ["--resume" if (run_dir / "store.sqlite").exists() else "--out", str(run_dir)]
        proc = labflow("run", str(recipe), *where)
        if after_commit and after_commit[n]:
            _await_commit(proc, run_dir, len(seen))
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
        now = committed(run_dir)
        report.lost += [k for k in seen if k not in now]
        report.rewritten += [k for k, row in seen.items() if k in now and now[k] != row]
        report.committed_at_kill.append(len(now))
        report.kills += 1
        seen = now
    where = ["--resume" if (run_dir / "store.sqlite").exists() else "--out", str(run_dir)]
    final = labflow("run", str(recipe), *where, "--time-scale", final_scale)
    _, err = final.communicate(timeout=600)
    report.resume_rc, report.resume_err = final.returncode, err
    report.final = committed(run_dir)
    report.lost += [k for k in seen if k not in report.final]
    report.rewritten += [k for k, row in seen.items()
                         if k in report.final and report.final[k] != row]
    summary = run_dir / "summary.json"
    report.summary = json.loads(summary.read_text()) if summary.exists() else {}
    return report
