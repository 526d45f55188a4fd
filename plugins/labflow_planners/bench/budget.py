"""fast-tsp's path quality on the 35 x 3 slides by the CPU time each call got.

    python plugins/labflow_planners/bench/budget.py --budgets-ms 5,10,15,20,30,45 --repeats 2

fast-tsp's budget is wall-clock time, so on a shared machine a call gets only part of it on
the CPU, and how far its local search gets depends on that CPU time alone. Each slide is
solved at each budget (the tour matrix as the ``tsp`` planner builds it) and every call is
binned by the thread CPU time it got: a bin shows what a budget of that many milliseconds
gives on a core of its own. Gaps are to the proven optima in ``optima.json``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

BINS_MS = (0, 1, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 23, 30, 60)


def main(argv: list[str] | None = None) -> int:
    import fast_tsp

    from labflow.tables import format_table
    from labflow_planners.bench.versus import optima, slides
    from labflow_planners.costs import CostModel, path_length
    from labflow_planners.tsp import (
        dummy_constant,
        open_path_from_tour,
        scale_to_uint16,
        with_dummy,
    )

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budgets-ms", default="5,10,15,20,30,45")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    budgets = [float(b) / 1000 for b in args.budgets_ms.split(",")]
    graphs = slides(115, 20, 35, 3)
    best = optima(graphs, None, 0)
    cpu_ms, gaps = [], []
    for _ in range(args.repeats):
        for budget in budgets:
            for key, graph in graphs.items():
                if best[key] is None:
                    continue
                cost = CostModel("mm").matrix(graph.poses)
                scaled, _ = scale_to_uint16(cost)
                matrix = with_dummy(scaled, dummy_constant(scaled))
                t0 = time.thread_time()
                tour = fast_tsp.find_tour(matrix, budget, 1, "auto", True)
                cpu_ms.append((time.thread_time() - t0) * 1000)
                order = open_path_from_tour(tour, matrix.shape[0] - 1)
                length = path_length(cost, order) if order is not None else np.inf
                gaps.append((length / best[key] - 1) * 100)
    cpu, gap = np.array(cpu_ms), np.array(gaps)
    rows = []
    for lo, hi in zip(BINS_MS, BINS_MS[1:], strict=False):
        inside = (cpu >= lo) & (cpu < hi)
        if inside.any():
            g = gap[inside]
            rows.append([f"{lo}-{hi}", int(inside.sum()), f"{(g < 1e-6).mean() * 100:.1f}",
                         f"{np.percentile(g, 95):.3f}", f"{g.max():.3f}", f"{g.mean():.4f}"])
    print(f"fast-tsp on {len(graphs)} slides of 35 x 3, budgets {args.budgets_ms} ms (wall) "
          f"x {args.repeats}; calls binned by the CPU time they got")
    print(format_table(("CPU ms", "calls", "exact %", "p95 gap %", "max gap %", "mean gap %"),
                       rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
