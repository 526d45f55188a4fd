"""``labflow bench planners``: the paper's side-by-side comparison, the default, and time.

Four tables, every planner on the same generated graphs in one run:

1. 35 films x 3 poses on jittered grid slides (the paper's 115 graphs), in mm;
2. the same films scattered at random over the slide;
3. scaling to 96 x 3 and 384 x 3 for the fast planners;
4. planning on modelled travel time against the millimetre-optimal tour.

Gaps are to the best-known length per graph: the proven optimum from the MILP in
:mod:`labflow_planners.exact` where it finishes in time, else the best of long fast-tsp and
OR-Tools runs (and of every planner's own result, so a gap is never negative).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from labflow.errors import UsageError
from labflow.tables import format_table
from labflow_planners.command import cost_model, make_planner
from labflow_planners.costs import CostModel, path_length
from labflow_planners.layouts import make_graph

FAST_PLANNERS = ("nearest", "noisy-dijkstra", "christofides", "tsp")
STOCHASTIC = ("noisy-dijkstra", "genetic")


@dataclass
class BestKnown:
    """Per-graph best-known lengths and orders, and how many were proven optimal."""

    lengths: list[float] = field(default_factory=list)
    orders: list[list[int]] = field(default_factory=list)
    proven: int = 0


@dataclass
class Runs:
    """One planner's lengths and times over a set of graphs."""

    lengths: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    orders: list[list[int]] = field(default_factory=list)


def best_known(cost: np.ndarray, mode: str, milp_s: float, search_s: float
               ) -> tuple[list[int], bool]:
    """A best-known order for one graph and whether it is a proven optimum."""
    from labflow_planners.exact import search_open_path, solve_open_path

    if mode == "milp":
        exact = solve_open_path(cost, milp_s)
        if exact.order is not None:
            return exact.order, True
    return search_open_path(cost, search_s), False


def run_planners(costs: Sequence[np.ndarray], names: Sequence[str],
                 factory: Callable[[str, int], object]) -> dict[str, Runs]:
    """Each planner on each cost matrix, timed per path on this one thread."""
    runs = {name: Runs() for name in names}
    for g, cost in enumerate(costs):
        for name in names:
            planner = factory(name, g)
            t0 = time.perf_counter()
            order = planner.plan(cost)
            runs[name].seconds.append(time.perf_counter() - t0)
            runs[name].lengths.append(path_length(cost, order))
            runs[name].orders.append(order)
    return runs


def best_for(costs: Sequence[np.ndarray], runs: dict[str, Runs], args: argparse.Namespace,
             mode: str) -> BestKnown:
    best = BestKnown()
    for g, cost in enumerate(costs):
        order, proven = best_known(cost, mode, args.milp_s, args.search_s)
        candidates = [order] + [r.orders[g] for r in runs.values()]
        order = min(candidates, key=lambda o: path_length(cost, o))
        best.orders.append(order)
        best.lengths.append(path_length(cost, order))
        best.proven += proven
    return best


def summary_rows(runs: dict[str, Runs], best: BestKnown, unit: str = "") -> list[list]:
    rows = []
    ref = np.array(best.lengths)
    for name, r in runs.items():
        lengths = np.array(r.lengths)
        gaps = (lengths / ref - 1.0) * 100.0
        rows.append([name, np.median(lengths), np.var(lengths), np.percentile(lengths, 95),
                     f"{np.median(gaps):.4f}", f"{np.percentile(gaps, 95):.4f}",
                     f"{gaps.max():.4f}", f"{np.median(r.seconds) * 1000:.1f}"])
    rows.append(["best-known", np.median(ref), np.var(ref), np.percentile(ref, 95),
                 "", "", "", ""])
    return rows


HEADER = ("planner", "median", "variance", "p95", "median gap %", "p95 gap %", "max gap %",
          "ms/path")


def run(args: argparse.Namespace) -> int:
    """``labflow bench planners``: print the tables (and the JSON)."""
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    for name in names:
        make_planner(name)  # fail on a typo before minutes of work
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--sizes expects film counts like 96,384, got '{args.sizes}'"
                         ) from None
    if args.graphs < 1 or args.films < 1 or args.k < 1:
        raise UsageError("--graphs, --films and --k must be at least 1")
    args.metric = "mm"
    mm = cost_model(args)
    report: dict[str, object] = {"args": {k: v for k, v in vars(args).items()
                                          if isinstance(v, int | float | str | None)}}

    def factory(name: str, g: int) -> object:
        params: dict[str, object] = {}
        if name in STOCHASTIC:
            params["seed"] = args.seed + g
            if args.generations:
                params["generations"] = args.generations
        return make_planner(name, params)

    layouts = [("grid", args.graphs), ("scattered", args.scattered)]
    grid: tuple[list, BestKnown] | None = None
    for layout, count in layouts:
        if count < 1:
            continue
        graphs = [make_graph(args.seed + i, args.films, args.k, layout)
                  for i in range(count)]
        costs = [mm.matrix(g.poses) for g in graphs]
        runs = run_planners(costs, names, factory)
        best = best_for(costs, runs, args, args.best)
        title = (f"{layout}: {count} graphs of {args.films} films x {args.k} poses, "
                 f"path length in mm; best-known proven optimal on {best.proven}/{count}")
        print(title)
        print(format_table(HEADER, summary_rows(runs, best)))
        print()
        report[layout] = _dump(runs, best)
        if layout == "grid":
            grid = (graphs, best)
            _paper_claims(runs, report)

    if sizes:
        _scaling(args, sizes, names, factory, mm, report)
    if not args.no_time and grid is not None:
        _time_metric(args, *grid, names, factory, report)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=1)
    return 0


