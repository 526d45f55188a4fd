"""`labflow bench campaign`: throughput against the paper, and the campaign recipe's footprint.

Tables, all from one run on this machine:

1. the paper's procedure and labflow's on the same poses (``throughput``): measurements per
   hour, and each contact's time as physics and overhead (modelled seconds);
2. each procedure's mean phase times per contact;
3. simulated durations of one procedure at two time scales (they must agree within 1 %);
4. the engine's own cost per measurement with zero-latency devices (``labflow bench engine``'s
   runs, reused);
5. the 24-hour campaign recipe at its high time scale, for ``--slides`` slides: wall time, and
   the process's peak memory when 10 % and 100 % of its measurements are stored;
6. with ``--soak-kills N``, the long crash soak: ``labflow run`` on the simulated lab killed
   (SIGKILL) at N random moments and resumed each time, then run to the end (``soak``).
"""

from __future__ import annotations

import argparse
import math
import re
import sqlite3
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labflow.errors import UsageError
from labflow.tables import format_table
from labflow_fourpoint.bench import throughput as tp
from labflow_fourpoint.bench.throughput import Procedure, Result

PAPER_PER_HOUR = 125.0  # the paper's reported rate
RECIPES = Path(__file__).resolve().parents[3] / "recipes"
CAMPAIGN_RECIPE = RECIPES / "photoconductivity-campaign.yaml"
PHASE_ROWS = [
    ("home (first contact only)", "home"), ("move", "move"),
    ("touchdown (with current verify)", "touchdown"), ("contact settle", "contact_settle"),
    ("LED decay left to wait", "dark_wait"), ("contact check", "contact_check"),
    ("dark sweep", "dark_sweep"), ("LED on-settle", "led_settle"), ("lit sweep", "lit_sweep"),
    ("make safe", "safe"), ("LED decay waited in contact", "decay_in_contact"),
    ("lit readings back; lift, move on meanwhile", "lit_transfer"), ("lift", "lift"),
]


@dataclass
class CampaignRun:
    measurements: int
    wall_s: float
    sim_s: float
    peak_10_mb: float
    peak_100_mb: float
    state: str
    deciles_mb: list[float]  # peak RSS when 10 %, 20 %, ... 100 % of the measurements were in
    rss_deciles_mb: list[float]  # resident memory right then (the peak is never below it)


def run_campaign(recipe: Path, slides: int, out: Path, poll_s: float = 0.2,
                 edit: dict[str, str] | None = None, env: dict[str, str] | None = None
                 ) -> CampaignRun:
    """Run the campaign recipe for ``slides`` slides in a child process, sampling its memory.

    ``edit`` replaces exact recipe text (e.g. to drop a sink and see what memory it holds);
    ``env`` adds to the child's environment (e.g. ``MALLOC_ARENA_MAX``).
    """
    import json
    import os

    from labflow.store import DB_NAME

    text = recipe.read_text()
    for old, new in (edit or {}).items():
        if old not in text:
            raise UsageError(f"{recipe}: no {old!r} to replace")
        text = text.replace(old, new)
    capture = re.compile(r"(\{stage: capture,[^\n]*count: )\d+")
    if len(capture.findall(text)) != 1:
        raise UsageError(f"{recipe}: no capture stage with a slide count to change")
    copy = out / "campaign.yaml"
    out.mkdir(parents=True, exist_ok=True)
    copy.write_text(capture.sub(lambda m: m.group(1) + str(slides), text))
    run_dir = out / "run"
    code = "import sys; from labflow.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", code, "run", str(copy), "--out", str(run_dir)]
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, **(env or {})})
    samples: list[tuple[int, float, float]] = []  # (measurements stored, peak RSS, RSS) in MB
    while child.poll() is None:
        memory = _rss_mb(child.pid)
        if memory is not None:
            samples.append((_stored(run_dir / DB_NAME), *memory))
        time.sleep(poll_s)
    wall = time.perf_counter() - t0
    err = child.stderr.read() if child.stderr else ""
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        raise UsageError(f"the campaign run failed (exit {child.returncode}): "
                         f"{err.strip().splitlines()[-1] if err.strip() else 'no output'}")
    summary = json.loads(summary_path.read_text())
    total = summary["measurements"] + summary.get("skipped", 0)  # rows stored, as sampled
    tenths = [next((s for s in samples if s[0] >= k / 10 * total), (0, math.nan, math.nan))
              for k in range(1, 11)]
    at_end = max((s[1] for s in samples), default=math.nan)
    return CampaignRun(total, wall, summary["sim_s"], tenths[0][1], at_end, summary["state"],
                       [s[1] for s in tenths], [s[2] for s in tenths])


