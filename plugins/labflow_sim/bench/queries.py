"""``labflow bench sim``: what the simulator's queries and renders cost."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable


def _per_call(fn: Callable[[], object], calls: int) -> float:
    """Seconds per call, the best of three batches (shared machines are noisy)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def run(args: argparse.Namespace) -> int:
    """``labflow bench sim``: print the table."""
    import numpy as np

    from labflow.errors import UsageError
    from labflow.tables import format_table
    from labflow_sim.render import SimCamera
    from labflow_sim.slide import Slide

    if args.calls < 1:
        raise UsageError(f"--calls must be >= 1, not {args.calls}")
    n = args.calls
    t0 = time.perf_counter()
    slide = Slide.generate(seed=args.seed)
    t_gen = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    film = slide.films[len(slide.films) // 2]
    a, b = film.center - [2.25, 0.0], film.center + [2.25, 0.0]
    # 1000 random probe lines over the slide, 4.5 mm long, any yaw in [0, 44] deg.
    mids = film.center + rng.uniform(-30, 30, (1000, 2))
    yaw = np.radians(rng.uniform(0, 44, 1000))
    half = 2.25 * np.column_stack([np.cos(yaw), np.sin(yaw)])
    pa, pb = mids - half, mids + half
    pts = rng.uniform([20, 15], [100, 75], (1000, 2))

    rows = [
        ("generate slide (35 films)", 1, t_gen * 1e3, "ms"),
        ("conductance_along, one line", n, _per_call(lambda: slide._conductance(a, b),
                                                     n) * 1e6, "us"),
        ("conductance_along, the same line again", n,
         _per_call(lambda: slide.conductance_along(a, b), n) * 1e6, "us"),
        ("conductance_along, 1000 lines / line", 3,
         _per_call(lambda: slide.conductance_along(pa, pb), 3) * 1e6 / 1000, "us"),
        ("surface_z, one point", n, _per_call(lambda: slide.surface_z(60.0, 45.0), n) * 1e6,
         "us"),
        ("surface_z, 1000 points / point", 3,
         _per_call(lambda: slide.surface_z(pts[:, 0], pts[:, 1]), 3) * 1e6 / 1000, "us"),
        ("thickness_along, 100 samples", n,
         _per_call(lambda: slide.thickness_along(a, b, 100), n) * 1e6, "us"),
    ]
    t0 = time.perf_counter()
    camera = SimCamera(slide)
    camera.frame()
    t_first = time.perf_counter() - t0
    t_next = _per_call(lambda: camera.frame(seed=2), 1)
    t_labels = _per_call(camera.label_image, 1)
    rows += [
        ("first frame (rays, appearance, render)", 1, t_first * 1e3, "ms"),
        ("next frame (1400 x 900)", 3, t_next * 1e3, "ms"),
        ("label image (truth in the frame)", 3, t_labels * 1e3, "ms"),
    ]
    print(format_table(("operation", "calls", "time", "unit"), rows))
    return 0
