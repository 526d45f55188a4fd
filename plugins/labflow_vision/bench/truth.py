"""``labflow bench vision``: segmentation, crops, layout and calibration against the
simulator's truth, on many slides, layouts and looks (never only the default one).

1. **Calibration.** Intrinsics from rendered checkerboards, then for several pair seeds the
   held-out (leave-one-out) error of the full mapping, against the recorded pairs (what a user
   can check; includes their 0.05 mm jogging noise) and against the marks' true positions.
2. **Segmentation.** For each layout (5x7, 7x5, 6x8, and a sparse 5x7 with missing drops) and
   seed: frames with the default look, a preset look and random looks; then a sweep of many
   random looks over one dense 6x8 slide (not part of the totals). Each is segmented in
   the camera frame and scored against the simulator's label image; crops are scored against
   the true film polygons in the robot frame; films are named by the nominal layout (told
   nothing about missing drops) and checked against the true ids.
3. **Time** per 1400 x 900 frame for segmentation plus films and crops, at two threads.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

TARGETS = {"median_iou": 0.95, "p10_iou": 0.90, "found": 0.995, "spurious": 0,
           "loo_rms_mm": 0.1, "seconds": 0.3}
LAYOUTS: dict[str, dict[str, Any]] = {
    "5x7": {},
    "7x5": {"rows": 7, "cols": 5},
    "6x8": {"rows": 6, "cols": 8},
    "sparse 5x7": {"missing": 9},
}
PRESETS = ("dim", "warm", "dark_bed", "glare", "pale")


@dataclass
class Tally:
    """Sums over frames for one table row."""

    ious: list[float] = field(default_factory=list)
    crop_ious: list[float] = field(default_factory=list)
    films: int = 0
    found: int = 0
    spurious: int = 0
    right: int = 0
    wrong: int = 0
    unassigned: int = 0
    cut: int = 0
    frames: int = 0

    def add(self, other: Tally) -> None:
        for k, v in vars(other).items():
            setattr(self, k, getattr(self, k) + v)

    def row(self, name: str) -> tuple:
        iou = np.array(self.ious) if self.ious else np.zeros(1)
        crop = np.array(self.crop_ious) if self.crop_ious else np.zeros(1)
        return (name, self.frames, self.films, f"{self.found / max(self.films, 1):.2%}",
                self.spurious, round(float(np.median(iou)), 4),
                round(float(np.percentile(iou, 10)), 4), round(float(iou.min()), 4),
                round(float(np.median(crop)), 4), round(float(np.percentile(crop, 10)), 4),
                self.cut, self.right, self.wrong, self.unassigned)


HEADER = ("frames", "n", "films", "found", "spurious", "IoU median", "IoU p10", "IoU min",
          "crop IoU median", "crop IoU p10", "cut by frame", "named right", "named wrong",
          "unassigned")


def _calibrate(model: Any, seeds: int, views: int) -> tuple[Any, list[tuple], float]:
    """The bench's own calibration (pair seed 0), one row per pair seed, and the held-out RMS
    pooled over every pair of every seed."""
    from labflow_sim.fixtures import checkerboard_views, point_pairs
    from labflow_vision.calibration import calibrate, calibrate_intrinsics
    from labflow_vision.mesh import rms

    boards = checkerboard_views(model, n_views=views, seed=101)
    intr = calibrate_intrinsics([(f"board {i}", v.image) for i, v in enumerate(boards)],
                                (9, 6), 5.0)
    rows, first, pooled = [], None, []
    grid = np.stack(np.meshgrid(np.linspace(10, model.size[0] - 11, 40),
                                np.linspace(10, model.size[1] - 11, 26)), -1).reshape(-1, 2)
    for seed in range(seeds):
        pp = point_pairs(model, 15, 0.05, seed=seed)
        cal = calibrate(pp.image_px, pp.robot_mm, model.size, intr)
        first = first or cal
        # Held out, against where each mark really is (not its noisy recording).
        held = np.array(cal.report["loo_errors_mm"]) + pp.robot_mm - pp.robot_true_mm
        field_err = np.linalg.norm(cal.to_mm(grid) - model.pixel_to_robot(grid), axis=1)
        rows.append((seed, cal.report["loo_rms_mm"], cal.report["loo_max_mm"],
                     round(rms(held), 4), round(float(np.sqrt(np.mean(field_err ** 2))), 4),
                     round(float(field_err.max()), 4), "yes" if cal.mesh else "no",
                     cal.report["plane_model"]))
        pooled.extend(cal.report["loo_errors_mm"])
    return first, rows, rms(np.array(pooled))


def _frame_tally(slide: Any, camera: Any, frame: np.ndarray, cal: Any, seg: Any,
                 layout: Any) -> Tally:
    from labflow_vision.pipeline import find_films
    from labflow_vision.scoring import mask_iou, score

    truth = camera.label_image()
    result = find_films(frame, cal, seg, layout=layout.positions(), grid=layout.grid,
                        keep_unassigned=True)
    s = score(truth, result.labels)
    t = Tally(ious=s.iou.tolist(), films=len(s.iou), found=s.found, spurious=s.spurious,
              frames=1)
    by_label = {f.metadata["label"]: f for f in result.films}
    for i, label in enumerate(s.match):
        film = by_label.get(int(label))
        if film is None:
            continue
        if film.metadata.get("cut_by_frame"):
            t.cut += 1  # its crop holds only what the camera sees: not scored against truth
        else:
            h, w = film.crop.shape
            jj, ii = np.meshgrid(np.arange(w), np.arange(h))
            pts = film.crop_frame.to_mm(np.stack([jj, ii], axis=-1))
            t.crop_ious.append(mask_iou(slide.film_index_at(pts) == i, film.crop > 0))
        if "segment" not in film.metadata:
            t.unassigned += 1
        elif film.id == slide.films[i].id:
            t.right += 1
        else:
            t.wrong += 1
    return t


def _layout(slide: Any) -> Any:
    """The recipe layout a user would write for this slide: the nominal grid, no gaps."""
    from labflow.recipe import GridSpec, LayoutSpec, LinspaceSpec

    c = slide.config
    origin = (c.center_mm[0] - 0.5 * (c.cols - 1) * c.pitch_mm,
              c.center_mm[1] - 0.5 * (c.rows - 1) * c.pitch_mm)
    return LayoutSpec(grid=GridSpec(rows=c.rows, cols=c.cols, pitch_mm=c.pitch_mm,
                                    origin_mm=origin),
                      metadata={"composition": LinspaceSpec(linspace=(0.0, 1.0))})


def _timing(frames: list[np.ndarray], cal: Any, seg: Any, repeats: int) -> list[tuple]:
    from labflow_vision.films import make_films
    from labflow_vision.rectify import local_scale

    walls, cpus, finds = [], [], []
    px_per_mm = 1.0 / local_scale(cal, frames[0].shape)
    for frame in frames:
        best = (np.inf, np.inf, np.inf)
        for _ in range(repeats):
            w0, c0 = time.perf_counter(), time.process_time()
            found = seg.find(frame, px_per_mm)
            w1 = time.perf_counter()
            make_films(found, cal)
            w2, c2 = time.perf_counter(), time.process_time()
            best = min(best, (w2 - w0, c2 - c0, w1 - w0))
        walls.append(best[0])
        cpus.append(best[1])
        finds.append(best[2])
    med = float(np.median(walls))
    return [
        (f"segmentation + films + crops, wall (median of best-of-{repeats})", round(med, 4)),
        ("  of which segmentation", round(float(np.median(finds)), 4)),
        ("  of which films, regions and crops", round(med - float(np.median(finds)), 4)),
        ("segmentation + films + crops, CPU (both threads)", round(float(np.median(cpus)), 4)),
        ("worst frame, wall", round(float(np.max(walls)), 4)),
    ]


def run(args: argparse.Namespace) -> int:
    """``labflow bench vision``: print the tables."""
    import cv2

    from labflow.errors import UsageError
    from labflow.tables import format_table
    from labflow_sim.render import LOOKS, SimCamera, random_look
    from labflow_sim.slide import Slide, SlideConfig
    from labflow_vision.segment import ClassicalSegmenter

    for name in ("seeds", "pair_seeds", "views", "repeats"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1")
    if args.random_looks < 0 or args.sweep < 0:
        raise UsageError("--random-looks and --sweep must be 0 or more")
    cv2.setNumThreads(2)
    t0 = time.perf_counter()
    first = SimCamera(Slide.generate(SlideConfig(seed=0)))
    cal, cal_rows, pooled = _calibrate(first.model, args.pair_seeds, args.views)
    print(format_table(("pair seed", "held-out RMS mm", "held-out max mm",
                        "held-out RMS vs true marks mm", "field RMS vs truth mm",
                        "field max mm", "mesh", "plane model"), cal_rows))
    loo = [r[1] for r in cal_rows]
    print(f"held-out RMS pooled over {len(loo) * 15} held-out pairs: {pooled:.4f} mm "
          f"(target <= {TARGETS['loo_rms_mm']}); per pair seed: median {np.median(loo):.4f}"
          f" mm, worst {max(loo):.4f} mm; {args.views} board views, 15 pairs, "
          "sigma 0.05 mm\n")

    seg = ClassicalSegmenter()
    groups: dict[str, Tally] = {}
    timing_frames = []
    slides = 0
    for lname, overrides in LAYOUTS.items():
        for s in range(args.seeds):
            seed = 1000 * (1 + list(LAYOUTS).index(lname)) + s
            slide = Slide.generate(SlideConfig(seed=seed, **overrides))
            layout = _layout(slide)
            preset = PRESETS[slides % len(PRESETS)]
            slides += 1
            looks = [("default", LOOKS["default"]), (f"preset {preset}", LOOKS[preset])]
            looks += [("random", random_look(np.random.default_rng([seed, 7, r])))
                      for r in range(args.random_looks)]
            for look_name, look in looks:
                camera = SimCamera(slide, look=look)
                frame = camera.frame(seed=seed + 17)
                if len(timing_frames) < 6:
                    timing_frames.append(frame)
                tally = _frame_tally(slide, camera, frame, cal, seg, layout)
                for key in (f"layout {lname}", f"look {look_name}"):
                    groups.setdefault(key, Tally()).add(tally)
    total = Tally()
    for key, tally in groups.items():
        if key.startswith("layout"):
            total.add(tally)
    rows = [t.row(k) for k, t in groups.items()] + [total.row("all")]
    if args.sweep:
        dense = Slide.generate(SlideConfig(seed=77, rows=6, cols=8))
        sweep = Tally()
        for i in range(args.sweep):
            camera = SimCamera(dense, look=random_look(np.random.default_rng([i, 99])))
            sweep.add(_frame_tally(dense, camera, camera.frame(seed=i), cal, seg,
                                   _layout(dense)))
        rows.append(sweep.row(f"sweep: {args.sweep} random looks, 6x8"))
    print(format_table(HEADER, rows))
    iou = np.array(total.ious)
    verdicts = [
        ("median IoU", float(np.median(iou)), ">=", TARGETS["median_iou"]),
        ("10th-percentile IoU", float(np.percentile(iou, 10)), ">=", TARGETS["p10_iou"]),
        ("films found", total.found / max(total.films, 1), ">=", TARGETS["found"]),
        ("spurious segments", total.spurious, "<=", TARGETS["spurious"]),
        ("held-out RMS, mm, all pair draws pooled", pooled, "<=", TARGETS["loo_rms_mm"]),
        ("held-out RMS, mm, worst single draw", max(loo), "<=", TARGETS["loo_rms_mm"]),
    ]
    timing = _timing(timing_frames, cal, seg, args.repeats)
    verdicts.append(("seconds per frame", timing[0][1], "<=", TARGETS["seconds"]))
    print()
    print(format_table(("timing (2 threads)", "s"), timing))
    print()
    print(format_table(("figure", "measured", "target", "met"), [
        (n, round(v, 4), f"{op} {t}", "yes" if (v >= t if op == ">=" else v <= t) else "NO")
        for n, v, op, t in verdicts]))
    print(f"\n{total.frames} frames, {total.films} films, {time.perf_counter() - t0:.0f} s")
    return 0
