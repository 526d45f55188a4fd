"""``labflow bench poses``: pose predictors side by side on held-out synthetic films.

Each trial is a fresh set of held-out films (other seeds than training, a different outline
mix). Every predictor runs on the same films in the same process; figures are the median over
trials, with the range in brackets when there is more than one. Predictors named in
``--timing`` (the full-width ``sdcnn-paper``, with random weights) are only timed, on a few
films. When the SDCNN and the supervised baselines are all there, the paper's claimed gains in
valid poses are printed beside the measured ones.
"""

from __future__ import annotations

import argparse
import os
import statistics
import warnings

import numpy as np

SDCNNS = ("sdcnn", "sdcnn-equal")  # the self-supervised networks set against the baselines


def _fmt(values: list[float], digits: int = 3) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:.{digits}f}"
    return f"{med:.{digits}f} [{min(values):.{digits}f}-{max(values):.{digits}f}]"


SIM_SLIDE = "sim-slide"  # --mix: each trial is one slide from the simulator's film model


def sim_slide_masks(seed: int, mm_per_px: float = 0.117, size: int = 200,
                    preset: str = "paper") -> list[np.ndarray]:
    """The films of one simulated slide (``labflow_sim``, seed ``seed``, drop-size ``preset``),
    each as a binary ``size`` x ``size`` crop at ``mm_per_px`` centred on the film, as the
    segmenter makes."""
    import cv2

    from labflow_sim.slide import Slide, SlideConfig

    fine = 4  # rasterised 4x finer and averaged: a pixel is in when half of it is
    masks = []
    for film in Slide.generate(SlideConfig(seed=seed, preset=preset)).films:
        px = (np.asarray(film.outline.vertices) - film.center) / mm_per_px + size / 2
        canvas = np.zeros((size * fine, size * fine), np.float32)
        fine_px = px * fine - 0.5  # OpenCV's integer coordinates are pixel centres
        cv2.fillPoly(canvas, [np.round(fine_px * 16).astype(np.int32)], 1.0, cv2.LINE_8,
                     shift=4)
        cover = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)
        masks.append(cover >= 0.5)
    return masks


