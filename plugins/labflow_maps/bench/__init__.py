"""labflow_maps's benchmark, ``labflow bench maps`` (docs/benchmarks.md, docs/analysis.md).

This entry holds the benchmark's name, help and arguments; its code imports only when it runs:
``modes`` picks ``flags`` (simulated slides, spread contacts reading the truth, the flag's
rates) by default, or ``pipeline`` (real simulated runs, adaptive contacts on and off, judged
by ``judge``) with ``--pipeline``.
"""

from __future__ import annotations

import argparse


class MapsBench:
    help = "non-uniformity flag and maps on simulated slides: detection, false alarms, map error"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--pipeline", action="store_true",
                            help="run the simulated pipeline (adaptive contacts on and off) "
                            "instead of sampling the truth")
        parser.add_argument("--slides", type=int, default=None,
                            help="simulated slides of 35 films (default 20; 4 with --pipeline)")
        parser.add_argument("--seed", type=int, default=None,
                            help="first slide's seed (default 1000; held-out 3000 with "
                            "--pipeline)")
        parser.add_argument("--k", type=int, default=3, help="contacts per film (sampled)")
        parser.add_argument("--noise", type=float, default=0.003,
                            help="relative measurement noise (lognormal sigma; sampled)")
        parser.add_argument("--arm", choices=("both", "fixed", "adaptive"), default="both",
                            help="which arms to run (--pipeline)")
        parser.add_argument("--policy", default="disagreement",
                            help="the adaptive arm's contact policy (--pipeline)")
        parser.add_argument("--max-extra", type=int, default=3,
                            help="the adaptive arm's extra contacts per film, at most")
        parser.add_argument("--recipe", help="campaign recipe to run (--pipeline; default "
                            "recipes/photoconductivity-campaign.yaml)")
        parser.add_argument("--json", help="write the figures here (--pipeline)")
        parser.add_argument("--keep", help="keep the runs in this new folder (--pipeline)")
        parser.add_argument("--judge", metavar="DIR",
                            help="judge the runs an earlier --keep kept in DIR again, with "
                            "today's analyser, instead of running (--pipeline)")
        parser.add_argument("--map-model", choices=("gaussian", "line-gp"),
                            help="map the films with this model instead of the recipe's "
                            "film-maps setting (--pipeline)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_maps.bench.modes import run

        return run(args)


def benchmarks() -> dict[str, MapsBench]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"maps": MapsBench()}
