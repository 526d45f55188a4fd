"""``labflow bench maps --pipeline``: the maps and flags of real simulated runs, adaptive
contacts on and off, against the simulator's truth.

Each arm runs the campaign recipe (``recipes/photoconductivity-campaign.yaml``) cut to
``--slides`` slides (lab seed ``--seed``: slide seeds ``seed .. seed + slides - 1``) through
the full stack on an unbounded simulated clock: capture, calibrate, rectify, segment, SDCNN
poses, plan, slide exchange, register, measure. The ``adaptive`` arm sets the measure stage's
``adaptive: {policy, max_extra}``; the ``fixed`` arm leaves it out. The Rerun sink is left
out (it touches no contact). The run's store is then analysed with the recipe's own
``film-maps`` settings, as ``labflow report`` does, and judged against the run's truth
(``sim-truth/``) by :mod:`labflow_maps.bench.judge`.

Per arm: defect films (truth coverage >= 10 %) and the share flagged; clean films (no defect;
those with a counted contact) and the share flagged; films with a smaller defect and the share
flagged (neither a hit nor a false alarm); the median relative RMSE of the film maps against
the truth; measured contacts per film; measurements per hour (simulated).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from labflow.errors import UsageError

RECIPE = Path(__file__).resolve().parents[3] / "recipes" / "photoconductivity-campaign.yaml"
ARMS = ("fixed", "adaptive")
KEYS = ("defect_films", "defect_flagged_rate", "clean_films", "clean_flagged_rate",
        "minor_defect_films", "minor_flagged_rate", "map_rmse_median", "films",
        "contacts_per_film", "planned_per_film", "extra_contacts", "extra_over_k", "per_hour")
ROWS = [  # table label, key
    ("defect films (truth: defect >= 10 % of the film)", "defect_films"),
    ("  flagged", "defect_flagged_rate"),
    ("clean films (no defect, a counted contact)", "clean_films"),
    ("  flagged (false alarms)", "clean_flagged_rate"),
    ("films with a smaller defect", "minor_defect_films"),
    ("  flagged", "minor_flagged_rate"),
    ("map error vs truth, median relative RMSE", "map_rmse_median"),
    ("films", "films"),
    ("contacts measured per film", "contacts_per_film"),
    ("contacts planned per film", "planned_per_film"),
    ("extra contacts (adaptive)", "extra_contacts"),
    ("  over k x films", "extra_over_k"),
    ("measurements per hour (simulated)", "per_hour"),
]


# --- the recipe of one arm ----------------------------------------------------------------------


def analysis_params(doc: Mapping[str, Any]) -> dict[str, Any]:
    """The recipe's ``film-maps`` analyser params (none: the analyser's defaults)."""
    for entry in doc.get("analysis") or []:
        if isinstance(entry, Mapping) and entry.get("plugin") == "film-maps":
            return dict(entry.get("params") or {})
    return {}


def arm_recipe(recipe: Path, arm: str, slides: int, seed: int, out: Path,
               adaptive: Mapping[str, Any]) -> Path:
    """``recipe`` for one arm, written to ``out/<arm>.yaml``: ``slides`` slides from lab
    ``seed`` on the recipe's bench, no sinks, no analysis (it runs afterwards), and for the
    ``adaptive`` arm the measure stage's ``adaptive`` params."""
    from labflow_fourpoint.bench.placement import bench_recipe

    doc = yaml.safe_load(recipe.read_text())
    lab = next((d for d in (doc.get("devices") or {}).values()
                if isinstance(d, dict) and d.get("plugin") == "sim-lab"), None)
    bench = str(((lab or {}).get("params") or {}).get("bench", "realistic"))
    out.mkdir(parents=True, exist_ok=True)
    doc = yaml.safe_load(bench_recipe(recipe, bench, slides, seed, out).read_text())
    measure = [s for s in doc.get("pipeline") or [] if s.get("stage") == "measure"]
    if len(measure) != 1:
        raise UsageError(f"{recipe}: bench maps --pipeline needs a recipe with one measure stage")
    params = dict(measure[0].get("params") or {})
    params.pop("adaptive", None)
    if arm == "adaptive":
        params["adaptive"] = dict(adaptive)
    measure[0]["params"] = params
    path = out / f"{arm}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def contacts_per_film_asked(doc: Mapping[str, Any]) -> int | None:
    """The predict_poses stage's k."""
    for s in doc.get("pipeline") or []:
        if s.get("stage") == "predict_poses":
            return int((s.get("params") or {}).get("k", 3))
    return None


