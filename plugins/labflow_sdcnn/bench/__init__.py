"""labflow_sdcnn's benchmark, ``labflow bench poses`` (docs/benchmarks.md).

This entry holds the benchmark's name, help and arguments; its code (``poses``: the pose
predictors side by side on held-out films, torch and OpenCV with them) imports only when it
runs.
"""

from __future__ import annotations

import argparse

DEFAULT_PREDICTORS = ("sdcnn,refine,sdcnn-equal,mse,mae,huber,poisson,wing,berhu,barron,"
                      "random-search")


class PosesBenchmark:
    help = "pose predictors on held-out synthetic films: validity, coverage, speed"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--predictors", default=DEFAULT_PREDICTORS,
                            help=f"comma-separated (default {DEFAULT_PREDICTORS})")
        parser.add_argument("--k", type=int, default=3)
        parser.add_argument("--films", type=int, default=100, help="films per trial")
        parser.add_argument("--trials", type=int, default=1)
        parser.add_argument("--mix", default="held-out",
                            help="held-out, sim-like, or sim-slide (each trial one slide of the "
                            "simulator's film model; --films then caps the slide's 35)")
        parser.add_argument("--slide-preset", default="paper",
                            help="sim-slide's drop sizes: paper (default) or small-drops")
        parser.add_argument("--seed", type=int, default=0, help="first trial's seed offset")
        parser.add_argument("--reference", type=int, default=1000,
                            help="random-search N whose coverage is the reference (0: none)")
        parser.add_argument("--all-k", action="store_true",
                            help="also the all-k-valid rate for k = 1..6 (first predictor)")
        parser.add_argument("--threads", type=int, default=2)
        parser.add_argument("--repeats", type=int, default=2,
                            help="timed predict calls per predictor and trial, best kept")
        parser.add_argument("--timing", default="",
                            help="predictors only timed, on a few films (e.g. sdcnn-paper)")
        parser.add_argument("--timing-films", type=int, default=4,
                            help="films each --timing predictor is timed on (default 4)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_sdcnn.bench.poses import run

        return run(args)


def benchmarks() -> dict[str, PosesBenchmark]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"poses": PosesBenchmark()}
