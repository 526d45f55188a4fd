"""Which ``labflow bench maps`` runs: sampled truth (``flags``) or the pipeline (``pipeline``,
with ``--pipeline``), each with its own default slides and first seed."""

from __future__ import annotations

import argparse

SAMPLED = (20, 1000)  # slides, first seed: the flag's tuning seeds
PIPELINE = (4, 3000)  # held out: no tuning used them


def run(args: argparse.Namespace) -> int:
    pipeline = bool(getattr(args, "pipeline", False))
    slides, seed = PIPELINE if pipeline else SAMPLED
    args.slides = slides if args.slides is None else args.slides
    args.seed = seed if args.seed is None else args.seed
    if pipeline:
        from labflow_maps.bench.pipeline import run as run_pipeline

        return run_pipeline(args)
    from labflow_maps.bench.flags import run as run_sampled

    return run_sampled(args)
