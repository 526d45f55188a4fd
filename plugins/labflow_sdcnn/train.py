"""Training on synthetic film masks: the self-supervised SDCNN and the supervised baselines.

Self-supervised (``labflow train sdcnn``): no labels; the loss of :mod:`.loss` scores the
network's poses on each film's precomputed prior, and its gradient flows back through the
soft-pixel rendering into the weights. Each sample draws its own k (1 to 6), so one network
serves every k. Supervised (``labflow train mse`` and the other baselines): the same loop and
optimiser against the paper's random-search labels (:mod:`.supervised`), at one k. Seeded and
deterministic: the same seed and thread count give the same weights.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labflow.geometry import ContactRules, Pose

from .framing import frame_mask
from .params import TrainConfig
from .shapes import TRAIN_MIX, FilmMix, make_films

# How often each k is trained: k = 3 (the default) most, then the hard, tightly packed 5 and 6.
K_WEIGHTS = (0.1, 0.1, 0.25, 0.15, 0.2, 0.2)
VAL_K = 3


@dataclass
class FilmData:
    """Framed films as tensors, ready for the network and the loss."""

    image: Any  # (N, 2, G, G) float16
    prior: Any  # (N, L, L) float16
    scalars: Any  # (N, 2)
    probe: Any  # (N,)
    sep: Any  # (N,)
    frames: list = field(default_factory=list)  # Framed, kept for mapping back
    masks: list = field(default_factory=list)
    labels: Any = None  # (N, k, 3) supervised targets, canonical px and degrees

    def __len__(self) -> int:
        return int(self.image.shape[0])


def build_data(masks: Sequence[np.ndarray], mm_per_px: float, rules: ContactRules,
               keep_masks: bool = False) -> FilmData:
    import torch

    frames = [frame_mask(m, mm_per_px, rules) for m in masks]
    if any(f is None for f in frames):
        raise ValueError("a training mask holds no film")
    return FilmData(
        image=torch.from_numpy(np.stack([f.image for f in frames])).half(),
        prior=torch.from_numpy(np.stack([f.prior for f in frames])).half(),
        scalars=torch.from_numpy(np.stack([f.scalars for f in frames])),
        probe=torch.tensor([f.probe_px for f in frames]),
        sep=torch.tensor([f.sep_px for f in frames]),
        frames=frames,
        masks=list(masks) if keep_masks else [],
    )


@dataclass
class Dataset:
    """A training run's films, framed once: shared by every model of a comparison."""

    train: FilmData
    val: FilmData
    val_regions: list


def prepare_data(config: TrainConfig, mix: FilmMix = TRAIN_MIX) -> Dataset:
    """``config.images`` films of ``mix`` (seed ``config.seed``), the last share for validation."""
    from .framing import film_region

    rules = ContactRules()
    masks = [f.mask for f in make_films(mix, config.images, config.seed)]
    n_val = max(1, int(round(config.images * config.val_split)))
    val = build_data(masks[-n_val:], config.mm_per_px, rules, keep_masks=True)
    # The training masks are kept too: the supervised labels are checked on them.
    return Dataset(build_data(masks[:-n_val], config.mm_per_px, rules, keep_masks=True), val,
                   [film_region(m) for m in val.masks[: config.val_films]])


def attach_labels(data: Dataset, k: int, n: int, seed: int, labels=None,
                  progress: bool = False):
    """Give both splits the paper's random-search labels (computed unless ``labels``, the
    training films' then the validation films', is given); returns all labels."""
    import torch

    from .supervised import make_labels

    if labels is None:
        from .framing import film_region

        frames = data.train.frames + data.val.frames
        masks = data.train.masks + data.val.masks
        labels = make_labels(frames, [film_region(m) for m in masks], k, n, seed,
                             progress=progress)
    if tuple(labels.shape) != (len(data.train) + len(data.val), k, 3):
        raise ValueError(f"labels of shape {tuple(labels.shape)} do not fit these films")
    data.train.labels, data.val.labels = labels[: len(data.train)], labels[len(data.train) :]
    return torch.as_tensor(labels)


@dataclass
class TrainResult:
    net: Any
    history: list[dict[str, Any]]
    best_epoch: int
    best_val_loss: float
    val_valid_rate: float
    seconds: float
    stopped: str


