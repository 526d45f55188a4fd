"""labflow_sim's benchmarks, ``labflow bench sim`` and ``labflow bench sim-wire``
(docs/benchmarks.md).

This entry holds each benchmark's name, help and arguments; the timed code (``queries``: the
slide model and the camera; ``wire``: the wire simulators) imports only when one runs.
"""

from __future__ import annotations

import argparse


class SimBenchmark:
    help = "time the slide model's queries and the camera's renders"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--calls", type=int, default=500, help="calls per timed query")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_sim.bench.queries import run

        return run(args)


class WireBenchmark:
    help = "time the wire simulators: round trips, a 40-point sweep, whole simulated contacts"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--contacts", type=int, default=5, help="simulated contacts")
        parser.add_argument("--calls", type=int, default=200, help="round trips per timing")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_sim.bench.wire import run

        return run(args)


def benchmarks() -> dict[str, SimBenchmark | WireBenchmark]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"sim": SimBenchmark(), "sim-wire": WireBenchmark()}