# --- running and judging -----------------------------------------------------------------------


def run_arm(path: Path, run_dir: Path) -> dict[str, Any]:
    """Run one arm's recipe in ``run_dir`` (unbounded simulated clock); its summary."""
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow.runner import write_summary

    try:
        checked = recipes.load_checked(path)
    except UsageError as exc:
        raise UsageError(f"bench maps ({path.stem} arm): {exc}") from None
    clock = clocks.SimClock(math.inf)
    engine = Engine(compile_recipe(checked), run_dir, clock)
    outcome = clock.run(engine.run)
    write_summary(run_dir, outcome.summary)
    if outcome.error or outcome.summary.get("state") != "finished":
        raise UsageError(f"bench maps ({path.stem} arm): the run did not finish: "
                         f"{outcome.error or outcome.summary.get('state')}")
    return dict(outcome.summary)


def truth_dir(run_dir: Path, batch: str) -> Path:
    """The truth of one slide of a run: a campaign's per slide, a one-slide run's at the top."""
    one = run_dir / "sim-truth" / "slides" / batch
    return one if (one / "slide.json").exists() else run_dir / "sim-truth"


def judge_run(run_dir: Path, analyser_params: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Every stored film of a finished run, judged (:func:`judge.judge_slide`), with its
    slide and its touched contacts."""
    from labflow_maps.analyser import FilmMaps
    from labflow_maps.bench.judge import judge_slide
    from labflow_maps.loader import load_run
    from labflow_sim.truth import load_slide

    analyser = FilmMaps(**analyser_params)
    data = load_run(run_dir)
    rows: list[dict[str, Any]] = []
    for batch in data.batches:
        films, ms = data.films[batch], data.measurements[batch]
        result = analyser.analyse(films, ms)
        slide = load_slide(truth_dir(run_dir, batch))
        touched: dict[str, int] = {}
        for m in ms:
            if m.status in ("measured", "flagged"):
                touched[m.film] = touched.get(m.film, 0) + 1
        for row in judge_slide(slide, films, result["films"]):
            rows.append({**row, "slide": batch, "contacts": touched.get(row["film"], 0)})
    return rows


def _rate(hits: int, n: int) -> float | None:
    return round(hits / n, 4) if n else None


def figures(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any], k: int | None = None
            ) -> dict[str, Any]:
    """One arm's figures (the ``KEYS``) from its judged films, its run's summary and the
    recipe's contacts per film ``k``."""
    def kind(name: str, counted: bool = False) -> list[Mapping[str, Any]]:
        return [r for r in rows if r["kind"] == name and (r["counted"] > 0 or not counted)]

    defect, clean, minor = kind("defect"), kind("clean", counted=True), kind("minor")
    rmse = [r["rmse"] for r in rows if r["rmse"] is not None]
    films = int(summary.get("films") or len(rows))
    return {
        "defect_films": len(defect),
        "defect_flagged_rate": _rate(sum(r["flagged"] for r in defect), len(defect)),
        "clean_films": len(clean),
        "clean_flagged_rate": _rate(sum(r["flagged"] for r in clean), len(clean)),
        "minor_defect_films": len(minor),
        "minor_flagged_rate": _rate(sum(r["flagged"] for r in minor), len(minor)),
        "map_rmse_median": round(float(np.median(rmse)), 4) if rmse else None,
        "films": films,
        "contacts_per_film": round(sum(r["contacts"] for r in rows) / films, 3) if films else None,
        "planned_per_film": round(float(summary.get("planned", 0)) / films, 3) if films else None,
        "extra_contacts": int(summary.get("extra_contacts") or 0),
        # Extra contacts asked for over the slide, as a share of k per film (target <= 0.25).
        "extra_over_k": (round(int(summary.get("extra_contacts") or 0) / (k * films), 4)
                         if k and films else None),
        "per_hour": summary.get("per_hour"),
    }


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not v.is_integer():
        return f"{v:.4g}"
    return str(v)


def arm_figures(arm_dir: Path, arm: str, params: Mapping[str, Any], k: int | None
                ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One finished arm's figures (with its slide seeds and adaptive params, read back from
    the recipe it ran) and its judged films, from ``arm_dir`` (``<arm>.yaml``, ``run/``)."""
    try:
        doc = yaml.safe_load((arm_dir / f"{arm}.yaml").read_text())
        summary = json.loads((arm_dir / "run" / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{arm_dir}: not a kept bench maps arm ({exc})") from None
    lab = next(d for d in doc["devices"].values() if d.get("plugin") == "sim-lab")
    capture = next(s for s in doc["pipeline"] if s.get("stage") == "capture")
    seed, count = int(lab["params"]["seed"]), int((capture.get("params") or {}).get("count", 1))
    measure = next(s for s in doc["pipeline"] if s.get("stage") == "measure")
    adaptive = (measure.get("params") or {}).get("adaptive")
    rows = judge_run(arm_dir / "run", params)
    column = {**figures(rows, summary, k), "k": k, "seeds": list(range(seed, seed + count)),
              **({"adaptive": adaptive} if adaptive else {})}
    return column, rows


def run(args: argparse.Namespace) -> int:
    """``labflow bench maps --pipeline``: both arms' table, and ``--json``. With ``--judge
    DIR``, the arms kept there by an earlier ``--keep`` are judged again, not run."""
    from labflow.tables import format_table, write_json

    if not 1 <= args.slides <= 29:
        raise UsageError("--slides must be between 1 and 29 with --pipeline")
    if args.max_extra < 1:
        raise UsageError("--max-extra must be >= 1")
    recipe = Path(args.recipe) if args.recipe else RECIPE
    if not recipe.is_file():
        raise UsageError(f"{recipe}: no such recipe")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise UsageError(f"{args.json}: its folder does not exist")
    judge = Path(args.judge) if getattr(args, "judge", None) else None
    keep = judge or (Path(args.keep) if args.keep else None)
    if judge is None and keep is not None and keep.exists():
        raise UsageError(f"{keep} exists already: keep each bench run in a new folder")
    doc = yaml.safe_load(recipe.read_text())
    params, k = analysis_params(doc), contacts_per_film_asked(doc)
    if getattr(args, "map_model", None):
        params["map_model"] = args.map_model
    arms: tuple[str, ...] = ARMS if args.arm == "both" else (args.arm,)
    if judge is not None:
        arms = tuple(a for a in arms if (judge / a / "run").is_dir())
        if not arms:
            raise UsageError(f"{judge}: no arm kept here (no fixed/run or adaptive/run)")
    adaptive = {"policy": args.policy, "max_extra": args.max_extra}
    columns: dict[str, dict[str, Any]] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = keep or Path(tmp)
        for arm in arms:
            if judge is None:
                path = arm_recipe(recipe, arm, args.slides, args.seed, out / arm, adaptive)
                run_arm(path, out / arm / "run")
            columns[arm], rows = arm_figures(out / arm, arm, params, k)
            if keep is not None:
                (out / arm / "films.json").write_text(json.dumps(rows, indent=1) + "\n")
    wall = time.perf_counter() - t0
    seeds = columns[arms[0]]["seeds"]
    policy = next((c["adaptive"] for c in columns.values() if "adaptive" in c), None)
    print(f"{recipe.name}, {len(seeds)} slide(s) (seeds {seeds[0]}..{seeds[-1]}), k = {k}"
          + (f", adaptive: {policy['policy']}, max_extra {policy.get('max_extra', 3)}"
             if policy else "")
          + f"; maps: {params.get('map_model', 'gaussian')}"
          + (f"; judged again from {judge}" if judge else "") + f"; {wall:.0f} s of wall time")
    print(format_table(("", *arms), [(label, *(_cell(columns[a][key]) for a in arms))
                                     for label, key in ROWS]))
    if "fixed" in columns and "adaptive" in columns:
        off, on = columns["fixed"]["map_rmse_median"], columns["adaptive"]["map_rmse_median"]
        if off and on is not None:
            print(f"map error, adaptive / fixed: {on / off:.3f}")
    if keep is not None and judge is None:
        print(f"runs, truth and judged films (films.json) kept in {keep}")
    if args.json:
        write_json(args.json, columns)
    return 0
