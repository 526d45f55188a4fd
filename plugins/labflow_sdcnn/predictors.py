"""Pose predictors: the SDCNN network, random search (the paper's label generator) and refine.

All share one pipeline: frame each film canonically, propose k poses there, map them back to
the mask's pixels (the *raw* poses), then repair them with the core check (the returned poses).
A returned pose is always valid; fewer than k come back, with a note, when fewer fit.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labflow.errors import UsageError
from labflow.geometry import ContactRules, Pose

from .framing import GRID, Framed, film_region, frame_mask
from .params import MODEL_MM_PER_PX, PaperParams, RandomSearchParams, RefineParams, SdcnnParams
from .repair import repair

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "sdcnn.pt"
MAX_K = 6  # slots of the shipped network


class PoseWarning(UserWarning):
    """Something the user should know about a film's poses (fewer than asked, no film...)."""


@dataclass
class FilmPrediction:
    """One film: what the method proposed, what passed (after repair), and notes."""

    raw: list[Pose]
    poses: list[Pose]
    notes: list[str] = field(default_factory=list)


class BasePredictor:
    """Frame, propose, map back, repair. Subclasses implement :meth:`propose`."""

    name = "base"
    max_k: int | None = None

    def __init__(
        self,
        mm_per_px: float = MODEL_MM_PER_PX,
        probe_mm: float = 4.5,
        edge_clearance_mm: float = 0.5,
        min_separation_mm: float = 0.5,
        yaw_min_deg: float = 0.0,
        yaw_max_deg: float = 44.0,
    ) -> None:
        if mm_per_px <= 0 or probe_mm <= 0:
            raise UsageError("mm per px and probe length must be positive")
        if yaw_max_deg < yaw_min_deg:
            raise UsageError(f"yaw range [{yaw_min_deg:g}, {yaw_max_deg:g}] is empty")
        self.mm_per_px = mm_per_px
        self.rules = ContactRules(probe_mm, edge_clearance_mm, min_separation_mm, yaw_min_deg,
                                  yaw_max_deg)
        self.px_rules = self.rules.in_units(1.0 / mm_per_px)

    # -- what subclasses provide ------------------------------------------------------------

    def propose(self, framed: Sequence[Framed], k: int) -> np.ndarray:
        """(films, k, 3) poses in canonical pixels and degrees; may hold NaN."""
        raise NotImplementedError

    # -- the shared pipeline ----------------------------------------------------------------

    def check_k(self, k: int) -> None:
        if k < 1 or (self.max_k is not None and k > self.max_k):
            top = f"1..{self.max_k}" if self.max_k else ">= 1"
            raise UsageError(f"k = {k} is out of range for predictor '{self.name}' ({top})")

    def predict_detailed(self, masks: Sequence[np.ndarray], k: int) -> list[FilmPrediction]:
        self.check_k(k)
        regions, framed = [], []
        for mask in masks:
            m = np.asarray(mask)
            if m.ndim != 2:
                raise UsageError(f"a film mask must be 2-D, got shape {m.shape}")
            regions.append(film_region(m))  # the core check's region, built once per film
            framed.append(frame_mask(m, self.mm_per_px, self.rules, regions[-1]))
        present = [f for f in framed if f is not None]
        proposals = iter(self.propose(present, k) if present else [])
        out = []
        for f, region in zip(framed, regions, strict=True):
            if f is None:
                out.append(FilmPrediction([], [], ["mask holds no film: no poses"]))
                continue
            out.append(self._finish(f, region, next(proposals), k))
        return out

    def predict(self, masks: Sequence[np.ndarray], k: int) -> list[list[Pose]]:
        """Valid poses per mask, in its pixels; notes become :class:`PoseWarning` warnings."""
        results = self.predict_detailed(masks, k)
        for i, r in enumerate(results):
            for note in r.notes:
                warnings.warn(f"film {i}: {note}", PoseWarning, stacklevel=2)
        return [r.poses for r in results]

    def _finish(self, f: Framed, region, canon: np.ndarray, k: int) -> FilmPrediction:
        notes = []
        if f.components > 1:
            notes.append(f"mask holds {f.components} separate regions: framed on the largest")
        finite = np.isfinite(canon).all(1)
        xy = f.to_input(np.nan_to_num(canon[:, :2]))
        raw = [
            Pose(float(x), float(y), float(t)) if ok else Pose(float("nan"), 0.0, 0.0)
            for (x, y), t, ok in zip(xy, canon[:, 2], finite, strict=True)
        ]
        if not finite.all():
            notes.append(f"{int((~finite).sum())} proposed pose(s) were not finite: replaced")
        poses = repair(raw, region, self.px_rules)
        if len(poses) < k:
            area = f.area_px * self.mm_per_px**2
            notes.append(f"only {len(poses)} of {k} contacts fit on this film "
                         f"({area:.1f} mm^2, probe {self.rules.contact_length:g} mm)")
        return FilmPrediction(raw, poses, notes)


