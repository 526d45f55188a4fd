"""One planner in two source trees, side by side on the same slides: time per path and gap.

    git worktree add /tmp/planner-base fcd58d3
    python plugins/labflow_planners/bench/versus.py --base /tmp/planner-base

Each tree gets a worker process (``PYTHONPATH`` = the tree and its ``plugins``) that builds the
cost matrix from the poses and plans it, timed together on one thread: what the plan stage
does per slide. The workers take the graphs in turn (base first, then head, then head first),
so both see the same load on a shared machine. A worker's first path is reported apart: it
pays the import of fast-tsp and numpy's first calls, as a real run does once per process.
"solver" is the time inside ``fast_tsp.find_tour``; "rest" is all else (the matrix, the checks,
the scaling and the greedy path).

Gaps are to the proven optimum (the MILP of :mod:`labflow_planners.exact`), cached in
``--optima`` so that a re-run only times; ``optima.json`` beside this file holds those of the
default 115 grid and 20 scattered slides of 35 x 3.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HEAD = Path(__file__).resolve().parents[3]
OPTIMA = Path(__file__).with_name("optima.json")  # the 35 x 3 slides' proven optima (mm)


def worker(planner_name: str, params: dict[str, Any]) -> None:
    """Serve ``poses -> timings and order`` over stdin/stdout, one JSON line each way."""
    import numpy as np

    from labflow_planners.command import make_planner
    from labflow_planners.costs import CostModel

    model, planner = CostModel("mm"), make_planner(planner_name, params)
    t0 = time.perf_counter()
    solver = _time_fast_tsp()  # imports fast-tsp, which a plan would otherwise do first
    print(json.dumps({"import_s": time.perf_counter() - t0}), flush=True)
    for line in sys.stdin:
        poses = np.array(json.loads(line), float)
        solver["s"] = 0.0
        t0 = time.perf_counter()
        cost = model.matrix(poses)
        t1 = time.perf_counter()
        order = planner.plan(cost)
        t2 = time.perf_counter()
        reply = {"matrix_s": t1 - t0, "plan_s": t2 - t1, "solver_s": solver["s"],
                 "order": [int(v) for v in order]}
        print(json.dumps(reply), flush=True)


def _time_fast_tsp() -> dict[str, float]:
    """Wrap ``fast_tsp.find_tour`` to add up its seconds: the solver's share of a plan."""
    import fast_tsp

    spent, find_tour = {"s": 0.0}, fast_tsp.find_tour

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return find_tour(*args, **kwargs)
        finally:
            spent["s"] += time.perf_counter() - t0

    fast_tsp.find_tour = timed
    return spent


class Tree:
    """A worker process running the planner from one source tree."""

    def __init__(self, name: str, root: Path, planner: str, params: dict[str, Any]) -> None:
        if not (root / "plugins" / "labflow_planners").is_dir():
            raise SystemExit(f"{root}: not a labflow tree (no plugins/labflow_planners)")
        self.name, self.root = name, root
        env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{root / 'plugins'}"}
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", "--planner", planner,
             "--params", json.dumps(params)],
            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.import_s = self._read()["import_s"]
        self.results: list[dict[str, Any]] = []

    def _read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"{self.name} worker ({self.root}) exited; see its error above")
        return json.loads(line)

    def plan(self, poses: list[list[float]]) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(poses) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait()


def slides(grid: int, scattered: int, films: int, k: int) -> dict[str, Any]:
    """The benchmark's generated slides by key, e.g. ``grid-0-35x3``, seeded 0, 1, ..."""
    from labflow_planners.layouts import make_graph

    return {f"{layout}-{seed}-{films}x{k}": make_graph(seed, films, k, layout)
            for layout, count in (("grid", grid), ("scattered", scattered))
            for seed in range(count)}


def optima(graphs: dict[str, Any], cache: Path | None, milp_s: float) -> dict[str, float | None]:
    """Proven optimum per graph key (None where the MILP ran out of time), cached in a file
    with a digest of each graph's poses, so that a changed generator is solved afresh.
    Without a cache file, the shipped one is read and nothing is written."""
    from labflow_planners.costs import CostModel
    from labflow_planners.exact import solve_open_path

    source = cache or OPTIMA
    known = json.loads(source.read_text()) if source.exists() else {}
    digests = {key: hashlib.sha256(g.poses.tobytes()).hexdigest()[:16]
               for key, g in graphs.items()}
    fresh = {key: known[key]["length"] for key in graphs
             if known.get(key, {}).get("poses") == digests[key]}
    missing = [key for key in graphs if key not in fresh]
    if milp_s <= 0:  # no MILP: gaps are to the better of the two trees' paths
        return {key: fresh.get(key) for key in graphs}
    for i, key in enumerate(missing):
        result = solve_open_path(CostModel("mm").matrix(graphs[key].poses), milp_s)
        fresh[key] = result.length if result.order is not None else None
        known[key] = {"length": fresh[key], "poses": digests[key]}
        print(f"optimum {i + 1}/{len(missing)}: {key} {fresh[key]}", file=sys.stderr)
    if cache and missing:
        cache.write_text(json.dumps(known, indent=1) + "\n")
    return fresh


