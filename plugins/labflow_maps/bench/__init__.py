"""labflow_maps's benchmark, ``labflow bench maps`` (docs/benchmarks.md).

This entry holds the benchmark's name, help and arguments; its code (``flags``: simulated
slides, spread contacts, the flag's rates) imports only when it runs.
"""

from __future__ import annotations

import argparse


class MapsBench:
    help = "non-uniformity flag on simulated slides: detection and false-alarm rates"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--slides", type=int, default=20, help="simulated slides (35 films)")
        parser.add_argument("--seed", type=int, default=1000, help="first slide's seed")
        parser.add_argument("--k", type=int, default=3, help="contacts per film")
        parser.add_argument("--noise", type=float, default=0.003,
                            help="relative measurement noise (lognormal sigma)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_maps.bench.flags import run

        return run(args)


def benchmarks() -> dict[str, MapsBench]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"maps": MapsBench()}
