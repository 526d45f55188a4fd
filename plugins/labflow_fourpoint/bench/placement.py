"""`labflow bench placement`: where the contacts really land, on an ideal and a realistic bench.

The default pipeline (capture, rectify, segment, SDCNN poses, plan, measure) runs through the
full stack on the simulated lab twice, with ``bench: ideal`` and ``bench: realistic`` and the
same seeds, and each run is scored against the simulator's truth (``sim-truth/contacts.jsonl``,
one line per touchdown, DESIGN.md section 5) and the run's own store.

The recipe is the campaign recipe (``recipes/photoconductivity-campaign.yaml``) cut to
``--slides`` slides: each slide is imaged at the imaging station and then exchanged onto the
bed, so the slide-exchange error counts too. The Rerun sink and the per-film analysis are left
out: neither touches a contact.

Scoring (pure functions of the truth lines and the stored films, so tests can give them
hand-made inputs):

* placement error (over the touchdowns a measurement claims): ``film_offset_true`` (where the
  midpoint really was, from the film's true centroid) against the intended midpoint's offset
  from labflow's own centroid of that film (from its stored region), so calibration,
  registration, segmentation and mechanics all count (a registered slide's intended poses are
  first taken back onto the slide as it was imaged, through the run's own registration,
  :func:`as_imaged`: the frame of the truth's ``actual``);
* yaw error (the same touchdowns): ``actual`` yaw - ``intended`` yaw, as an undirected line's
  angle (within +-90 deg);
* truly valid: ``edge_margin_mm`` >= 0.3; off the film: ``edge_margin_mm`` < 0;
* poor contacts: per touchdown (``poor`` when the probe lifted), and left after re-seat: per
  measurement, its last touchdown's;
* G_ph error: each valid measurement's ``g_ph_S`` against the truth's G_ph along the line the
  tips really touched (its last touchdown's ``actual`` pose), relative.

A touchdown belongs to the stored measurement whose pose is its ``intended`` midpoint, joined
here from the store rather than taken from the truth's own ``film`` and ``pose`` naming, so the
benchmark does not rest on the simulator's join; a touchdown no measurement claims keeps the
truth's ``film`` and counts only where it landed (margin, overtravel, poor), since the truth
knows only the nominal arm's intent for it.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from labflow.errors import UsageError, first_problem
from labflow.geometry import MaskRegion, PolygonRegion, Pose, Region
from labflow.tables import format_table, write_json

BENCHES = ("ideal", "realistic")
TRULY_VALID_MM = 0.3  # edge margin a contact must truly keep to count as truly valid
RECIPE = Path(__file__).resolve().parents[3] / "recipes" / "photoconductivity-campaign.yaml"
ROWS = [  # table label, JSON key (DESIGN.md section 5)
    ("contacts made", "contacts"),
    ("  of them no measurement's (touch-offs, reference re-measures)", "unclaimed"),
    ("placement error on the film, median mm", "placement_median_mm"),
    ("placement error, p95 mm", "placement_p95_mm"),
    ("placement error, max mm", "placement_max_mm"),
    ("yaw error, p95 deg", "yaw_p95_deg"),
    (f"truly valid (edge margin >= {TRULY_VALID_MM} mm), share", "truly_valid_rate"),
    ("off the film (edge margin < 0)", "off_film"),
    ("overtravel p1 mm", "overtravel_p01_mm"),
    ("overtravel p99 mm", "overtravel_p99_mm"),
    ("poor contacts, share", "poor_rate"),
    ("poor contacts left after re-seat, share of measurements", "poor_left_rate"),
    ("G_ph error vs truth along the actual line, median", "g_ph_error_median"),
    ("measurements per hour (simulated)", "per_hour"),
]
KEYS = tuple(key for _, key in ROWS)

Contact = Mapping[str, Any]  # one line of contacts.jsonl
Row = Mapping[str, Any]  # one stored measurement, as ``Store.measurements`` gives it
FilmKey = tuple[str, str]  # (slide, film)
TruthAlong = Callable[[str, Pose], float]  # (slide, actual pose) -> true G_ph along it, S
MATCH_MM = 0.05  # a touchdown is a measurement's when its intended midpoint is this close
# (two contacts on a film are >= 0.5 mm apart, so this never picks the wrong one)


# --- scoring: pure functions ------------------------------------------------------------------


def region_centroid(region: Region) -> tuple[float, float]:
    """The area centroid of a stored film region, in the region's frame (mm)."""
    if isinstance(region, MaskRegion | PolygonRegion):
        x, y = region.centroid()
        return float(x), float(y)
    raise ValueError("a film region that is neither a mask nor a polygon has no centroid here")


