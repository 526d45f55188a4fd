"""``labflow poses`` and ``labflow train``. Heavy imports wait until a command runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from labflow.errors import UsageError, first_problem

from .params import MODEL_MM_PER_PX, TrainConfig

DEFAULT_PREDICTOR = "sdcnn"


# --- reading masks --------------------------------------------------------------------------


def read_mask(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """A film mask from an image file (nonzero = film), and notes on any conversion.

    A colour image is converted to grey; a grey image that is not two-level (0 and one other
    value) is thresholded with Otsu's method, the brighter side taken as film.
    """
    import cv2

    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: no such file")
    if not p.is_file():
        raise UsageError(f"{p}: not a file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise UsageError(f"{p}: not an image OpenCV can read")
    notes = []
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code) if img.shape[2] in (3, 4) else img[..., 0]
        notes.append("colour image converted to grey")
    values = np.unique(img)
    if len(values) <= 2 and values[0] == 0:
        return img != 0, notes
    grey = img
    if grey.dtype != np.uint8:
        span = float(values[-1] - values[0]) or 1.0
        grey = np.round((img.astype(np.float64) - values[0]) * (255.0 / span)).astype(np.uint8)
    level, binary = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    notes.append(f"not a two-level mask: thresholded at {level:g} of 255 (Otsu), "
                 "brighter side taken as film")
    return binary != 0, notes


# --- labflow poses --------------------------------------------------------------------------


def make_predictor(name: str, **params: Any):
    """A registered pose predictor, with ``params`` checked against its ``Params`` model."""
    from pydantic import BaseModel, ValidationError

    from labflow.plugins import get_registry

    factory = get_registry().get("pose_predictor", name)
    model = getattr(factory, "Params", None)
    if isinstance(model, type) and issubclass(model, BaseModel):
        unknown = set(params) - set(model.model_fields)
        if unknown:
            raise UsageError(f"predictor '{name}' takes no {', '.join(sorted(unknown))}")
        try:
            params = dict(model.model_validate(params))
        except ValidationError as exc:
            raise UsageError(f"predictor '{name}': {first_problem(exc)}") from None
    return factory(**params)


class PosesCommand:
    help = "predict k contact poses per film mask (JSON, in each mask's pixels)"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("masks", nargs="+", metavar="MASK.png",
                            help="one film per image; nonzero pixels are film")
        parser.add_argument("--predictor", default=None,
                            help=f"pose predictor (default: {DEFAULT_PREDICTOR})")
        parser.add_argument("--k", type=int, default=3, help="contacts per film (default 3)")
        parser.add_argument("--mm-per-px", type=float, default=MODEL_MM_PER_PX,
                            help=f"the masks' scale (default {MODEL_MM_PER_PX})")
        parser.add_argument("--probe-mm", type=float, default=4.5,
                            help="contact segment length (default 4.5)")
        parser.add_argument("--weights", default=None,
                            help="weights file for a network predictor (default: shipped)")
        parser.add_argument("--out", required=True, metavar="POSES.json")

    def run(self, args: argparse.Namespace) -> int:
        if args.k < 1:
            raise UsageError(f"--k must be at least 1, got {args.k}")
        if not args.mm_per_px > 0 or not args.probe_mm > 0:
            raise UsageError("--mm-per-px and --probe-mm must be positive")
        names = [Path(m).name for m in args.masks]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise UsageError(f"two masks share the file name {dupes[0]}: POSES keys by name")
        masks, notes = [], {}
        for path, name in zip(args.masks, names, strict=True):
            mask, notes[name] = read_mask(path)
            masks.append(mask)
        params: dict[str, Any] = {"mm_per_px": args.mm_per_px, "probe_mm": args.probe_mm}
        if args.weights is not None:
            params["weights"] = args.weights
        name = args.predictor or DEFAULT_PREDICTOR
        predictor = make_predictor(name, **params)
        if hasattr(predictor, "predict_detailed"):
            results = predictor.predict_detailed(masks, args.k)
            poses = [r.poses for r in results]
            for n, r in zip(names, results, strict=True):
                notes[n] += r.notes
        else:
            poses = predictor.predict(masks, args.k)
        for n in names:
            for note in notes[n]:
                print(f"labflow: warning: {n}: {note}", file=sys.stderr)
        payload = {
            n: [{"x": p.x, "y": p.y, "theta_deg": p.theta_deg} for p in film]
            for n, film in zip(names, poses, strict=True)
        }
        out = Path(args.out)
        try:
            out.write_text(json.dumps(payload, indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {out}: {exc.strerror}") from None
        total = sum(len(p) for p in poses)
        print(f"wrote {out}: {total} poses for {len(masks)} masks ({name}, k={args.k})")
        return 0


# --- labflow train --------------------------------------------------------------------------


_COUNTS = {2: "two", 3: "three"}


def _ints(text: str, count: int, option: str) -> tuple[int, ...]:
    """``count`` positive integers from a comma-separated option value."""
    words = _COUNTS.get(count, str(count))
    try:
        values = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise UsageError(f"{option} must be {words} integers, got '{text}'") from None
    if len(values) != count or min(values) < 1:
        raise UsageError(f"{option} must be {words} positive integers, got '{text}'")
    return values


class ModelTrainer:
    """``labflow train NAME``: one network, one objective, on synthetic films.

    ``objective`` is ``"sdcnn"`` (self-supervised, the spatially differentiable loss) or a
    supervised loss's name (trained on the paper's random-search labels at one k).
    """

    OPTIONS = ("images", "val_split", "epochs", "batch", "lr", "patience", "seed", "threads",
               "widths", "k", "label_n", "input_px", "channels", "fc", "max_minutes", "out")

    def __init__(self, name: str, help: str, objective: str = "sdcnn", arch: str = "sdcnn",
                 k: int | None = None) -> None:
        self.name, self.help, self.objective, self.arch, self.k = name, help, objective, arch, k

    def configure(self, parser: argparse.ArgumentParser) -> None:
        d = TrainConfig()
        parser.add_argument("--images", type=int, default=d.images,
                            help=f"synthetic films, training + validation (default {d.images})")
        parser.add_argument("--val-split", type=float, default=d.val_split)
        parser.add_argument("--epochs", type=int, default=d.epochs)
        parser.add_argument("--batch", type=int, default=d.batch)
        parser.add_argument("--lr", type=float, default=d.lr)
        parser.add_argument("--patience", type=int, default=d.patience,
                            help="early stopping: epochs without a better validation loss")
        parser.add_argument("--seed", type=int, default=d.seed)
        parser.add_argument("--threads", type=int, default=d.threads,
                            help=f"torch threads (default {d.threads}; 1 is faster on a busy "
                                 "shared CPU)")
        if self.arch == "sdcnn":
            parser.add_argument("--widths", default=",".join(map(str, d.widths)),
                                help="encoder channel widths c1,c2,c3")
        else:
            parser.add_argument("--input-px", type=int, default=200,
                                help="side the canonical view is resampled to (paper: 200)")
            parser.add_argument("--channels", default="40,80", help="the two convs' channels")
            parser.add_argument("--fc", default="1200,600", help="the two hidden FC layers")
        supervised = self.objective != "sdcnn"
        k_help = ("contacts per film, fixed (the labels' k)" if supervised or self.k else
                  "train one k only (default: every k from 1 to 6, one network for all)")
        parser.add_argument("--k", type=int, default=self.k, help=k_help)
        if supervised:
            parser.add_argument("--label-n", type=int, default=d.label_n,
                                help=f"random pose sets per label (default {d.label_n})")
        parser.add_argument("--max-minutes", type=float, default=None,
                            help="stop after the epoch that passes this wall time")
        parser.add_argument("--out", default=f"{self.name}.pt", help="weights file to write")

    def command_line(self, args: argparse.Namespace) -> str:
        """The command that reproduces this run, every option spelled out."""
        parts = [f"labflow train {self.name}"]
        for name in self.OPTIONS:
            value = getattr(args, name, None)
            if value is not None:
                parts.append(f"--{name.replace('_', '-')} {value}")
        return " ".join(parts)

    def config(self, args: argparse.Namespace) -> TrainConfig:
        """The training configuration the options describe, checked."""
        if args.images < 10 or not 0 < args.val_split < 1:
            raise UsageError("need --images >= 10 and 0 < --val-split < 1")
        if min(args.epochs, args.batch, args.threads, args.patience) < 1:
            raise UsageError("--epochs, --batch, --threads and --patience must be >= 1")
        if args.k is not None and not 1 <= args.k <= 6:
            raise UsageError(f"--k must be from 1 to 6, got {args.k}")
        if getattr(args, "label_n", 1) < 1:
            raise UsageError("--label-n must be >= 1")
        extra: dict[str, Any] = {}
        if self.arch == "sdcnn":
            extra["widths"] = _ints(args.widths, 3, "--widths")
        else:
            if args.input_px < 8:
                raise UsageError(f"--input-px must be at least 8, got {args.input_px}")
            extra["arch_options"] = {"input_px": args.input_px,
                                     "channels": _ints(args.channels, 2, "--channels"),
                                     "fc": _ints(args.fc, 2, "--fc")}
        return TrainConfig(
            images=args.images, val_split=args.val_split, epochs=args.epochs, batch=args.batch,
            lr=args.lr, patience=args.patience, seed=args.seed, threads=args.threads,
            max_minutes=args.max_minutes, arch=self.arch, objective=self.objective, k=args.k,
            label_n=getattr(args, "label_n", TrainConfig.label_n), **extra,
        )

    def run(self, args: argparse.Namespace) -> int:
        from .train import save_result, train

        config = self.config(args)
        out = Path(args.out)
        result = train(config, progress=True)
        save_result(result, config, out, self.command_line(args))
        print(report_line(out, result))
        return 0


def report_line(out: Path, result: Any) -> str:
    return (f"wrote {out}: best epoch {result.best_epoch} of {len(result.history) - 1}, "
            f"validation loss {result.best_val_loss:.4f}, raw valid-pose rate "
            f"{result.val_valid_rate:.3f}, {result.seconds / 60:.1f} min ({result.stopped})")


# The equal-budget comparison's models: the SDCNN at one k beside the seven baselines.
COMPARISON_MODELS = ("sdcnn", "mse", "mae", "huber", "poisson", "wing", "berhu", "barron")
COMPARISON_FILES = {"sdcnn": "sdcnn-equal.pt"}  # the rest: NAME.pt


class ComparisonTrainer(ModelTrainer):
    """``labflow train comparison``: the SDCNN and the seven baselines on one equal budget.

    The same films (framed once), the same labels (generated once), epochs, batch, optimiser
    and schedule for every model; only the objective differs. Each weights file records the
    single-model command that reproduces it bit for bit (same thread count).
    """

    def __init__(self) -> None:
        super().__init__("comparison", "train the SDCNN and the seven supervised baselines on "
                         "one equal budget (labels included)", k=3)

    def configure(self, parser: argparse.ArgumentParser) -> None:
        super().configure(parser)
        parser.add_argument("--label-n", type=int, default=TrainConfig.label_n,
                            help="random pose sets per label (default 100)")
        parser.add_argument("--models", default=",".join(COMPARISON_MODELS),
                            help="which to train (default: all eight)")
        parser.set_defaults(out=None)
        for action in parser._actions:
            if action.dest == "out":
                action.help = "folder for the weights files (sdcnn-equal.pt, mse.pt, ...)"

    def run(self, args: argparse.Namespace) -> int:
        from dataclasses import replace

        from .train import attach_labels, prepare_data, save_result, train

        if args.out is None:
            raise UsageError("name the folder for the weights files with --out")
        if args.k is None:
            raise UsageError("the comparison trains at one k: give --k")
        models = [m.strip() for m in args.models.split(",") if m.strip()]
        unknown = sorted(set(models) - set(COMPARISON_MODELS))
        if unknown or not models:
            raise UsageError(f"--models: unknown model(s) {', '.join(unknown) or '(none)'}; "
                             f"choose from {', '.join(COMPARISON_MODELS)}")
        import torch

        base = self.config(args)
        torch.set_num_threads(base.threads)  # the labels too: two threads crawl on a busy CPU
        folder = Path(args.out)
        comparison = self.command_line(args) + f" --models {','.join(models)}"
        data = prepare_data(base)
        if any(m != "sdcnn" for m in models):
            attach_labels(data, base.k, base.label_n, base.seed, progress=True)
        for model in models:
            config = replace(base, objective=model)
            print(f"-- {model}", flush=True)
            result = train(config, progress=True, data=data)
            out = folder / COMPARISON_FILES.get(model, f"{model}.pt")
            single = ModelTrainer(model, "", objective=model, k=base.k)
            args_one = argparse.Namespace(**{**vars(args), "out": out})
            if model == "sdcnn":
                del args_one.label_n  # the self-supervised run makes no labels
            save_result(result, config, out, single.command_line(args_one),
                        extra={"comparison_command": comparison})
            print(report_line(out, result), flush=True)
        return 0


SUPERVISED_HELP = {
    "mse": "mean squared error", "mae": "mean absolute error", "huber": "Huber",
    "poisson": "Poisson negative log-likelihood", "wing": "Wing",
    "berhu": "reverse Huber (berHu)", "barron": "Barron's general robust loss",
}
# Models `labflow train` can train. The default comes first.
TRAINERS: dict[str, Any] = {
    "sdcnn": ModelTrainer("sdcnn", "train the self-supervised SDCNN on synthetic film masks"),
    "sdcnn-paper": ModelTrainer("sdcnn-paper", "train the paper's 8-layer network "
                                "(self-supervised; use reduced widths on a CPU)",
                                arch="sdcnn-paper", k=3),
    **{name: ModelTrainer(name, f"supervised baseline: {text} on random-search labels",
                          objective=name, k=3)
       for name, text in SUPERVISED_HELP.items()},
    "comparison": ComparisonTrainer(),
}


class TrainCommand:
    help = "train a pose-prediction model (labflow train MODEL --help)"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        sub = parser.add_subparsers(dest="model", metavar="MODEL")
        for name, trainer in TRAINERS.items():
            trainer.configure(sub.add_parser(name, help=trainer.help))

    def run(self, args: argparse.Namespace) -> int:
        if not getattr(args, "model", None):
            raise UsageError(f"name a model to train: {', '.join(TRAINERS)}")
        return int(TRAINERS[args.model].run(args) or 0)