def run(args: argparse.Namespace) -> int:
    """``labflow bench poses``: print the tables."""
    from labflow_sdcnn.predictors import PoseWarning

    # Films too small for k contacts are expected here; their warnings would drown the table.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PoseWarning)
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import torch

    from labflow.errors import UsageError
    from labflow.geometry import MaskRegion
    from labflow.tables import format_table
    from labflow_sdcnn.commands import make_predictor
    from labflow_sdcnn.metrics import evaluate, time_per_film
    from labflow_sdcnn.network import parameter_count
    from labflow_sdcnn.shapes import HELD_OUT_SEED, MIXES

    if args.mix != SIM_SLIDE and (args.mix not in MIXES or args.mix == "train"):
        raise UsageError(f"--mix must be held-out, sim-like or {SIM_SLIDE}, got '{args.mix}'")
    from labflow_sim.films import DROP_DIAMETERS_MM

    if args.slide_preset not in DROP_DIAMETERS_MM:
        raise UsageError(f"--slide-preset must be one of {', '.join(DROP_DIAMETERS_MM)}, "
                         f"got '{args.slide_preset}'")
    if min(args.films, args.trials, args.k, args.threads, args.timing_films,
           args.repeats) < 1:
        raise UsageError("--films, --trials, --k, --threads, --repeats and --timing-films "
                         "must be >= 1")
    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.predictors.split(",") if n.strip()]
    timed_only = [n.strip() for n in args.timing.split(",") if n.strip()]
    if not names:
        raise UsageError("--predictors names none")
    predictors = {n: make_predictor(n) for n in names}
    reference = make_predictor("random-search", n=args.reference) if args.reference else None
    from labflow_sdcnn.shapes import make_films

    stats: dict[str, dict[str, list[float]]] = {n: {} for n in names}
    ref_cov: list[float] = []
    all_k: dict[int, list[tuple[float, float]]] = {}
    def trial_masks(seed: int, n: int) -> list[np.ndarray]:
        if args.mix == SIM_SLIDE:
            return sim_slide_masks(seed, preset=args.slide_preset)[:n]
        return [f.mask for f in make_films(MIXES[args.mix], n, seed)]

    timing_masks = trial_masks(HELD_OUT_SEED + args.seed, args.timing_films)
    timing = {}
    for n in timed_only:
        pred = make_predictor(n)
        pred.predict(timing_masks[:1], args.k)  # warm-up: first-call allocations
        timing[n] = (time_per_film(pred, timing_masks, args.k, repeats=1),
                     parameter_count(pred.net) if hasattr(pred, "net") else "-")
        del pred  # the full-width paper network holds 3.7 GB
    for t in range(args.trials):
        masks = trial_masks(HELD_OUT_SEED + args.seed + t, args.films)
        regions = [MaskRegion(m) for m in masks]
        if reference:
            ev = evaluate(reference, masks, args.k, 0.117, reference.rules, regions)
            ref_cov.append(ev.repaired.coverage)
        for n, pred in predictors.items():
            ev = evaluate(pred, masks, args.k, pred.mm_per_px, pred.rules, regions)
            ms = time_per_film(pred, masks, args.k, repeats=args.repeats)
            for key, value in (
                ("raw", ev.raw.valid_rate), ("repaired", ev.repaired.valid_rate),
                ("all_raw", ev.raw.all_valid_rate), ("all", ev.repaired.all_valid_rate),
                ("coverage", ev.repaired.coverage), ("angular", ev.repaired.angular_var),
                ("ms", ms),
            ):
                stats[n].setdefault(key, []).append(value)
        if args.all_k:
            first = predictors[names[0]]
            for k in range(1, 7):
                if first.max_k is not None and k > first.max_k:
                    continue
                ev = evaluate(first, masks, k, first.mm_per_px, first.rules, regions)
                all_k.setdefault(k, []).append((ev.raw.all_valid_rate,
                                                ev.repaired.all_valid_rate))

    header = ["predictor", "valid raw", "valid repaired", "all-valid raw", "all-valid",
              "coverage", "cov / ref", "ang var deg2", "ms/film", "params"]
    rows = []
    for n in names:
        s = stats[n]
        ratio = ([c / r for c, r in zip(s["coverage"], ref_cov, strict=True) if r > 0]
                 if ref_cov else [])
        net = getattr(predictors[n], "net", None)
        rows.append([
            n, _fmt(s["raw"]), _fmt(s["repaired"]), _fmt(s["all_raw"]), _fmt(s["all"]),
            _fmt(s["coverage"]), _fmt(ratio) if ratio else "-", _fmt(s["angular"], 1),
            _fmt(s["ms"], 2), parameter_count(net) if net is not None else "-",
        ])
    for n, (ms, params) in timing.items():
        rows.append([f"{n} (timing only, {args.timing_films} films)", "", "", "", "", "",
                     "", "", f"{ms:.2f}", params])
    if reference:
        rows.append([f"random-search N={args.reference} (ref)", "", "", "", "",
                     _fmt(ref_cov), "1", "", "", ""])
    mix = f"{args.mix} ({args.slide_preset})" if args.mix == SIM_SLIDE else args.mix
    wait = os.environ.get("OMP_WAIT_POLICY", "default")
    print(f"{args.trials} trial(s) x {args.films} {mix} films, k={args.k}, "
          f"{args.threads} torch thread(s), OpenMP wait policy {wait}")
    print(format_table(header, rows))
    # Trials hold equal film counts, so the mean of the per-trial rates is the pooled rate.
    print("films holding all k valid contacts, over every trial: " + ", ".join(
        f"{n} {statistics.fmean(stats[n]['all']):.1%}" for n in names))
    if all_k:
        print(f"\nall-k-valid film rate, {names[0]} (raw / repaired):")
        print(format_table(["k", "raw", "repaired"],
                           [[k, _fmt([a for a, _ in v]), _fmt([b for _, b in v])]
                            for k, v in sorted(all_k.items())]))
    claims = paper_claims(stats)
    if claims:
        print("\nthe paper's claim: gain in the median valid-pose rate of the SDCNN over a "
              "group of baselines\n(group rate per trial: the mean of its models; "
              "'best': its best model's median)")
        print(format_table(["network", "against", "claimed", "measured raw",
                            "vs best raw", "measured repaired"], claims))
    return 0


def _gain(ours: list[float], theirs: list[float]) -> str:
    base = statistics.median(theirs)
    return f"{statistics.median(ours) / base - 1:+.1%}" if base > 0 else "-"


def paper_claims(stats: dict[str, dict[str, list[float]]]) -> list[list[str]]:
    """Rows comparing each SDCNN present with the paper's robust and conventional groups,
    where every member of a group was benchmarked."""
    from labflow_sdcnn.supervised import CONVENTIONAL, PAPER_GAIN, ROBUST

    rows = []
    for ours in (n for n in SDCNNS if n in stats):
        for group, members in (("robust", ROBUST), ("conventional", CONVENTIONAL)):
            if not all(m in stats for m in members):
                continue
            gains = []
            for key in ("raw", "repaired"):
                per_trial = [statistics.fmean(v) for v in
                             zip(*(stats[m][key] for m in members), strict=True)]
                gains.append(_gain(stats[ours][key], per_trial))
            best = max(members, key=lambda m: statistics.median(stats[m]["raw"]))
            rows.append([ours, f"{group} ({', '.join(members)})", f"+{PAPER_GAIN[group]:.1%}",
                         gains[0], f"{_gain(stats[ours]['raw'], stats[best]['raw'])} ({best})",
                         gains[1]])
    return rows