def as_imaged(contacts: Sequence[Contact], rows: Sequence[Row],
              registration: Mapping[str, Mapping[str, Any]]
              ) -> tuple[list[Contact], list[Row]]:
    """Touchdowns' ``intended`` and stored poses taken back onto the slide as it was imaged,
    through the run's own registration of each slide (``summary.json``'s ``registration``):
    what labflow meant on the film, in the frame of the truth's ``actual``. A slide without a
    registration (or a refused one) stays as it is."""
    from labflow_vision.registration import RigidMotion

    back = {batch: RigidMotion.from_record(r).inverse() for batch, r in registration.items()
            if "refused" not in r and "center_mm" in r}

    def pose(batch: str, x: float, y: float, yaw: float) -> Pose:
        motion = back.get(batch)
        return motion.pose(Pose(x, y, yaw)) if motion is not None else Pose(x, y, yaw)

    moved_contacts: list[Contact] = [
        {**c, "intended": pose(slide_of(c), *map(float, c["intended"])).as_list()}
        for c in contacts]
    moved_rows: list[Row] = []
    for r in rows:
        p = pose(str(r["batch"]), r["x_mm"], r["y_mm"], r["yaw_deg"])
        moved_rows.append({**r, "x_mm": p.x, "y_mm": p.y, "yaw_deg": p.theta_deg})
    return moved_contacts, moved_rows


def slide_of(contact: Contact) -> str:
    """The slide (the store's batch) a truth line belongs to; a one-slide run's is '0'."""
    return str(contact.get("slide", "0"))


def owners(contacts: Sequence[Contact], rows: Sequence[Row], tol_mm: float = MATCH_MM
           ) -> list[Row | None]:
    """The stored measurement each touchdown was made for (None if none): the one of its
    slide whose pose is the touchdown's ``intended`` midpoint. A re-seated contact's
    touchdowns all belong to its one measurement."""
    by_slide: dict[str, list[Row]] = {}
    for r in rows:
        by_slide.setdefault(str(r["batch"]), []).append(r)
    out: list[Row | None] = []
    for c in contacts:
        candidates = by_slide.get(slide_of(c), [])
        x, y = (float(v) for v in c["intended"][:2])
        dist = [math.hypot(r["x_mm"] - x, r["y_mm"] - y) for r in candidates]
        best = int(np.argmin(dist)) if dist else -1
        out.append(candidates[best] if dist and dist[best] <= tol_mm else None)
    return out


def placement_vector(contact: Contact, centroid: Sequence[float]) -> np.ndarray:
    """Where (dx, dy mm) the midpoint landed against where labflow meant it, on the film:
    ``film_offset_true`` minus the intended midpoint's offset from labflow's ``centroid``."""
    intended = np.asarray(contact["intended"][:2], float) - np.asarray(centroid, float)
    return np.asarray(contact["film_offset_true"], float) - intended


def placement_error(contact: Contact, centroid: Sequence[float]) -> float:
    """How far (mm) the midpoint landed from where labflow meant it, relative to the film."""
    return float(np.linalg.norm(placement_vector(contact, centroid)))


def error_vectors(contacts: Sequence[Contact], made_for: Sequence[Row | None],
                  centroids: Mapping[FilmKey, Sequence[float]]) -> list[np.ndarray]:
    """Each touchdown's :func:`placement_vector`, on the film labflow measured there (the
    truth's film under the midpoint when no measurement claims it)."""
    keys = [(slide_of(c), str(c["film"] if r is None else r["film"]))
            for c, r in zip(contacts, made_for, strict=True)]
    missing = sorted({"/".join(k) for k in keys if k not in centroids})
    if missing:
        raise ValueError(f"touchdowns on films the store does not hold: {', '.join(missing)}")
    return [placement_vector(c, centroids[k]) for c, k in zip(contacts, keys, strict=True)]


def yaw_error(contact: Contact) -> float:
    """``actual`` yaw - ``intended`` yaw in degrees, within [-90, 90): a line has no heading."""
    d = float(contact["actual"][2]) - float(contact["intended"][2])
    return (d + 90.0) % 180.0 - 90.0


