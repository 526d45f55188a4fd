"""``labflow calibrate`` and ``labflow segment``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from labflow.errors import UsageError
from labflow.userfiles import output_dir
from labflow_vision.imageio import IMAGE_SUFFIXES


def _pattern(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS, e.g. 9x6, not '{text}'") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError("a checkerboard has at least 2x2 inner corners")
    return cols, rows


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1400x900, not '{text}'"
                                         ) from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size {text} is too small")
    return w, h


def _board_files(items: list[str]) -> list[Path]:
    files: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise UsageError(f"no images in board directory '{p}'")
            files += found
        else:
            files.append(p)
    return files


def _warn(message: str) -> None:
    print(f"labflow: warning: {message}", file=sys.stderr)


class CalibrateCommand:
    help = "fit a camera-to-robot calibration from checkerboards and taught point pairs"

    def configure(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--auto", action="store_true",
                       help="no taught pairs: the bed camera sights the probe's tips on a "
                            "recipe's devices and fits the camera map and the arm's errors")
        p.add_argument("--recipe", metavar="RECIPE",
                       help="with --auto: the recipe whose devices to use")
        p.add_argument("--camera", metavar="DEVICE",
                       help="with --auto: the bed camera device (default bed_camera)")
        p.add_argument("--motion", metavar="DEVICE",
                       help="with --auto: the motion device (default the effector's)")
        p.add_argument("--sightings", type=int, default=24,
                       help="with --auto: tip sightings to take (default 24)")
        p.add_argument("--pairs", metavar="FILE",
                       help="image/robot point pairs, YAML or JSON (see docs/calibration.md)")
        p.add_argument("--out", required=True, metavar="CAL.json",
                       help="calibration file to write (.json, .yaml)")
        p.add_argument("--boards", nargs="+", metavar="IMG",
                       help="checkerboard photos, or directories of them: lens intrinsics")
        p.add_argument("--intrinsics", metavar="CAL.json",
                       help="reuse the lens intrinsics of an earlier calibration instead "
                            "(with --auto, default: the shipped simulated-bench file)")
        p.add_argument("--pattern", type=_pattern, default=(9, 6), metavar="COLSxROWS",
                       help="inner corners of the board (default 9x6)")
        p.add_argument("--square-mm", type=float, default=5.0, help="board square (default 5)")
        p.add_argument("--image-size", type=_size, metavar="WxH",
                       help="camera frame size, when neither boards nor intrinsics give it")
        p.add_argument("--no-mesh", action="store_true", help="homography only, no mesh")

    def run(self, args: argparse.Namespace) -> int:
        import numpy as np

        from labflow.tables import format_table
        from labflow_vision.calibration import Calibration, calibrate, calibrate_intrinsics
        from labflow_vision.imageio import read_image
        from labflow_vision.pairs import read_pairs

        out = Path(args.out)
        if out.suffix.lower() not in (".json", ".yaml", ".yml"):
            raise UsageError(f"calibration file '{out}' must end in .json or .yaml")
        if not out.parent.is_dir():
            raise UsageError(f"cannot write '{out}': no directory '{out.parent}'")
        if args.auto:
            return _auto(args, out)
        if args.pairs is None:
            raise UsageError("give --pairs FILE (taught pairs), or --auto with --recipe")
        if args.recipe:
            raise UsageError("--recipe goes with --auto")
        if args.boards and args.intrinsics:
            raise UsageError("give --boards or --intrinsics, not both")
        if not args.square_mm > 0:
            raise UsageError(f"--square-mm must be positive, not {args.square_mm}")
        pairs = read_pairs(args.pairs)
        warnings: list[str] = []
        intrinsics = None
        if args.boards:
            images = [(str(f), read_image(f)) for f in _board_files(args.boards)]
            intrinsics = calibrate_intrinsics(images, args.pattern, args.square_mm, warnings)
        elif args.intrinsics:
            intrinsics = Calibration.load(args.intrinsics).intrinsics
            if intrinsics is None:
                raise UsageError(f"{args.intrinsics} holds no lens intrinsics")
        else:
            warnings.append("no checkerboards: lens distortion is left to the mesh "
                            "(give --boards for sub-0.1 mm accuracy)")
        size = intrinsics.size if intrinsics else (args.image_size or pairs.image_size)
        if size is None:
            raise UsageError("the camera frame size is unknown: give --image-size WxH, or "
                             "'image_size' in the pairs file, or --boards")
        if pairs.image_size and tuple(pairs.image_size) != tuple(size):
            raise UsageError(f"the pairs are for {pairs.image_size[0]}x{pairs.image_size[1]} "
                             f"frames, the lens for {size[0]}x{size[1]}")
        cal = calibrate(pairs.image_px, pairs.robot_mm, size, intrinsics, mesh=not args.no_mesh)
        cal.save(out)
        for w in warnings:
            _warn(w)
        r = cal.report
        worst = int(np.argmax(np.linalg.norm(np.array(r["loo_errors_mm"]), axis=1)))
        rows: list[tuple[str, Any]] = [("point pairs", r["pairs"])]
        if intrinsics is not None:
            rows += [("board views", intrinsics.views), ("board RMS, px", intrinsics.rms_px)]
        if "radial_refined" in r:
            (a, b), (c, d) = r["radial_boards"], r["radial_refined"]
            rows.append(("radial k1, k2: boards -> with pairs", f"{a:.4g}, {b:.4g} -> "
                                                                f"{c:.4g}, {d:.4g}"))
        rows += [
            ("held-out RMS, mm (leave-one-out)", r["loo_rms_mm"]),
            ("held-out max, mm", f"{r['loo_max_mm']:.4g} (pair {worst + 1})"),
            ("held-out RMS, homography only, mm", r["homography_only_loo_rms_mm"]),
            ("plane model", {"pose": "plane pose through K (6 parameters)",
                             "homography": "free homography (8 parameters)"}[r["plane_model"]]),
            ("mesh", f"thin-plate spline, smoothing {cal.mesh.smoothing:g}" if cal.mesh
             else "none (it did not help held-out pairs)"),
            ("scale at centre, mm/px", cal.mm_per_px()),
        ]
        print(format_table(("calibration", "value"), rows))
        print(f"wrote {out}")
        return 0


def _auto(args: argparse.Namespace, out: Path) -> int:
    """``labflow calibrate --auto``: sight, fit, print the table, write the file."""
    import math

    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.tables import format_table
    from labflow_vision import autocal
    from labflow_vision.pipeline import SIM_BENCH, load_calibration

    if not args.recipe:
        raise UsageError("--auto needs --recipe RECIPE (its bed camera and motion devices)")
    if args.pairs or args.boards:
        raise UsageError("--auto takes no --pairs or --boards: it sights the tips itself")
    if not autocal.MIN_SIGHTINGS <= args.sightings <= 500:
        raise UsageError(f"--sightings must be between {autocal.MIN_SIGHTINGS} and 500")
    lens_file = load_calibration(args.intrinsics or SIM_BENCH)
    if lens_file.intrinsics is None:
        raise UsageError(f"{args.intrinsics} holds no lens intrinsics")
    loaded = recipes.load_checked(args.recipe)
    camera, motion = autocal.recipe_roles(loaded, args.camera, args.motion)
    settings = autocal.AutoSettings(lens_file.intrinsics, lens_file, args.sightings)
    spec = loaded.recipe.clock
    clock = clocks.SimClock(math.inf) if spec.simulated else clocks.RealClock()
    try:
        cal = clock.run(lambda: autocal.calibrate_recipe(loaded, camera, motion, settings))
    except autocal.CalibrationFailed as exc:  # what was missing; no file is written
        print(f"labflow: {exc}", file=sys.stderr)
        return 2
    cal.save(out)
    print(format_table(("automatic calibration", "estimate ± 1 sd"), autocal.report_rows(cal)))
    print(f"wrote {out}")
    return 0


class SegmentCommand:
    help = "segment films in an image: 16-bit labels and, with --crops, one mask per film"

    def configure(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("image", help="camera frame (or rectified image, with --mm-per-px)")
        p.add_argument("--out", required=True, metavar="LABELS.png",
                       help="16-bit label image in the input's pixels: 0 background, 1..n")
        p.add_argument("--crops", metavar="DIR",
                       help="write one binary mask per film at the predictors' scale, and "
                            "films.json (ids, centroids in mm, crop frames)")
        scale = p.add_mutually_exclusive_group()
        scale.add_argument("--calibration", metavar="CAL.json",
                           help="camera calibration (default: 'simulated-bench', the "
                                "simulated lab's camera)")
        scale.add_argument("--mm-per-px", type=float, metavar="X",
                           help="the image is already rectified at X mm per pixel")
        p.add_argument("--recipe", metavar="RECIPE",
                       help="name films by the recipe's layout (ids, composition)")
        p.add_argument("--segmenter", default="classical", help="registered segmenter")
        p.add_argument("--crop-px", type=int, default=200, help="crop side (default 200)")
        p.add_argument("--crop-mm-per-px", type=float, default=0.117,
                       help="crop scale (default 0.117)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow.geometry import PixelFrame
        from labflow_vision import imageio
        from labflow_vision.pipeline import (
            SIM_BENCH,
            check_scale,
            find_films,
            load_calibration,
            make_segmenter,
        )

        out = imageio.output_path(args.out, "label image")
        if not 16 <= args.crop_px <= 4096:
            raise UsageError(f"--crop-px must be 16..4096, not {args.crop_px}")
        if not args.crop_mm_per_px > 0:
            raise UsageError(f"--crop-mm-per-px must be positive, not {args.crop_mm_per_px}")
        layout, grid = self._layout(args.recipe)
        pixels = imageio.read_image(args.image)
        if args.mm_per_px is not None:
            if not args.mm_per_px > 0:
                raise UsageError(f"--mm-per-px must be positive, not {args.mm_per_px}")
            pixel_map, described = PixelFrame((0.0, 0.0), args.mm_per_px), \
                f"{args.mm_per_px:g} mm/px"
        else:
            spec = args.calibration or SIM_BENCH
            pixel_map, described = load_calibration(spec), f"calibration {spec}"
            check_scale(pixels, pixel_map)
        crops = output_dir(args.crops, "crops directory") if args.crops else None
        segmenter = make_segmenter(args.segmenter)
        result = find_films(pixels, pixel_map, segmenter, layout=layout, grid=grid,
                            keep_unassigned=True, crop_px=args.crop_px,
                            crop_mm_per_px=args.crop_mm_per_px)
        imageio.write_png(out, result.labels)
        if crops is not None:
            self._write_crops(crops, args.image, described, result)
        for w in result.warnings:
            _warn(f"{args.image}: {w}")
        h, w = result.labels.shape
        line = f"wrote {out}: {len(result.films)} films in {w}x{h} px ({described})"
        print(line + (f"; crops in {crops}" if crops else ""))
        return 0

    @staticmethod
    def _layout(recipe_path: str | None) -> tuple[list[Any] | None, Any]:
        if not recipe_path:
            return None, None
        from labflow import recipe as recipes

        try:
            r = recipes.load(recipe_path).recipe
        except recipes.RecipeError as exc:
            raise UsageError(str(exc)) from None
        if r.layout.grid is None:
            raise UsageError(f"{recipe_path}: the layout has no grid to assign films to")
        return r.layout.positions(), r.layout.grid

    @staticmethod
    def _write_crops(folder: Path, image: str, described: str, result: Any) -> None:
        from labflow_vision.imageio import write_png

        entries = []
        for film in result.films:
            name = f"{film.id}.png"
            write_png(folder / name, film.crop * 255)
            entries.append({
                "id": film.id,
                "label": film.metadata["label"],
                "centroid_mm": [round(v, 4) for v in film.centroid],
                "crop": name,
                "crop_frame": {"origin_mm": [round(v, 5) for v in film.crop_frame.origin],
                               "mm_per_px": film.crop_frame.mm_per_px},
                "metadata": {k: v for k, v in film.metadata.items() if k != "label"},
            })
        doc: dict[str, Any] = {"image": str(image), "pixel_map": described, "films": entries,
                               "warnings": result.warnings}
        if result.assignment is not None:
            doc["layout"] = result.assignment.summary()
        (folder / "films.json").write_text(json.dumps(doc, indent=1, default=_plain))


def _plain(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")
