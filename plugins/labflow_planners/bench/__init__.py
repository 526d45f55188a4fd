"""labflow_planners's benchmark, ``labflow bench planners`` (docs/benchmarks.md).

This entry holds the benchmark's name, help and arguments; its code (``compare``: the
planners side by side on generated slides) imports only when it runs.
"""

from __future__ import annotations

import argparse

PAPER_PLANNERS = ("nearest", "noisy-dijkstra", "christofides", "genetic", "astar", "tsp")


class PlannerBench:
    help = "compare the planners on generated slides: length, gap to best-known, time"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        from labflow_planners.command import add_motion_options  # `labflow plan` loads it too

        parser.add_argument("--graphs", type=int, default=115, help="grid slides (default 115)")
        parser.add_argument("--scattered", type=int, default=20,
                            help="scattered layouts (default 20)")
        parser.add_argument("--films", type=int, default=35, help="films per slide (default 35)")
        parser.add_argument("--k", type=int, default=3, help="poses per film (default 3)")
        parser.add_argument("--sizes", default="96,384",
                            help="film counts for the scaling table, comma-separated ('' none)")
        parser.add_argument("--size-graphs", type=int, default=3,
                            help="graphs per scaling size (default 3)")
        parser.add_argument("--planners", default=",".join(PAPER_PLANNERS))
        parser.add_argument("--generations", type=int, default=None,
                            help="override noisy-dijkstra's and genetic's 1,000 generations")
        parser.add_argument("--best", choices=("milp", "search"), default="milp",
                            help="best-known from the exact MILP (default) or searches only")
        parser.add_argument("--milp-s", type=float, default=120.0,
                            help="MILP time limit per graph before falling back (default 120)")
        parser.add_argument("--search-s", type=float, default=10.0,
                            help="seconds for each long fast-tsp / OR-Tools run (default 10)")
        parser.add_argument("--no-time", action="store_true", help="skip the time-metric table")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
        add_motion_options(parser, metric=False)

    def run(self, args: argparse.Namespace) -> int:
        from labflow_planners.bench.compare import run

        return run(args)


def benchmarks() -> dict[str, PlannerBench]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"planners": PlannerBench()}