def g_ph_errors(contacts: Sequence[Contact], made_for: Sequence[Row | None],
                truth_along: TruthAlong, signed: bool = False) -> list[float]:
    """Relative error of each valid measurement's ``g_ph_S`` against the truth along the line
    its tips really touched: its last touchdown's (a re-seat replaces the first). Absolute
    values unless ``signed`` (then measured / truth - 1)."""
    last: dict[int, tuple[Row, Contact]] = {}
    for c, row in zip(contacts, made_for, strict=True):
        if row is not None:
            last[id(row)] = (row, c)
    out = []
    for row, c in last.values():
        g = row["fields"].get("g_ph_S")
        if not row["valid"] or g is None:
            continue
        truth = truth_along(slide_of(c), Pose(*map(float, c["actual"])))
        if truth > 0:
            error = float(g) / truth - 1.0
            out.append(error if signed else abs(error))
    return out


def poor_left(contacts: Sequence[Contact], made_for: Sequence[Row | None]) -> float | None:
    """The share of touched measurements whose last touchdown (a re-seat replaces the first)
    was still poor when the probe lifted: measured through a poor contact."""
    last: dict[int, Contact] = {}
    for c, row in zip(contacts, made_for, strict=True):
        if row is not None:
            last[id(row)] = c
    if not last:
        return None
    return round(sum(bool(c["poor"]) for c in last.values()) / len(last), 6)


def _stat(values: Sequence[float], q: float | None = None, *, largest: bool = False
          ) -> float | None:
    """Median (q None), the q-th percentile, or the largest value; None when there is none."""
    if not len(values):
        return None
    a = np.asarray(values, float)
    v = a.max() if largest else np.percentile(a, 50 if q is None else q)
    return round(float(v), 6)


def column(contacts: Sequence[Contact], rows: Sequence[Row],
           centroids: Mapping[FilmKey, Sequence[float]], truth_along: TruthAlong,
           per_hour: float) -> dict[str, Any]:
    """One bench's figures (the ``KEYS``) from its truth lines, its stored measurements,
    labflow's film centroids ((slide, film) -> (x, y) mm), the truth's G_ph along a line and
    the run's measurements per hour.

    A touchdown's film is the one labflow measured there (:func:`error_vectors`).
    """
    made_for = owners(contacts, rows)
    # Placement and yaw are against what a measurement meant: a touchdown that none claims (a
    # touch-off for the height map, an LED reference re-measure) has no pose of labflow's to
    # compare with (the truth only knows the nominal arm's), so only where it landed counts.
    owned = [(c, r) for c, r in zip(contacts, made_for, strict=True) if r is not None]
    placement = [float(np.linalg.norm(v)) for v in error_vectors(
        [c for c, _ in owned], [r for _, r in owned], centroids)]
    yaw = [abs(yaw_error(c)) for c, _ in owned]
    margin = np.array([float(c["edge_margin_mm"]) for c in contacts])
    overtravel = [float(c["overtravel_mm"]) for c in contacts]
    n = len(contacts)
    return {
        "contacts": n,
        "unclaimed": n - len(owned),
        "placement_median_mm": _stat(placement),
        "placement_p95_mm": _stat(placement, 95),
        "placement_max_mm": _stat(placement, largest=True),
        "yaw_p95_deg": _stat(yaw, 95),
        "truly_valid_rate": round(float(np.mean(margin >= TRULY_VALID_MM)), 6) if n else None,
        "off_film": int(np.sum(margin < 0)),
        "overtravel_p01_mm": _stat(overtravel, 1),
        "overtravel_p99_mm": _stat(overtravel, 99),
        "poor_rate": round(sum(bool(c["poor"]) for c in contacts) / n, 6) if n else None,
        "poor_left_rate": poor_left(contacts, made_for),
        "g_ph_error_median": _stat(g_ph_errors(contacts, made_for, truth_along)),
        "per_hour": round(float(per_hour), 2),
    }


SLIDE_HEADER = ("bench", "slide", "contacts", "placement median mm", "p95 mm",
                "mean error dx, dy mm", "truly valid", "yaw p95 deg", "G_ph error (signed)",
                "LED intensity")


