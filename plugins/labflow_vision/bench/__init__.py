"""labflow_vision's benchmark, ``labflow bench vision`` (docs/benchmarks.md).

This entry holds the benchmark's name, help and arguments; its code (``truth``: calibration,
segmentation, crops and layout scored against the simulator's truth) imports only when it
runs.
"""

from __future__ import annotations

import argparse


class VisionBenchmark:
    help = "segmentation, crops, layout and calibration against the simulator's truth"

    def configure(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--seeds", type=int, default=3, help="slides per layout (default 3)")
        p.add_argument("--pair-seeds", type=int, default=24,
                       help="calibration point-pair draws (default 24)")
        p.add_argument("--views", type=int, default=12, help="checkerboard views (default 12)")
        p.add_argument("--random-looks", type=int, default=2,
                       help="random looks per slide, besides the default and a preset (2)")
        p.add_argument("--sweep", type=int, default=20,
                       help="further random looks of one dense 6x8 slide (default 20)")
        p.add_argument("--repeats", type=int, default=3, help="timing repeats per frame")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_vision.bench.truth import run

        return run(args)


def benchmarks() -> dict[str, VisionBenchmark]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"vision": VisionBenchmark()}