def _paper_claims(runs: dict[str, Runs], report: dict) -> None:
    med = {n: float(np.median(r.lengths)) for n, r in runs.items()}
    var = {n: float(np.var(r.lengths)) for n, r in runs.items()}
    lines = []
    if {"nearest", "noisy-dijkstra"} <= med.keys():
        cut = (1 - med["noisy-dijkstra"] / med["nearest"]) * 100
        lines.append(f"noisy-dijkstra median is {cut:.1f}% shorter than nearest "
                     "(paper: 5.0%)")
    if {"genetic", "noisy-dijkstra"} <= med.keys():
        over = (med["genetic"] / med["noisy-dijkstra"] - 1) * 100
        lines.append(f"genetic median is {over:.1f}% longer than noisy-dijkstra "
                     "(paper: 47.3%)")
    if {"christofides", "noisy-dijkstra"} <= var.keys():
        ratio = var["christofides"] / var["noisy-dijkstra"]
        lines.append(f"christofides variance is {ratio:.2f}x noisy-dijkstra's "
                     "(paper: 6.29x)")
    if {"tsp", "noisy-dijkstra"} <= med.keys():
        cut = (1 - med["tsp"] / med["noisy-dijkstra"]) * 100
        lines.append(f"tsp median is {cut:.1f}% shorter than noisy-dijkstra")
    for line in lines:
        print(line)
    if lines:
        print()
    report["claims"] = lines


def _scaling(args: argparse.Namespace, sizes: list[int], names: list[str],
             factory: Callable[[str, int], object], mm: CostModel, report: dict) -> None:
    fast = [n for n in names if n in FAST_PLANNERS]
    rows = []
    for films in sizes:
        graphs = [make_graph(args.seed + 10_000 + i, films, args.k)
                  for i in range(args.size_graphs)]
        costs = [mm.matrix(g.poses) for g in graphs]
        runs = run_planners(costs, fast, factory)
        # Above a few hundred nodes the MILP does not finish in useful time.
        mode = args.best if films * args.k <= 300 else "search"
        best = best_for(costs, runs, args, mode)
        for row in summary_rows(runs, best)[:-1]:
            rows.append([f"{films}x{args.k}", *row[:2], *row[4:]])
        rows.append([f"{films}x{args.k}", f"best-known ({best.proven} proven)",
                     float(np.median(best.lengths)), "", "", "", ""])
        report[f"scaling_{films}"] = _dump(runs, best)
    print(f"scaling: {args.size_graphs} grid graphs per size, path length in mm")
    print(format_table(("size", "planner", "median", "median gap %", "p95 gap %",
                        "max gap %", "ms/path"), rows))
    print()


def _time_metric(args: argparse.Namespace, graphs: list, mm_best: BestKnown,
                 names: list[str], factory: Callable[[str, int], object],
                 report: dict) -> None:
    """Plan each grid slide on seconds; compare its travel time with the mm-optimal tour's."""
    args.metric = "time"
    timed = cost_model(args)
    costs = [timed.matrix(g.poses) for g in graphs]
    runs = run_planners(costs, [n for n in ("tsp", "noisy-dijkstra") if n in names], factory)
    best = best_for(costs, runs, args, args.best)
    mm_tour_s = np.array([path_length(c, o) for c, o in zip(costs, mm_best.orders,
                                                             strict=True)])
    ref = np.array(best.lengths)

    def row(name: str, travel: Sequence[float], seconds: Sequence[float] | None) -> list:
        t = np.array(travel)
        saved, gaps = (1 - t / mm_tour_s) * 100, (t / ref - 1) * 100
        ms = f"{np.median(seconds) * 1000:.1f}" if seconds else ""
        return [name, np.median(t), f"{np.median(saved):.1f}", f"{np.percentile(saved, 5):.1f}",
                f"{np.median(gaps):.4f}", f"{gaps.max():.4f}", ms]

    rows = [row(n, r.lengths, r.seconds) for n, r in runs.items()]
    rows.append(row("best-known", best.lengths, None))
    rows.append(row("mm-optimal tour", mm_tour_s.tolist(), None))
    m = timed.motion
    pivot = f", pivot arm {timed.pivot.r0:g} mm" if timed.pivot else ""
    print(f"time metric: {len(graphs)} grid graphs, travel time in s (XY {m.xy.speed:g} mm/s "
          f"{m.xy.accel:g} mm/s^2, yaw {m.yaw.speed:g} deg/s {m.yaw.accel:g} deg/s^2{pivot}); "
          f"best-known proven on {best.proven}/{len(graphs)}")
    print(format_table(("planned on time", "median s", "median saved %", "p5 saved %",
                        "median gap %", "max gap %", "ms/path"), rows))
    report["time"] = {**_dump(runs, best), "mm_optimal_s": mm_tour_s.tolist()}


def _dump(runs: dict[str, Runs], best: BestKnown) -> dict:
    return {"best": best.lengths, "proven": best.proven,
            **{n: {"lengths": r.lengths, "seconds": r.seconds} for n, r in runs.items()}}
