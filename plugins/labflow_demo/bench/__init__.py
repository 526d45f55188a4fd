"""labflow_demo's benchmark, ``labflow bench engine`` (docs/benchmarks.md).

This entry holds the benchmark's name, help and arguments; its timed code (``engine``)
imports only when it runs.
"""

from __future__ import annotations

import argparse


class EngineBench:
    help = "engine overhead per measurement, and store commit cost (NORMAL vs FULL)"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--measurements",
            type=int,
            default=2000,
            help="measurements per timed run (a multiple of 100)",
        )

    def run(self, args: argparse.Namespace) -> int:
        from labflow_demo.bench.engine import run

        return run(args)


def benchmarks() -> dict[str, EngineBench]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"engine": EngineBench()}