def by_slide(contacts: Sequence[Contact], rows: Sequence[Row],
             centroids: Mapping[FilmKey, Sequence[float]], truth_along: TruthAlong
             ) -> list[tuple[Any, ...]]:
    """Per slide (the ``SLIDE_HEADER`` after the bench): contacts, placement median and p95,
    the mean placement vector (a systematic error shows here), the truly valid share, the
    yaw p95, and the medians of the signed G_ph error and of the LEDs' relative intensity."""
    out = []
    for slide in sorted({slide_of(c) for c in contacts}, key=lambda s: (len(s), s)):
        these = [c for c in contacts if slide_of(c) == slide]
        mine = [r for r in rows if str(r["batch"]) == slide]
        col = column(these, mine, centroids, truth_along, 0.0)
        made_for = owners(these, mine)
        mean = np.mean(error_vectors(these, made_for, centroids), axis=0)
        signed = _stat(g_ph_errors(these, made_for, truth_along, signed=True))
        intensity = _stat([float(c["intensity"]) for c in these if "intensity" in c])
        out.append((slide, col["contacts"], col["placement_median_mm"],
                    col["placement_p95_mm"], f"{mean[0]:+.3f}, {mean[1]:+.3f}",
                    col["truly_valid_rate"], col["yaw_p95_deg"],
                    "-" if signed is None else f"{signed:+.3%}",
                    "-" if intensity is None else intensity))
    return out


# --- running the pipeline ---------------------------------------------------------------------


def parse_overrides(items: Sequence[str]) -> dict[str, float]:
    """``NAME=VALUE`` bench overrides (``--bench-override``), checked against realism's table."""
    from pydantic import ValidationError

    from labflow_sim.realism import TABLE, BenchConfig

    out: dict[str, float] = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in TABLE:
            raise UsageError(f"--bench-override {item}: no bench error '{name}' "
                             f"(one of: {', '.join(TABLE)})")
        try:
            out[name] = float(value)
        except ValueError:
            raise UsageError(f"--bench-override {item}: '{value}' is not a number") from None
    try:
        BenchConfig.model_validate(out)
    except ValidationError as exc:
        raise UsageError(f"--bench-override {first_problem(exc)}") from None
    return out


