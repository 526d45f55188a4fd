"""``labflow bench maps``: how often the non-uniformity flag finds the simulator's defects.

Each trial slide is drawn from the simulator's film model (``labflow_sim.slide.Slide``), with
its own seed. Every film gets up to k valid contacts (the core contact check on its exact
outline), spread out like a coverage-seeking predictor's: random valid candidates, then the
one farthest from those already picked, k times. A contact reads the simulator's truth averaged
along its line, times lognormal noise of ``--noise`` (the measurement error of the default
recipe against that truth: docs/analysis.md). No campaign runs: the flag sees what a run
would measure, and each rule variant judges the same readings.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

# A ratio of 1e-9 switches a test off; a confirmation ratio of 100 confirms every low.
VARIANTS: list[tuple[str, dict[str, float]]] = [
    ("default: within 0.85 (if < 0.95 trend) or trend 0.65", {}),
    ("within 0.85 alone", {"trend_ratio": 1e-9, "confirm_ratio": 100.0}),
    ("trend 0.65 alone", {"within_ratio": 1e-9}),
    ("default without the 0.95 confirmation", {"confirm_ratio": 100.0}),
    ("stricter: within 0.8 (if < 0.9 trend) or trend 0.6",
     {"within_ratio": 0.8, "confirm_ratio": 0.9, "trend_ratio": 0.6}),
    ("looser: within 0.9 (if < 0.95 trend) or trend 0.7",
     {"within_ratio": 0.9, "trend_ratio": 0.7}),
]


def spread_poses(region: Any, centre: np.ndarray, reach: float, k: int,
                 rng: np.random.Generator, candidates: int = 300) -> list[Any]:
    """Up to ``k`` valid contacts on ``region``, each as far as it can be from the others.

    Candidate midpoints lie within ``reach`` of ``centre``: a contact's midpoint sits at least
    half a probe plus the edge clearance inside a round film, so the candidates start there.
    """
    from labflow.geometry import DEFAULT_RULES, Pose, check_contact, segment_distance

    rules = DEFAULT_RULES
    reach = max(reach - 0.5 * rules.contact_length, 0.5)
    r = reach * np.sqrt(rng.uniform(0, 1, candidates))
    phi = rng.uniform(0, 2 * np.pi, candidates)
    yaw = rng.uniform(rules.yaw_min_deg, rules.yaw_max_deg, candidates)
    pool = [Pose(float(centre[0] + ri * np.cos(p)), float(centre[1] + ri * np.sin(p)), float(t))
            for ri, p, t in zip(r, phi, yaw, strict=True)]
    pool = [p for p in pool if check_contact(p, region, (), rules)]
    if not pool:
        return []
    ends = np.array([p.endpoints(rules.contact_length) for p in pool])  # (n, 2, 2)
    gap = np.full(len(pool), np.inf)  # from each candidate to the nearest chosen contact
    chosen = [pool[0]]
    while len(chosen) < k:
        a, b = chosen[-1].endpoints(rules.contact_length)
        gap = np.minimum(gap, segment_distance(ends[:, 0], ends[:, 1], a, b))
        best = int(np.argmax(gap))
        if not check_contact(pool[best], region, chosen, rules):
            break  # the farthest candidate is too close: nothing else fits
        chosen.append(pool[best])
    return chosen


def simulated_slide(seed: int, k: int, noise: float, **layout: Any
                    ) -> tuple[Any, list[Any], list[Any]]:
    """A slide (``layout``: other ``SlideConfig`` fields), its films with their exact outlines,
    and one measurement per contact."""
    from labflow.protocols import Measurement
    from labflow_sim.slide import Slide

    slide = Slide.generate(seed=seed, **layout)
    rng = np.random.default_rng([seed, 12])
    films, measurements = [], []
    for truth in slide.films:
        film = truth.to_film()
        films.append(film)
        poses = spread_poses(film.region, truth.center, truth.outline.r_max, k, rng)
        for i, pose in enumerate(poses):
            g = float(slide.conductance_along(*pose.endpoints(4.5))[1])
            g *= float(np.exp(rng.normal(0.0, noise)))
            measurements.append(Measurement(film.id, i, pose, "measured", True,
                                            fields={"g_ph_S": g}))
    return slide, films, measurements


def _pct(hits: int, n: int) -> str:
    if not n:
        return "-"
    pct = 100 * hits / n
    return f"{pct:.1f}% ({hits}/{n})" if pct < 10 else f"{pct:.0f}% ({hits}/{n})"


def run(args: argparse.Namespace) -> int:
    """``labflow bench maps``: print the table."""
    from labflow.errors import UsageError
    from labflow.tables import format_table
    from labflow_maps.analyser import FilmMaps
    from labflow_maps.rates import flag_rates

    if args.slides < 1 or args.k < 1 or not 0 <= args.noise < 1:
        raise UsageError("--slides and --k must be >= 1 and --noise in [0, 1)")
    keys = ("defect", "detected", "crossed", "detected_crossed", "marked",
            "detected_marked", "clean", "false_alarms")
    totals = {name: dict.fromkeys(keys, 0) for name, _ in VARIANTS}
    analysers = {name: FilmMaps(**params) for name, params in VARIANTS}
    t_draw = t_analyse = 0.0
    contacts = n_films = 0
    for s in range(args.slides):
        t0 = time.perf_counter()
        slide, films, ms = simulated_slide(args.seed + s, args.k, args.noise)
        t_draw += time.perf_counter() - t0
        contacts += len(ms)
        n_films += len(films)
        for name, analyser in analysers.items():
            t0 = time.perf_counter()
            result = analyser.analyse(films, ms)
            t_analyse += time.perf_counter() - t0
            for key, n in flag_rates(result, slide)["counts"].items():
                totals[name][key] += n
    rows = []
    for name, t in totals.items():
        rows.append((name, _pct(t["detected"], t["defect"]),
                     _pct(t["detected_crossed"], t["crossed"]),
                     _pct(t["detected_marked"], t["marked"]),
                     _pct(t["false_alarms"], t["clean"])))
    print(f"{args.slides} simulated slides (seeds {args.seed}..{args.seed + args.slides - 1}),"
          f" {n_films} films, {contacts} contacts (k = {args.k}), noise {args.noise:g}")
    print(f"drawing slides and contacts {t_draw:.1f} s; analysis (maps included) "
          f"{1e3 * t_analyse / (args.slides * len(VARIANTS)):.0f} ms per slide")
    print(format_table(("rule", "detected: all defect films", "crossed by a contact",
                        "contact lost >= 25%", "false alarms: clean films"), rows))
    return 0