def batch_loss(net, loss_fn, data: FilmData, idx, k, flip=None):
    """Terms of the spatially differentiable loss on films ``idx`` with per-film ``k``;
    optional 180 deg turn."""
    from .loss import slot_mask

    image, prior = _turned(data.image[idx].float(), flip), _turned(data.prior[idx].float(), flip)
    poses = net(image, data.scalars[idx], k)
    slots = slot_mask(k, poses.shape[1])
    return loss_fn(poses, prior, data.probe[idx], data.sep[idx], slots)


def _turned(x, flip):
    """Images (B, ..., H, W) turned by 180 degrees where ``flip``: a half turn keeps every
    segment angle, so it is a free, exact augmentation."""
    import torch

    if flip is None:
        return x
    shape = (-1,) + (1,) * (x.ndim - 1)
    return torch.where(flip.view(shape), x.flip(-1, -2), x)


class Objective:
    """What a model is trained to minimise, per film: the spatially differentiable loss
    (``"sdcnn"``) or a supervised loss against the films' labels (a key of ``LOSSES``)."""

    def __init__(self, name: str) -> None:
        from .loss import PoseLoss
        from .supervised import LOSSES

        if name != "sdcnn" and name not in LOSSES:
            raise ValueError(f"unknown training objective '{name}'")
        self.name = name
        self.supervised = name != "sdcnn"
        self.pose_loss = PoseLoss()

    def __call__(self, net, data: FilmData, idx, k, flip=None):
        if not self.supervised:
            return batch_loss(net, self.pose_loss, data, idx, k, flip).total
        import torch

        from .framing import GRID
        from .supervised import flip_half_turn, supervised_loss

        target = data.labels[idx]
        if flip is not None:
            target = torch.where(flip[:, None, None], flip_half_turn(target, GRID), target)
        pred = net(_turned(data.image[idx].float(), flip), data.scalars[idx], k)
        return supervised_loss(self.name, pred[:, : target.shape[1]], target)


def valid_rate(
    net, data: FilmData, regions, k: int, rules: ContactRules, mm_per_px: float
) -> float:
    """Raw valid-pose rate of the network's first k slots (core check, input pixels)."""
    import torch

    from .metrics import score_film

    n = len(regions)
    net.eval()
    with torch.no_grad():
        out = net(data.image[:n].float(), data.scalars[:n], torch.full((n,), k)).double().numpy()
    total = 0
    for f, mask, region, canon in zip(data.frames[:n], data.masks[:n], regions, out, strict=True):
        xy = f.to_input(canon[:k, :2])
        poses = [Pose(float(x), float(y), float(t)) for (x, y), t in zip(xy, canon[:k, 2],
                                                                          strict=True)]
        total += score_film(mask, poses, k, mm_per_px, rules, region).valid
    return total / (k * max(n, 1))


def build_net(config: TrainConfig):
    """A fresh, seeded network of ``config.arch``."""
    import torch

    from .network import ARCHS, SDCNN

    torch.manual_seed(config.seed)
    if config.arch == "sdcnn":
        return SDCNN(widths=config.widths, hidden=config.hidden, slots=len(K_WEIGHTS))
    if config.arch not in ARCHS:
        raise ValueError(f"unknown architecture '{config.arch}'")
    return ARCHS[config.arch](k=config.k or VAL_K, **config.arch_options)