def film_tensors(framed: Sequence[Framed]):
    """Stack framed films into the network's and the loss's tensors."""
    import torch

    image = torch.from_numpy(np.stack([f.image for f in framed]))
    scalars = torch.from_numpy(np.stack([f.scalars for f in framed]))
    prior = torch.from_numpy(np.stack([f.prior for f in framed]))
    probe = torch.tensor([f.probe_px for f in framed], dtype=torch.float32)
    sep = torch.tensor([f.sep_px for f in framed], dtype=torch.float32)
    return image, scalars, prior, probe, sep


# --- the network ----------------------------------------------------------------------------


class SdcnnPredictor(BasePredictor):
    """The self-supervised spatially differentiable CNN (default predictor)."""

    name = "sdcnn"
    batch = 256  # films per forward pass

    Params = SdcnnParams

    def __init__(self, weights: str | Path | None = None, **rules: float) -> None:
        super().__init__(**rules)
        from .network import load_weights

        path = Path(weights) if weights else DEFAULT_WEIGHTS
        net, self.meta = load_weights(path)
        self.weights_path = path
        self._use(net)

    def _use(self, net) -> None:
        from .network import fuse_for_inference

        self.max_k = int(getattr(net, "slots", MAX_K))
        # Weights trained at one k (the paper's way, and the comparison's) serve that k only.
        self.trained_k = (self.meta.get("config") or {}).get("k")
        self.net = fuse_for_inference(net)

    def check_k(self, k: int) -> None:
        if self.trained_k is not None and k != self.trained_k:
            raise UsageError(f"predictor '{self.name}' was trained for k = {self.trained_k} "
                             f"only, not k = {k}; the default sdcnn serves k = 1..{MAX_K}")
        super().check_k(k)

    def propose(self, framed: Sequence[Framed], k: int) -> np.ndarray:
        import torch

        image, scalars, *_ = film_tensors(framed)
        ks = torch.full((len(framed),), k, dtype=torch.long)
        outs = []
        b = self.batch
        with torch.inference_mode():
            for i in range(0, len(framed), b):
                outs.append(self.net(image[i : i + b], scalars[i : i + b], ks[i : i + b]))
        poses = torch.cat(outs)[:, :k].double().numpy()
        # Whatever the weights produce, nothing non-finite or far off the grid goes on.
        off = (np.abs(poses[..., :2] - GRID / 2) > GRID).any(-1)
        poses[~np.isfinite(poses).all(-1) | off] = np.nan
        return poses


class ComparisonPredictor(SdcnnPredictor):
    """A network of the equal-budget comparison (``sdcnn-equal`` and the seven supervised
    baselines): the default architecture, its weights shipped as ``weights/NAME.pt``."""

    def __init__(self, name: str, weights: str | Path | None = None, **rules: float) -> None:
        self.name = name
        path = Path(weights) if weights else WEIGHTS_DIR / f"{name}.pt"
        if not path.exists():
            raise UsageError(f"predictor '{name}': weights file {path} does not exist "
                             "(make it with labflow train comparison, docs/benchmarks.md)")
        super().__init__(path, **rules)


class PaperPredictor(SdcnnPredictor):
    """The paper's 8-layer network. With no weights file: full width, seeded random weights
    (0.92 billion of them, 3.7 GB), good for timing only; full-width weights are not shipped."""

    name = "sdcnn-paper"
    batch = 8  # its activations are large: 8 films of 80 x 196 x 196 floats is 100 MB

    Params = PaperParams

    def __init__(self, weights: str | Path | None = None, seed: int = 0, **rules: float) -> None:
        if weights:
            super().__init__(weights, **rules)
            return
        import torch

        from .network import PaperNet

        BasePredictor.__init__(self, **rules)
        warnings.warn("sdcnn-paper: no weights given, so random full-width weights: its "
                      "poses are only good for timing", PoseWarning, stacklevel=2)
        torch.manual_seed(seed)
        self.meta, self.weights_path = {"config": {"k": 3}, "untrained": True}, None
        self._use(PaperNet(k=3))


# --- random search --------------------------------------------------------------------------