def _rss_mb(pid: int) -> tuple[float, float] | None:
    """The process's peak resident memory so far and its resident memory now, in MB."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    peak, now = (re.search(rf"{key}:\s+(\d+) kB", status) for key in ("VmHWM", "VmRSS"))
    if peak is None or now is None:
        return None
    return int(peak.group(1)) / 1024, int(now.group(1)) / 1024


def _stored(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.5) as con:
            return int(con.execute("SELECT COUNT(*) FROM measurements").fetchone()[0])
    except sqlite3.Error:  # not created yet, or busy for a moment
        return 0


def run(args: argparse.Namespace) -> int:
    """``labflow bench campaign``: print the tables."""
    if not 1 <= args.films <= 35 or not 1 <= args.scale_films <= 35:
        raise UsageError("--films and --scale-films must be between 1 and 35")
    if not 0 <= args.slides <= 29:
        raise UsageError("--slides must be between 0 and 29")
    if args.soak_kills < 0 or not 1 <= args.soak_films <= 35:
        raise UsageError("--soak-kills must be >= 0 and --soak-films between 1 and 35")
    if args.glibc_default not in (0, 1):
        raise UsageError("--glibc-default must be 0 or 1")
    procs = tp.procedures()
    targets = tp.contact_poses(args.seed, films=args.films)
    with tempfile.TemporaryDirectory() as tmp:
        results = {name: tp.run_procedure(p, targets, args.seed, Path(tmp) / name)
                   for name, p in procs.items()}
        scales = _time_scales(procs["labflow"], args, Path(tmp) / "scales")
        engine_ms = _engine_overhead(Path(tmp) / "engine")
        campaigns = {}
        if args.slides:
            # labflow tunes glibc's malloc at start-up (labflow.cli) unless a glibc malloc
            # variable is set; MALLOC_ARENA_MAX=0 is glibc's own default, for comparison.
            campaigns["labflow's malloc settings"] = run_campaign(
                CAMPAIGN_RECIPE, args.slides, Path(tmp) / "campaign")
        if args.slides and args.glibc_default:
            campaigns["glibc default (MALLOC_ARENA_MAX=0)"] = run_campaign(
                CAMPAIGN_RECIPE, args.slides, Path(tmp) / "campaign-default",
                env={"MALLOC_ARENA_MAX": "0"})
        soaked = _soak(args, Path(tmp) / "soak") if args.soak_kills else None
    _print_throughput(results, args)
    _print_phases(results)
    a, b = scales
    print(f"\nsimulated duration of the labflow procedure on {args.scale_films} films: "
          f"{a[1]:.3f} s at time scale {a[0]:g}, {b[1]:.3f} s at {b[0]:g}: "
          f"differ by {100 * abs(a[1] - b[1]) / b[1]:.3f} % (target < 1 %)")
    print(f"\nengine overhead per measurement, zero-latency devices (1000 measurements): "
          f"{engine_ms[0]:.3f} ms engine - {engine_ms[1]:.3f} ms bare loop = "
          f"{engine_ms[0] - engine_ms[1]:.3f} ms")
    if campaigns:
        _print_campaign(campaigns, args.slides)
    if soaked is not None:
        print(f"\ncrash soak: {args.soak_kills} SIGKILLs at random moments, each followed by "
              f"--resume, on {args.soak_films} films")
        print(format_table(("what", "value"), soaked))
    return 0


def _soak(args: argparse.Namespace, out: Path) -> list[tuple[str, object]]:
    from labflow_fourpoint.bench import soak

    out.mkdir(parents=True)
    recipe = out / "soak.yaml"
    expected = soak.write_recipe(recipe, args.soak_films, out / "truth", seed=args.seed)
    # Wall-clock moments after each start, from before the lab is open to a few contacts in,
    # so that most kills land mid-run.
    delays = list(np.random.default_rng(args.seed).uniform(0.5, 4.0, size=args.soak_kills))
    t0 = time.perf_counter()
    r = soak.kill_soak(recipe, out / "run", delays)
    return [("poses planned", len(expected)),
            ("committed at each kill", " ".join(map(str, r.committed_at_kill))),
            ("committed then lost", len(r.lost)), ("committed then rewritten", len(r.rewritten)),
            ("final resume exit code", r.resume_rc),
            ("poses measured exactly once at the end",
             f"{len(set(r.final) & expected)} of {len(expected)}"
             + ("" if set(r.final) <= expected else " (and unexpected ones)")),
            ("final state", r.summary.get("state", "none")),
            ("soak wall s", time.perf_counter() - t0)]


def _time_scales(proc: Procedure, args: argparse.Namespace, out: Path
                 ) -> list[tuple[float, float]]:
    """One procedure, one path, at a real-time-like and an unbounded time scale."""
    targets = tp.contact_poses(args.seed, films=args.scale_films)
    order, _ = tp.plan(proc, targets)
    runs = []
    for scale in (300.0, math.inf):
        r = tp.run_procedure(proc, targets, args.seed, out / str(scale),
                             time_scale=scale, order=order, plan_s=0.0)
        runs.append((scale, r.sim_s))
    return runs


def _engine_overhead(out: Path) -> tuple[float, float]:
    from labflow_demo.bench.engine import bare_run, engine_run

    return 1e3 * engine_run(out / "engine", 10, "normal"), 1e3 * bare_run(out / "bare", 1000)


def _print_throughput(results: dict[str, Result], args: argparse.Namespace) -> None:
    physics = tp.physics_s()
    paper, ours = results["paper"], results["labflow"]
    rows = []
    for name, r in results.items():
        p = r.procedure
        rows.append((name, f"{p.planner} on {p.metric}", p.sweep, p.led_decay, r.contacts,
                     r.valid, r.plan_s, r.per_contact_s, physics, r.per_contact_s - physics,
                     r.per_hour))
    over = [(r.per_contact_s - physics) for r in (ours, paper)]
    print(f"{paper.contacts} contacts on {args.films} films of slide seed {args.seed}, the same "
          "poses for both; 40-point -40..40 V sweeps, dark and lit; modelled seconds "
          "(the timing model, docs/simulator.md), path compute in host seconds")
    print(format_table(("procedure", "path", "sweeps", "LED decay", "contacts", "valid",
                        "path compute s", "s/contact", "physics s", "overhead s", "meas/h"),
                       rows))
    print(f"labflow/paper: overhead per contact {over[0] / over[1]:.3f} (target <= 0.5), "
          f"throughput {ours.per_hour / paper.per_hour:.3f} (target > 1)")
    print(f"paper procedure: {paper.per_hour:.1f} measurements/h against the paper's "
          f"{PAPER_PER_HOUR:g}/h ({100 * (paper.per_hour / PAPER_PER_HOUR - 1):+.1f} %)")


def _print_phases(results: dict[str, Result]) -> None:
    names = list(results)
    means = {}
    for name in names:
        history = results[name].history
        steady = history[1:] or history  # the first contact also homes and leaves the origin
        means[name] = {k: float(np.mean([h.get(k, 0.0) for h in steady])) for _, k in PHASE_ROWS}
    rows = [(label, *(means[n][key] for n in names)) for label, key in PHASE_ROWS[1:]]
    rows.append(("sum of phases", *(sum(means[n].values()) for n in names)))
    print("\nmean modelled seconds per contact by phase (the first contact left out)")
    print(format_table(("phase", *(f"{n} s" for n in names)), rows))


def _print_campaign(runs: dict[str, CampaignRun], slides: int) -> None:
    """Side by side: labflow's malloc settings and glibc's defaults (labflow.cli)."""
    cs = list(runs.values())
    rows = [
        ("measurements", *(c.measurements for c in cs)), ("state", *(c.state for c in cs)),
        ("wall s", *(c.wall_s for c in cs)), ("simulated s", *(c.sim_s for c in cs)),
        ("measurements/h (simulated)",
         *(3600 * c.measurements / c.sim_s if c.sim_s else 0 for c in cs)),
        ("peak RSS at 10 % of measurements, MB", *(c.peak_10_mb for c in cs)),
        ("peak RSS at 100 %, MB", *(c.peak_100_mb for c in cs)),
        ("100 % / 10 %", *(c.peak_100_mb / c.peak_10_mb if c.peak_10_mb else "" for c in cs)),
    ]
    print(f"\nthe campaign recipe ({CAMPAIGN_RECIPE.name}) cut to {slides} slides, at its own "
          "time scale, in a child process")
    print(format_table(("what", *runs), rows))
    for name, c in runs.items():
        print(f"peak RSS at 10 %, 20 %, ... 100 % ({name}), MB: "
              + " ".join(f"{m:.0f}" for m in c.deciles_mb))
        print(f"RSS right then ({name}), MB: " + " ".join(f"{m:.0f}" for m in c.rss_deciles_mb))