def train(
    config: TrainConfig,
    mix: FilmMix = TRAIN_MIX,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    progress: bool = False,
    data: Dataset | None = None,
) -> TrainResult:
    """Train a network from scratch on ``config.images`` synthetic films of ``mix`` (or on
    ``data``, prepared from them), to minimise ``config.objective``."""
    import torch

    torch.set_num_threads(config.threads)
    t_start = time.monotonic()
    rules = ContactRules()
    data = data or prepare_data(config, mix)
    objective = Objective(config.objective)
    if objective.supervised and data.train.labels is None:
        attach_labels(data, config.k or VAL_K, config.label_n, config.seed, progress=progress)
    train_data, val_data, val_regions = data.train, data.val, data.val_regions
    fixed_k = config.k or (VAL_K if objective.supervised else None)
    val_k_used = fixed_k or VAL_K

    gen = torch.Generator().manual_seed(config.seed)
    k_probs = torch.tensor(K_WEIGHTS)

    def draw_k(n: int):
        if fixed_k:
            return torch.full((n,), fixed_k, dtype=torch.long)
        return 1 + torch.multinomial(k_probs, n, replacement=True, generator=gen)

    val_k = draw_k(len(val_data))
    net = build_net(config)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, len(train_data) // config.batch)
    total_steps = config.epochs * steps_per_epoch
    # OneCycleLR divides by its warm-up's length in steps less one, so a warm-up of exactly one
    # step (10 steps in all) divides by zero: warm up over two steps there.
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=config.lr, total_steps=total_steps, pct_start=0.2 if total_steps == 10 else 0.1
    )

    def validate() -> tuple[float, float]:
        net.eval()
        with torch.no_grad():
            per_film = [objective(net, val_data, idx, val_k[idx])
                        for idx in torch.arange(len(val_data)).split(256)]
        loss = float(torch.cat(per_film).mean())
        return loss, valid_rate(net, val_data, val_regions, val_k_used, rules, config.mm_per_px)

    val_loss, rate = validate()  # the untrained network, for reference
    history: list[dict[str, Any]] = [{"epoch": 0, "loss": None, "val_loss": val_loss,
                                        "val_valid_rate": rate, "minutes": 0.0}]
    best = (math.inf, -1, None, 0.0)
    stopped = "epochs"
    bar = _Bar(progress, config.epochs * steps_per_epoch)
    for epoch in range(config.epochs):
        net.train()
        order = torch.randperm(len(train_data), generator=gen)
        ks = draw_k(len(train_data))
        flips = torch.rand(len(train_data), generator=gen) < 0.5
        running = 0.0
        for step in range(steps_per_epoch):
            idx = order[step * config.batch : (step + 1) * config.batch]
            loss = objective(net, train_data, idx, ks[idx], flips[idx]).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            sched.step()
            running += float(loss.detach())
            bar.advance(f"epoch {epoch + 1} loss {running / (step + 1):.3f}")
        val_loss, rate = validate()
        row = {"epoch": epoch + 1, "loss": running / steps_per_epoch, "val_loss": val_loss,
               "val_valid_rate": rate, "minutes": (time.monotonic() - t_start) / 60}
        history.append(row)
        bar.note(f"epoch {epoch + 1} loss {row['loss']:.3f} val {val_loss:.3f} "
                 f"valid {rate:.3f}")
        if on_epoch:
            on_epoch(row)
        if val_loss < best[0] - 1e-4:
            best = (val_loss, epoch + 1, copy.deepcopy(net.state_dict()), rate)
        elif epoch + 1 - best[1] >= config.patience:
            stopped = f"early stop: no better validation loss for {config.patience} epochs"
            break
        if config.max_minutes and row["minutes"] >= config.max_minutes:
            stopped = f"time limit of {config.max_minutes:g} minutes"
            break
    bar.stop()
    net.load_state_dict(best[2])
    net.eval()
    return TrainResult(net, history, best[1], best[0], best[3], time.monotonic() - t_start,
                       stopped)


class _Bar:
    """A rich progress bar on a terminal; one printed line per epoch either way."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.live = None
        if enabled and sys.stdout.isatty():
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self.live = Progress(TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            self.live.start()
            self.task = self.live.add_task("train", total=total, info="")
        self.enabled = enabled

    def advance(self, info: str) -> None:
        if self.live:
            self.live.update(self.task, advance=1, info=info)

    def note(self, line: str) -> None:
        if self.live:
            self.live.console.print(line)
        elif self.enabled:
            print(line, flush=True)

    def stop(self) -> None:
        if self.live:
            self.live.stop()


def machine() -> dict[str, str]:
    """The CPU and torch a run used: bit-for-bit results hold only where these are the same
    (oneDNN and the BLAS pick kernels, and so rounding, by the CPU's instruction set)."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"cpu": model, "cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
            "torch": str(torch.__version__)}


def source_commit() -> str | None:
    """The git commit of the code that is training, ``+dirty`` with uncommitted changes;
    None outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def train_meta(config: TrainConfig, result: TrainResult, command: str) -> dict[str, Any]:
    return {
        "command": command,
        "commit": source_commit(),
        "machine": machine(),
        "config": asdict(config),
        "mix": TRAIN_MIX.name,
        "objective": config.objective,
        "best_epoch": result.best_epoch,
        "epochs_run": len(result.history) - 1,
        "best_val_loss": result.best_val_loss,
        "val_valid_rate_k3": result.val_valid_rate,
        "minutes": result.seconds / 60,
        "stopped": result.stopped,
        "date": dt.date.today().isoformat(),
        "torch": machine()["torch"],  # a str: TorchVersion would not load with weights_only
        "history": result.history,
    }


def save_result(result: TrainResult, config: TrainConfig, out: Path, command: str,
                extra: dict[str, Any] | None = None) -> None:
    from .network import save_weights

    meta = {**train_meta(config, result, command), **(extra or {})}
    save_weights(result.net, out, config.arch, meta)
