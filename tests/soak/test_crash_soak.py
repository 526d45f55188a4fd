"""Crash soaks on the simulated lab's real stack (drivers on their wires, fourpoint effector).

* SIGKILL at 10 random moments, then ``--resume``: every pose measured exactly once, and no
  committed measurement lost or rewritten.
* SIGINT mid-contact: the source goes to 0 V and off, the LEDs off, then the probe lifts, in
  that order in the simulator's truth log; then ``--resume`` completes the run.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np

from labflow_fourpoint.bench import soak


def test_sigkill_at_ten_random_moments_then_resume_measures_each_pose_once(tmp_path):
    recipe = tmp_path / "soak.yaml"
    expected = soak.write_recipe(recipe, films=5, truth_dir=tmp_path / "truth")
    assert len(expected) >= 12
    # Wall-clock moments: five after each start (from before the lab is open to about the
    # first contact), five up to half a second after the session's first commit (mid-run).
    rng = np.random.default_rng(13)
    delays = list(rng.uniform(0.8, 3.0, size=5)) + list(rng.uniform(0.0, 0.5, size=5))
    after_commit = [False] * 5 + [True] * 5
    order = rng.permutation(10)
    report = soak.kill_soak(recipe, tmp_path / "run", [delays[i] for i in order],
                            after_commit=[after_commit[i] for i in order])
    assert report.kills == 10
    # Some kills must land mid-run, with part of the plan committed, for the soak to count.
    partial = [n for n in report.committed_at_kill if 0 < n < len(expected)]
    assert len(partial) >= 2, report.committed_at_kill
    assert report.lost == [] and report.rewritten == []
    assert report.resume_rc == 0, report.resume_err
    assert set(report.final) == expected and len(report.final) == len(expected)
    assert report.summary["state"] == "finished"
    s = report.summary  # measurements count touched contacts; skipped ones are rows too
    assert s["measurements"] + s["skipped"] == len(expected) == s["planned"]


def _events(truth: Path) -> list[dict]:
    path = truth / "events.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # the line being written
            break
    return out


def _in_lit_sweep(events: list[dict]) -> bool:
    """The probe is down, the LEDs lit and the source on: mid-contact, mid-measurement."""
    down = lit = on = False
    for e in events:
        if e["kind"] == "touchdown":
            down = True
        elif e["kind"] == "lift":
            down = False
        elif e["kind"] == "leds":
            lit = any(e["lit"])
        elif e["kind"] == "source" and "output" in e:
            on = bool(e["output"])
    return down and lit and on


def test_sigint_mid_contact_makes_safe_in_order_then_resume_completes(tmp_path):
    recipe = tmp_path / "soak.yaml"
    truth = tmp_path / "truth"
    expected = soak.write_recipe(recipe, films=2, truth_dir=truth, time_scale=20.0)
    run_dir = tmp_path / "run"
    proc = soak.labflow("run", str(recipe), "--out", str(run_dir))
    deadline = time.monotonic() + 60
    while not _in_lit_sweep(_events(truth)):
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "no contact reached its lit sweep"
        time.sleep(0.02)
    interrupted_at = len(_events(truth))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    after = _events(truth)[interrupted_at:]

    def first(pred) -> int:
        return next(i for i, e in enumerate(after) if pred(e))

    off = first(lambda e: e["kind"] == "source" and e.get("output") is False)
    dark = first(lambda e: e["kind"] == "leds" and not any(e["lit"]))
    lift = first(lambda e: e["kind"] == "lift")
    assert off < dark < lift, [e["kind"] for e in after]
    # The source was at 0 V when it went off: the last level set before it is 0.
    levels = [e["level"] for e in after[:off + 1] if e["kind"] == "source"]
    assert levels and levels[-1] == 0.0
    assert not any(e["kind"] in ("drag", "damage") for e in after)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["state"] == "stopped" and summary["measurements"] < len(expected)

    resumed = soak.labflow("run", str(recipe), "--resume", str(run_dir), "--time-scale", "1e6")
    _, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err
    assert set(soak.committed(run_dir)) == expected
    assert json.loads((run_dir / "summary.json").read_text())["state"] == "finished"