def bench_recipe(recipe: Path, bench: str, slides: int, seed: int, out: Path,
                 overrides: Mapping[str, float] | None = None) -> Path:
    """``recipe`` for one bench column, written to ``out``: its ``sim-lab`` on ``bench`` (with
    ``overrides`` fixing single errors) and lab ``seed`` (its truth only in the run's
    ``sim-truth/``), ``slides`` slides captured, no sinks and no analysis."""
    try:
        doc = yaml.safe_load(recipe.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise UsageError(f"{recipe}: cannot read the recipe ({str(exc).splitlines()[0]})") from None
    devices = doc.get("devices") if isinstance(doc, dict) else None
    labs = [d for d in (devices or {}).values()
            if isinstance(d, dict) and d.get("plugin") == "sim-lab"]
    if len(labs) != 1:
        raise UsageError(f"{recipe}: bench placement needs a recipe with one sim-lab device")
    params = {k: v for k, v in (labs[0].get("params") or {}).items() if k != "truth_dir"}
    labs[0]["params"] = {**params, "seed": seed, "truth_maps": False,
                         "bench": {"preset": bench, **overrides} if overrides else bench}
    capture = [s for s in doc.get("pipeline") or [] if s.get("stage") == "capture"]
    counted = [s for s in capture if "count" in (s.get("params") or {})]
    if counted:
        counted[0]["params"]["count"] = slides
    elif slides != 1:
        raise UsageError(f"{recipe} images one slide: --slides {slides} needs a campaign recipe "
                         "(a capture stage with a count)")
    doc.pop("stream", None)
    doc.pop("analysis", None)
    path = out / f"{bench}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def read_contacts(truth: Path) -> list[dict[str, Any]]:
    """A run's ``sim-truth/contacts.jsonl``."""
    path = truth / "contacts.jsonl"
    if not path.exists():
        raise UsageError(f"{path.parent}: the simulated lab wrote no contacts.jsonl here")
    with path.open() as fh:
        return [json.loads(line) for line in fh if line.strip()]


def contact_length(recipe_path: Path) -> float:
    """The simulated head's contact segment (outer tip to outer tip), mm."""
    from labflow_sim.config import SimConfig

    doc = yaml.safe_load(recipe_path.read_text())
    lab = next(d for d in doc["devices"].values() if d.get("plugin") == "sim-lab")
    head = (lab.get("params") or {}).get("head") or {}
    return float(head.get("probe_mm", SimConfig().head.probe_mm))


def score_run(run_dir: Path, probe_mm: float, per_hour: float
              ) -> tuple[dict[str, Any], list[tuple[Any, ...]]]:
    """One finished run's column and its :func:`by_slide` rows, from its truth and store."""
    from labflow.store import Store
    from labflow_sim.truth import load_slide

    truth = run_dir / "sim-truth"
    contacts: list[Contact] = list(read_contacts(truth))
    store = Store(run_dir)
    try:
        centroids = {(batch, f.id): region_centroid(f.region) if f.region is not None
                     else f.centroid for batch, f in store.film_objects()}
        measurements: list[Row] = list(store.measurements())
        registration = store.slide_records().get("registration", {})
    finally:
        store.close()
    # Registered slides' poses are on the bed; the truth's actual poses on the slide as imaged.
    contacts, measurements = as_imaged(contacts, measurements, registration)
    slides: dict[str, Any] = {}

    def truth_along(slide: str, pose: Pose) -> float:
        if slide not in slides:
            one = truth / "slides" / slide  # a campaign's; a one-slide run's is the top
            slides[slide] = load_slide(one if (one / "slide.json").exists() else truth)
        a, b = pose.endpoints(probe_mm)
        return float(slides[slide].conductance_along(a, b)[1])

    try:
        return (column(contacts, measurements, centroids, truth_along, per_hour),
                by_slide(contacts, measurements, centroids, truth_along))
    except ValueError as exc:
        raise UsageError(f"{run_dir}: {exc}") from None


def run_bench(recipe: Path, bench: str, slides: int, seed: int, out: Path,
              overrides: Mapping[str, float] | None = None
              ) -> tuple[dict[str, Any], list[tuple[Any, ...]]]:
    """Run ``recipe`` on one bench through the full stack (unbounded simulated clock) in
    ``out/<bench>`` (its truth in ``sim-truth/`` there), and score it (:func:`score_run`)."""
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow.runner import write_summary

    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / bench
    if run_dir.exists():
        raise UsageError(f"{run_dir} exists already: keep each bench run in a new folder")
    path = bench_recipe(recipe, bench, slides, seed, out, overrides)
    clock = clocks.SimClock(math.inf)
    engine = Engine(compile_recipe(recipes.load_checked(path)), run_dir, clock)
    outcome = clock.run(engine.run)
    write_summary(run_dir, outcome.summary)
    if outcome.error or outcome.summary.get("state") != "finished":
        raise UsageError(f"bench placement ({bench}): the run did not finish: "
                         f"{outcome.error or outcome.summary.get('state')}")
    return score_run(run_dir, contact_length(path), outcome.summary["per_hour"])


def run(args: argparse.Namespace) -> int:
    """``labflow bench placement``: print both columns, and write them with ``--json``."""
    if not 1 <= args.slides <= 29:
        raise UsageError("--slides must be between 1 and 29")
    recipe = Path(args.recipe) if args.recipe else RECIPE
    if not recipe.is_file():
        raise UsageError(f"{recipe}: no such recipe")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise UsageError(f"{args.json}: its folder does not exist")
    overrides = parse_overrides(getattr(args, "bench_override", []))
    benches = BENCHES if args.bench == "both" else (args.bench,)
    keep = Path(args.keep) if args.keep else None
    taken = [str(keep / b) for b in benches if keep is not None and (keep / b).exists()]
    if taken:
        raise UsageError(f"{taken[0]} exists already: keep each bench run in a new folder")
    t0 = time.perf_counter()
    columns: dict[str, dict[str, Any]] = {}
    slides: list[tuple[Any, ...]] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = keep or Path(tmp)
        for bench in benches:
            columns[bench], rows = run_bench(recipe, bench, args.slides, args.seed, out,
                                             overrides)
            slides += [(bench, *r) for r in rows]
    wall = time.perf_counter() - t0
    fixed = "".join(f", {k}={v:g}" for k, v in overrides.items())
    print(f"{recipe.name}{fixed}, {args.slides} slide(s), lab seed {args.seed}, "
          f"{wall:.0f} s of wall time; figures per touchdown unless stated")
    print(format_table(("", *benches),
                       [(label, *("-" if columns[b][k] is None else columns[b][k]
                                  for b in benches)) for label, k in ROWS]))
    print("\nby slide:")
    print(format_table(SLIDE_HEADER, slides))
    if args.keep:
        print(f"runs and truth (bench.json, contacts.jsonl) kept in {args.keep}")
    if args.json:
        write_json(args.json, columns)
    return 0