def summary(tree: Tree, lengths: list[float], best: list[float], target_ms: float
            ) -> list[str]:
    import numpy as np

    first, rest = tree.results[0], tree.results[1:]

    def ms(part: str) -> np.ndarray:
        return np.array([r[part] for r in rest]) * 1000

    total, solver = ms("matrix_s") + ms("plan_s"), ms("solver_s")
    others = total - solver
    gaps = (np.array(lengths) / np.array(best) - 1) * 100
    first_ms = (tree.import_s + first["matrix_s"] + first["plan_s"]) * 1000
    return [tree.name, f"{first_ms:.1f}",
            f"{np.median(total):.1f}", f"{np.percentile(total, 95):.1f}", f"{total.max():.1f}",
            f"{int((total > target_ms).sum())}",
            f"{np.median(solver):.1f}", f"{np.median(others):.1f} / {others.max():.1f}",
            f"{np.median(gaps):.4f}", f"{np.percentile(gaps, 95):.4f}", f"{gaps.max():.4f}",
            f"{int((gaps < 1e-6).sum())}/{len(gaps)}"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", type=Path, help="the other tree (e.g. a git worktree)")
    parser.add_argument("--head", type=Path, default=HEAD, help="default: this file's tree")
    parser.add_argument("--planner", default="tsp")
    parser.add_argument("--params", default="{}", help="planner parameters as JSON")
    parser.add_argument("--head-params", help="the head's own parameters (default: --params)")
    parser.add_argument("--graphs", type=int, default=115, help="grid slides (default 115)")
    parser.add_argument("--scattered", type=int, default=20, help="scattered (default 20)")
    parser.add_argument("--films", type=int, default=35)
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3, help="plans per graph and tree")
    parser.add_argument("--target-ms", type=float, default=30.0,
                        help="count the paths slower than this (default 30)")
    parser.add_argument("--optima", type=Path,
                        help="JSON cache of proven optima, read and updated (default: only "
                        "read the one shipped here)")
    parser.add_argument("--milp-s", type=float, default=120.0,
                        help="MILP limit per graph; 0: none, gaps to the better tree's path")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.planner, json.loads(args.params))
        return 0
    if args.base is None:
        parser.error("--base is required")

    import numpy as np

    from labflow.tables import format_table
    from labflow_planners.costs import CostModel, path_length
    graphs = slides(args.graphs, args.scattered, args.films, args.k)
    opt = optima(graphs, args.optima, args.milp_s)
    params = json.loads(args.params)
    head_params = json.loads(args.head_params) if args.head_params else params
    trees = [Tree("base", args.base.resolve(), args.planner, params),
             Tree("head", args.head.resolve(), args.planner, head_params)]
    lengths: dict[str, list[float]] = {t.name: [] for t in trees}
    best: list[float] = []
    load_before, started = os.getloadavg(), time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for r in range(args.repeats):
        for i, (key, graph) in enumerate(graphs.items()):
            cost = CostModel("mm").matrix(graph.poses)
            turn = trees if (i + r) % 2 == 0 else trees[::-1]
            for tree in turn:
                result = tree.plan(graph.poses.tolist())
                tree.results.append(result)
                lengths[tree.name].append(path_length(cost, result["order"]))
            found = min(lengths[t.name][-1] for t in trees)
            best.append(opt[key] if opt[key] is not None else found)
    for tree in trees:
        tree.close()

    proven = sum(v is not None for v in opt.values())
    print(f"{args.planner}: {len(graphs)} graphs of {args.films} x {args.k} "
          f"({args.graphs} grid, {args.scattered} scattered) x {args.repeats} repeats; "
          f"optimum proven on {proven}/{len(graphs)}")
    print(f"machine: {_cpu()}, {os.cpu_count()} cores; {started}; load average "
          f"{load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    print(format_table(
        ("tree", "first ms", "median ms", "p95 ms", "max ms", f"> {args.target_ms:g} ms",
         "solver median",
         "rest median / max", "median gap %", "p95 gap %", "max gap %", "exact"),
        [summary(t, lengths[t.name], best, args.target_ms) for t in trees]))
    totals = {t.name: np.array([x["matrix_s"] + x["plan_s"] for x in t.results[1:]])
              for t in trees}
    ratios = [f"{name} {fn(totals['head']) / fn(totals['base']):.2f}"
              for name, fn in (("median", np.median), ("p95", lambda a: np.percentile(a, 95)),
                               ("max", np.max))]
    print("head / base, ms per path (matrix + plan): " + ", ".join(ratios))
    return 0


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())