def candidate_sets(prior, k: int, n: int, seed: int, index: int,
                   yaw_range: tuple[float, float]):
    """The ``n`` random pose sets random search draws for film ``index`` (canonical px and
    degrees, (n, k, 3)): midpoints uniform over the measurable area of ``prior`` (L, L), yaw
    uniform over the range. Film ``index`` has its own seeded generator, so a set searched in
    pieces draws what it would in one go."""
    import torch

    from .framing import LOSS_GRID

    gen = torch.Generator().manual_seed(seed * 1_000_003 + index)
    ys, xs = torch.nonzero(prior > 0.5, as_tuple=True)
    if len(xs) == 0:
        ys, xs = torch.nonzero(prior >= prior.max(), as_tuple=True)
    cell = GRID / LOSS_GRID
    lo, hi = yaw_range
    cells = torch.randint(len(xs), (n, k), generator=gen)
    jitter = torch.rand(n, k, 2, generator=gen)
    return torch.stack(
        [(xs[cells] + jitter[..., 0]) * cell - 0.5, (ys[cells] + jitter[..., 1]) * cell - 0.5,
         lo + (hi - lo) * torch.rand(n, k, generator=gen)], -1)


def score_sets(loss, sets, prior, probe: float, sep: float, chunk: int = 256):
    """The loss of each of ``sets`` (n, k, 3) on one film (its prior (L, L)): (n,)."""
    import torch

    scores = []
    with torch.no_grad():
        for j in range(0, len(sets), chunk):
            part = sets[j : j + chunk]
            m = len(part)
            scores.append(loss(part, prior.expand(m, -1, -1), probe.expand(m),
                               sep.expand(m)).total)
    return torch.cat(scores)


def random_search(
    framed: Sequence[Framed], k: int, n: int, seed: int = 0, loss=None, chunk: int = 256,
    start: int = 0,
):
    """Best of ``n`` random pose sets per film by the loss: (films, k, 3) poses and losses.

    The sets are :func:`candidate_sets` (films numbered from ``start``); the paper's
    stochastic label generator scores them so.
    """
    import torch

    from .loss import PoseLoss

    loss = loss or PoseLoss()
    _, _, prior, probe, sep = film_tensors(framed)
    best = np.zeros((len(framed), k, 3))
    best_loss = np.zeros(len(framed))
    for i in range(len(framed)):
        sets = candidate_sets(prior[i], k, n, seed, start + i, loss.yaw_range)
        scores = score_sets(loss, sets, prior[i], probe[i], sep[i], chunk)
        j = int(torch.argmin(scores))
        best[i], best_loss[i] = sets[j].double().numpy(), float(scores[j])
    return best, best_loss


class RandomSearchPredictor(BasePredictor):
    """Sample N random pose sets and keep the best by the loss; then repair."""

    name = "random-search"

    Params = RandomSearchParams

    def __init__(self, n: int = 100, seed: int = 0, **rules: float) -> None:
        super().__init__(**rules)
        self.n, self.seed = n, seed

    def propose(self, framed: Sequence[Framed], k: int) -> np.ndarray:
        from .loss import PoseLoss

        loss = PoseLoss(yaw_range=(self.rules.yaw_min_deg, self.rules.yaw_max_deg))
        return random_search(framed, k, self.n, self.seed, loss)[0]


# --- refine ---------------------------------------------------------------------------------


def refine_poses(framed: Sequence[Framed], start: np.ndarray, steps: int, lr: float,
                 yaw_range: tuple[float, float]) -> np.ndarray:
    """A few Adam steps on the loss from ``start`` (canonical), yaw kept in range."""
    import torch

    from .loss import PoseLoss

    loss = PoseLoss(yaw_range=yaw_range)
    _, _, prior, probe, sep = film_tensors(framed)
    start = np.where(np.isfinite(start), start, np.array([GRID / 2, GRID / 2, yaw_range[0]]))
    poses = torch.tensor(start, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([poses], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss(poses, prior, probe, sep).total.sum().backward()
        opt.step()
        with torch.no_grad():
            poses[..., 2].clamp_(*yaw_range)
    return poses.detach().double().numpy()


class RefinePredictor(SdcnnPredictor):
    """The network's poses, then a few gradient steps on the loss for each film, then repair."""

    name = "refine"

    Params = RefineParams

    def __init__(self, steps: int = 20, lr: float = 0.3, **kw) -> None:
        super().__init__(**kw)
        self.steps, self.lr = steps, lr

    def propose(self, framed: Sequence[Framed], k: int) -> np.ndarray:
        start = super().propose(framed, k)
        yaw = (self.rules.yaw_min_deg, self.rules.yaw_max_deg)
        return refine_poses(framed, start, self.steps, self.lr, yaw)


PREDICTORS = {
    "sdcnn": SdcnnPredictor,
    "random-search": RandomSearchPredictor,
    "refine": RefinePredictor,
}
DEFAULT_PREDICTOR = "sdcnn"
