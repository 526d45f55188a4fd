"""``labflow sim ACTION``: the simulated lab's command line.

``sim`` is one command with sub-actions. Each action is an object with ``help``,
``configure(parser)`` and ``run(args) -> int`` (the shape of ``labflow.protocols.Command``);
add one by adding it to ``ACTIONS``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from labflow.errors import UsageError, first_problem
from labflow.userfiles import output_dir

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def add_world_args(p: argparse.ArgumentParser) -> None:
    """Options every action shares: which slide, camera and look."""
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="slide seed (default: the config's, else 0)")
    p.add_argument("--config", metavar="FILE", help="simulator config (YAML): slide, camera, look")
    p.add_argument("--look", metavar="NAME", default=None,
                   help="lighting and colours: a preset name or 'random'")


def sim_config(args: argparse.Namespace) -> Any:
    """The ``SimConfig`` the shared options describe; bad input is a UsageError."""
    from labflow_sim.config import SimConfig, load_sim_config

    try:
        cfg = load_sim_config(args.config) if args.config else SimConfig()
        updates: dict[str, Any] = {}
        if args.seed is not None:
            updates["slide"] = cfg.slide.model_copy(update={"seed": args.seed})
        if args.look is not None:
            updates["look"] = args.look
        if updates:
            cfg = SimConfig.model_validate({**dict(cfg), **updates})
    except ValueError as exc:
        raise UsageError(first_problem(exc)) from None
    return cfg


def world(args: argparse.Namespace) -> tuple[Any, Any]:
    """The (Slide, SimCamera) the shared options describe; bad input is a UsageError."""
    from labflow_sim.render import SimCamera
    from labflow_sim.slide import Slide

    cfg = sim_config(args)
    try:
        slide = Slide.generate(cfg.slide)
    except ValueError as exc:  # a layout the films cannot fit, a gap off the grid
        raise UsageError(f"slide: {first_problem(exc)}") from None
    return slide, SimCamera(slide, cfg.camera, cfg.resolve_look(slide.config.seed))


def _image_path(path: str | Path) -> Path:
    p = Path(path)
    if p.suffix.lower() not in _IMAGE_SUFFIXES:
        raise UsageError(f"cannot write '{p}': use one of {', '.join(sorted(_IMAGE_SUFFIXES))}")
    if not p.parent.is_dir():
        raise UsageError(f"cannot write '{p}': no directory '{p.parent}'")
    return p


def _write_image(path: Path, image: Any) -> None:
    import cv2

    if not cv2.imwrite(str(_image_path(path)), image):
        raise UsageError(f"cannot write '{path}'")


class RenderAction:
    help = "render a camera frame of a simulated slide (and optionally dump its truth)"

    def configure(self, p: argparse.ArgumentParser) -> None:
        add_world_args(p)
        p.add_argument("--out", required=True, metavar="FILE", help="image to write (.png, ...)")
        p.add_argument("--truth", metavar="DIR", help="also write the slide's and camera's truth")
        p.add_argument("--frame-seed", type=int, default=None, metavar="M",
                       help="seed of the frame's noise and dust (default: the slide seed)")
        p.add_argument("--clean", action="store_true",
                       help="no lighting, dust, blur or noise: the bare scene")

    def run(self, args: argparse.Namespace) -> int:
        out = _image_path(args.out)  # checked before the slide is drawn
        truth_dir = output_dir(args.truth, "truth directory") if args.truth else None
        slide, camera = world(args)
        frame = camera.frame(seed=args.frame_seed, noise=not args.clean)
        _write_image(out, frame)
        line = f"wrote {out} ({frame.shape[1]}x{frame.shape[0]}, {len(slide.films)} films"
        if truth_dir is not None:
            from labflow_sim.truth import dump_truth

            dump_truth(slide, truth_dir, camera)
            line += f"; truth in {truth_dir}"
        print(line + ")")
        return 0


class FixturesAction:
    help = "write calibration fixtures: checkerboard photos and image/robot point pairs"

    def configure(self, p: argparse.ArgumentParser) -> None:
        add_world_args(p)
        p.add_argument("--out", required=True, metavar="DIR", help="directory to write into")
        p.add_argument("--views", type=int, default=12, help="checkerboard photos (default 12)")
        p.add_argument("--points", type=int, default=15, help="point pairs (default 15)")
        p.add_argument("--noise-mm", type=float, default=0.05,
                       help="robot-side noise of the point pairs (default 0.05)")
        p.add_argument("--mark-noise-px", type=float, default=0.0,
                       help="image-side detection noise of the marks, RMS px (default 0: "
                       "exact, as the shipped simulated-bench calibration was made; a "
                       "realistic bench: 0.3)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_sim.fixtures import checkerboard_views, point_pairs

        if not 1 <= args.views <= 100:
            raise UsageError(f"--views must be 1..100, not {args.views}")
        if not 4 <= args.points <= 1000:
            raise UsageError(f"--points must be 4..1000, not {args.points}")
        if not args.noise_mm >= 0:
            raise UsageError(f"--noise-mm must be >= 0, not {args.noise_mm}")
        if not args.mark_noise_px >= 0:
            raise UsageError(f"--mark-noise-px must be >= 0, not {args.mark_noise_px}")
        out = output_dir(args.out, "output directory")
        slide, camera = world(args)
        seed = slide.config.seed
        try:
            views = checkerboard_views(camera.model, args.views, seed=seed, look=camera.look)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        for i, view in enumerate(views):
            _write_image(out / f"checkerboard_{i:02d}.png", view.image)
        pairs = point_pairs(camera.model, args.points, args.noise_mm, seed=seed,
                            mark_noise_px=args.mark_noise_px)
        doc = {"pattern": [9, 6], "square_mm": 5.0, **pairs.as_dict()}
        (out / "points.json").write_text(json.dumps(doc, indent=1))
        (out / "camera.json").write_text(json.dumps(camera.model.truth(), indent=1))
        print(f"wrote {len(views)} checkerboard photos, {args.points} point pairs and the "
              f"camera truth to {out}")
        return 0


class ServeAction:
    help = "start every simulated device, print their addresses as JSON, serve until stopped"

    def configure(self, p: argparse.ArgumentParser) -> None:
        add_world_args(p)
        p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                       help="simulated seconds per wall second (default 1: real time)")
        p.add_argument("--truth", metavar="DIR",
                       help="keep the truth (slide, maps, events.jsonl) here")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_sim.serve import serve

        if not args.time_scale > 0:
            raise UsageError(f"--time-scale must be positive, not {args.time_scale}")
        truth = output_dir(args.truth, "truth directory") if args.truth else None
        return serve(sim_config(args), args.time_scale, truth)


ACTIONS: dict[str, Any] = {"render": RenderAction(), "fixtures": FixturesAction(),
                           "serve": ServeAction()}


class SimCommand:
    """``labflow sim ACTION ...``; actions come from ``ACTIONS``."""

    def __init__(self, actions: dict[str, Any] | None = None) -> None:
        self.actions = ACTIONS if actions is None else actions
        self.help = "the simulated lab: " + ", ".join(self.actions)

    def configure(self, parser: argparse.ArgumentParser) -> None:
        sub = parser.add_subparsers(dest="sim_action", metavar="ACTION", required=True)
        for name, action in self.actions.items():
            p = sub.add_parser(name, help=action.help, description=action.help)
            action.configure(p)
            p.set_defaults(sim_run=action.run)

    def run(self, args: argparse.Namespace) -> int:
        return int(args.sim_run(args) or 0)
