"""`labflow bench sweep`: the paper's full sweep against the adaptive sweep, on the same contacts.

Two runs of the hand-placed-poses recipe through the full stack on the simulated lab (the
engine, the Marlin, Keithley and LED drivers on their wires), one contact at each film's
centroid, the same slide, bench and films: one with ``sweep: {mode: full}`` (the paper's), one
with ``sweep: {mode: adaptive}``. A share of the films is made nonlinear or hysteretic (the
simulator's ``iv`` section) so that the fall-back is exercised against physics; the
simulator's truth says which, for the table's split only.

Figures: measurements per hour (simulated time, so the same on any machine), readings per
contact, the relative G_ph difference |G_adaptive / G_full - 1| over the contacts valid in
both (median and p95; overall, where the adaptive sweep stopped early, and where it fell
back), and how often it fell back, by the film's true kind.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from labflow.errors import UsageError
from labflow.tables import format_table

KINDS = ("ohmic", "nonlinear", "hysteretic", "both")


def _kind(nonlinear: bool, hysteretic: bool) -> str:
    return KINDS[nonlinear + 2 * hysteretic]


def _run(mode: str, args: argparse.Namespace, out: Path) -> tuple[dict, list[dict], dict]:
    """One run: its summary, its stored rows, and each film's true kind."""
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow.store import Store
    from labflow_fourpoint.bench.simrecipe import write_hand_poses_recipe
    from labflow_sim.slide import Slide

    films = Slide.generate(seed=args.seed).film_set().films[:args.films]
    sweep: dict[str, Any] = {"mode": mode}
    if mode == "adaptive":
        sweep.update(tolerance=args.tolerance, min_points=args.min_points)
    path = write_hand_poses_recipe(out / f"{mode}.yaml", f"bench-sweep-{mode}",
                                   [(f.id, 0.0, 0.0, 10.0) for f in films], seed=args.seed,
                                   effector_params={"sweep": sweep})
    recipe = yaml.safe_load(path.read_text())
    recipe["devices"]["lab"]["params"].update(
        bench=args.bench, iv={"nonlinear_share": args.nonlinear_share,
                              "hysteretic_share": args.hysteretic_share})
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    clock = clocks.SimClock(math.inf)
    engine = Engine(compile_recipe(recipes.load_checked(path)), out / mode, clock)
    outcome = clock.run(engine.run)
    if outcome.error:
        raise UsageError(f"bench sweep ({mode}): {outcome.error}")
    lab = engine.devices["lab"].unwrapped
    kinds = {f.id: _kind(*lab.iv.kind(k)) if lab.iv else "ohmic"
             for k, f in enumerate(lab.slide.films)}
    store = Store(out / mode)
    try:
        rows = list(store.measurements(with_arrays=True))
    finally:
        store.close()
    return outcome.summary, rows, kinds


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def compare(full: list[dict], adaptive: list[dict], kinds: dict[str, str]) -> dict[str, Any]:
    """The G_ph differences and fall-backs of two runs' rows over the same contacts."""
    by_key = {(r["film"], r["pose"]): r for r in full}
    diff: dict[str, list[float]] = {"all": [], "stopped": [], "fell_back": []}
    fell: dict[str, list[bool]] = {k: [] for k in KINDS}
    readings = []
    for row in adaptive:
        f = row["fields"] or {}
        if "sweep_fell_back" not in f:
            continue  # not measured (skipped, failed)
        fell[kinds[row["film"]]].append(bool(f["sweep_fell_back"]))
        readings.append(f["sweep_taken"])
        other = by_key.get((row["film"], row["pose"]))
        if other is None or not (row["valid"] and other["valid"]):
            continue
        g, ref = f["g_ph_S"], (other["fields"] or {})["g_ph_S"]
        if isinstance(g, float) and isinstance(ref, float) and ref and math.isfinite(g):
            d = abs(g / ref - 1.0)
            diff["all"].append(d)
            diff["fell_back" if f["sweep_fell_back"] else "stopped"].append(d)
    every = [x for k in KINDS for x in fell[k]]
    full_readings = [2 * len(r["arrays"]["voltage"]) for r in full if "voltage" in r["arrays"]]
    return {
        "contacts": len(every),
        "compared": len(diff["all"]),
        "readings_per_contact": {
            "full": float(np.mean(full_readings)) if full_readings else None,
            "adaptive": float(np.mean(readings)) if readings else None},
        "g_ph_diff": {k: _quantiles(v) | {"n": len(v)} for k, v in diff.items()},
        "fallback_rate": float(np.mean(every)) if every else None,
        "fallback_by_kind": {k: {"contacts": len(v), "fell_back": int(sum(v))}
                             for k, v in fell.items()},
    }


def run(args: argparse.Namespace) -> int:
    """``labflow bench sweep``: print the table (and write ``--json``)."""
    if not 2 <= args.films <= 35:
        raise UsageError("--films must be between 2 and 35")
    with tempfile.TemporaryDirectory() as tmp:
        full, full_rows, kinds = _run("full", args, Path(tmp))
        adaptive, adaptive_rows, _ = _run("adaptive", args, Path(tmp))
    result = compare(full_rows, adaptive_rows, kinds)
    result["per_hour"] = {"full": full["per_hour"], "adaptive": adaptive["per_hour"]}
    result["sim_s"] = {"full": full["sim_s"], "adaptive": adaptive["sim_s"]}
    result["settings"] = {k: getattr(args, k) for k in (
        "films", "seed", "bench", "nonlinear_share", "hysteretic_share", "tolerance",
        "min_points")}
    print(_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3f} %"


def _table(r: dict[str, Any]) -> str:
    s = r["settings"]
    head = (f"{r['contacts']} contacts (one per film, slide seed {s['seed']}, bench "
            f"{s['bench']}), {s['nonlinear_share']:g} nonlinear and {s['hysteretic_share']:g} "
            f"hysteretic films drawn; adaptive: tolerance {s['tolerance']:g}, min_points "
            f"{s['min_points']}; simulated time")
    ph = r["per_hour"]
    d = r["g_ph_diff"]
    rows: list[tuple[Any, ...]] = [
        ("measurements per hour", ph["full"], ph["adaptive"], ph["adaptive"] / ph["full"]),
        ("readings per contact (dark + lit)", r["readings_per_contact"]["full"],
         r["readings_per_contact"]["adaptive"], ""),
        ("fall-back rate", "", _pct(r["fallback_rate"]), ""),
    ]
    for kind, c in r["fallback_by_kind"].items():
        rows.append((f"  fell back, {kind} films", "", f"{c['fell_back']}/{c['contacts']}", ""))
    for key, label in (("all", "all compared"), ("stopped", "stopped early"),
                       ("fell_back", "fell back")):
        q = d[key]
        rows.append((f"|G_ph adaptive / full - 1|, {label} (n={q['n']}), median / p95", "",
                     f"{_pct(q['median'])} / {_pct(q['p95'])}", ""))
    return head + "\n" + format_table(("figure", "full", "adaptive", "adaptive/full"), rows)
