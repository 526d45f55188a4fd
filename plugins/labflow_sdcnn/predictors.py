"""Pose predictors: the SDCNN network, random search (the paper's label generator) and refine.

All share one pipeline: frame each film canonically, propose k poses there, map them back to
the mask's pixels (the *raw* poses), then repair them with the core check (the returned poses).
A returned pose is always valid; fewer than k come back, with a note, when fewer fit.

With ``fixed`` contacts (already on the film), the k poses asked for are new ones placed
around them: proposed with the fixed ones taking room (see :meth:`BasePredictor.propose_around`)
and repaired with the fixed ones counted as accepted, so each new pose clears them all.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labflow.errors import UsageError
from labflow.geometry import ContactRules, Pose, Verdict, check_films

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

    def propose_around(self, framed: Sequence[Framed], k: int,
                       fixed: Sequence[np.ndarray]) -> np.ndarray:
        """(films, k, 3) new poses (canonical) beside each film's ``fixed`` (f, 3) ones.

        The method proposes k + f poses, as if the film were empty, and the f nearest the
        fixed contacts give way to them, so the new ones fill the room the fixed ones leave.
        Where the method cannot serve k + f (more than its slots, or weights trained for one
        k only), it proposes what it can and a random search scored with the fixed contacts
        in place draws the rest.
        """
        out = np.full((len(framed), k, 3), np.nan)
        have = np.zeros(len(framed), int)
        by_count: dict[int, list[int]] = {}
        for i, f in enumerate(fixed):
            by_count.setdefault(len(f), []).append(i)
        for count, idx in by_count.items():
            n = self.proposal_k(k + count)
            if not n:
                continue
            for i, row in zip(idx, self.propose([framed[i] for i in idx], n), strict=True):
                new = give_way(row, fixed[i])[:k]
                out[i, : len(new)], have[i] = new, len(new)
        for i in map(int, np.flatnonzero(have < k)):
            got = int(have[i])
            obstacles = np.concatenate([fixed[i], out[i, :got]])
            out[i, got:] = random_search([framed[i]], k - got, FILL_N, seed=0, loss=self._loss(),
                                         start=i, fixed=[obstacles])[0][0]
        return out

    def proposal_k(self, total: int) -> int:
        """How many poses :meth:`propose` can give when ``total`` are wanted (0: none)."""
        return total if self.max_k is None else min(total, self.max_k)

    def _loss(self):
        from .loss import PoseLoss

        return PoseLoss(yaw_range=(self.rules.yaw_min_deg, self.rules.yaw_max_deg))

    # -- the shared pipeline ----------------------------------------------------------------

    def check_k(self, k: int) -> None:
        if k < 1 or (self.max_k is not None and k > self.max_k):
            top = f"1..{self.max_k}" if self.max_k else ">= 1"
            raise UsageError(f"k = {k} is out of range for predictor '{self.name}' ({top})")

    def predict_detailed(
        self, masks: Sequence[np.ndarray], k: int,
        fixed: Sequence[Sequence[Pose]] | None = None,
    ) -> list[FilmPrediction]:
        """Up to k valid poses per mask, in its pixels, with what was proposed and notes.

        ``fixed``: per mask, contacts already on the film (its pixels). Then the k poses are
        new ones that clear the fixed ones and each other; fixed ones are never returned.
        """
        if fixed is None:
            self.check_k(k)
        elif k < 1:  # beside fixed contacts any k is served (the search draws what slots miss)
            raise UsageError(f"k = {k} is out of range for predictor '{self.name}' (>= 1)")
        held = fixed_poses(fixed, len(masks))
        regions, framed = [], []
        for mask in masks:
            m = np.asarray(mask)
            if m.ndim != 2:
                raise UsageError(f"a film mask must be 2-D, got shape {m.shape}")
            regions.append(film_region(m))  # the core check's region, built once per film
            framed.append(frame_mask(m, self.mm_per_px, self.rules, regions[-1]))
        # The films present: their framing, region and fixed contacts.
        present = [(f, region, obstacles) for f, region, obstacles
                   in zip(framed, regions, held, strict=True) if f is not None]
        films = [f for f, _, _ in present]
        canon: np.ndarray = np.zeros((0, k, 3))
        if present and fixed is None:
            canon = self.propose(films, k)
        elif present:
            canon = self.propose_around(films, k, [f.to_canonical_poses(obstacles)
                                                   for f, _, obstacles in present])
        raw = [self._raw(f, c) for f, c in zip(films, canon, strict=True)]
        # The core check of every raw pose in one batch: the repair keeps those that pass.
        checked = check_films([(poses, region) for poses, (_, region, _)
                               in zip(raw, present, strict=True)],
                              self.px_rules, [obstacles for *_, obstacles in present])
        done = iter([self._finish(f, region, poses, obstacles, k, verdicts)
                     for (f, region, obstacles), poses, verdicts
                     in zip(present, raw, checked, strict=True)])
        return [next(done) if f is not None
                else FilmPrediction([], [], ["mask holds no film: no poses"]) for f in framed]

    def predict(
        self, masks: Sequence[np.ndarray], k: int,
        fixed: Sequence[Sequence[Pose]] | None = None,
    ) -> list[list[Pose]]:
        """Valid poses per mask, in its pixels; notes become :class:`PoseWarning` warnings."""
        results = self.predict_detailed(masks, k, fixed)
        for i, r in enumerate(results):
            for note in r.notes:
                warnings.warn(f"film {i}: {note}", PoseWarning, stacklevel=2)
        return [r.poses for r in results]

    @staticmethod
    def _raw(f: Framed, canon: np.ndarray) -> list[Pose]:
        """A film's proposals (canonical) in its mask's pixels; NaN for a non-finite one."""
        finite = np.isfinite(canon).all(1)
        xy = f.to_input(np.nan_to_num(canon[:, :2]))
        return [
            Pose(float(x), float(y), float(t)) if ok else Pose(float("nan"), 0.0, 0.0)
            for (x, y), t, ok in zip(xy, canon[:, 2], finite, strict=True)
        ]

    def _finish(self, f: Framed, region, raw: list[Pose], fixed: Sequence[Pose], k: int,
                checked: Sequence[Verdict]) -> FilmPrediction:
        notes = []
        if f.components > 1:
            notes.append(f"mask holds {f.components} separate regions: framed on the largest")
        for j, pose in enumerate(fixed):
            # Only a fixed contact off the film is news (a wrong frame?): one a little short of
            # the edge clearance on the resampled crop is expected now and then.
            if region.clearance(*pose.endpoints(self.px_rules.contact_length)) < 0:
                notes.append(f"fixed contact {j} leaves this film: new contacts still keep "
                             "clear of it")
        lost = sum(not p.is_finite() for p in raw)
        if lost:
            notes.append(f"{lost} proposed pose(s) were not finite: replaced")
        poses = repair(raw, region, self.px_rules, fixed=fixed, checked=checked)
        if len(poses) < k:
            area = f.area_px * self.mm_per_px**2
            beside = f" beside {len(fixed)} fixed" if fixed else ""
            notes.append(f"only {len(poses)} of {k} contacts fit on this film{beside} "
                         f"({area:.1f} mm^2, probe {self.rules.contact_length:g} mm)")
        return FilmPrediction(raw, poses, notes)


FILL_N = 100  # random pose sets drawn for the poses a method's slots cannot serve


def fixed_poses(fixed: Sequence[Sequence[Pose]] | None, films: int) -> list[list[Pose]]:
    """``fixed`` checked: one finite sequence of poses per film (none when ``fixed`` is None)."""
    if fixed is None:
        return [[] for _ in range(films)]
    if len(fixed) != films:
        raise UsageError(f"fixed contacts are given for {len(fixed)} film(s), not the "
                         f"{films} mask(s)")
    out = []
    for i, poses in enumerate(fixed):
        film = []
        for j, p in enumerate(poses):
            pose = p if isinstance(p, Pose) else None
            if pose is None or not pose.is_finite():
                raise UsageError(f"film {i}: fixed contact {j} is not a finite pose: {p!r}")
            film.append(pose)
        out.append(film)
    return out


def give_way(proposed: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """``proposed`` (m, 3) less, for each fixed pose (f, 3), the proposal nearest it.

    Non-finite proposals give way first (they would only be replaced); the rest by midpoint
    distance, the closest pair first. The others keep their order.
    """
    keep = np.ones(len(proposed), bool)
    bad = np.flatnonzero(~np.isfinite(proposed).all(1))[: len(fixed)]
    keep[bad] = False
    left = len(fixed) - len(bad)
    if left > 0 and keep.any():
        d = np.linalg.norm(proposed[:, None, :2] - fixed[None, :, :2], axis=-1)
        d[~keep] = np.inf
        for _ in range(min(left, int(keep.sum()))):
            r, c = np.unravel_index(int(np.argmin(d)), d.shape)
            keep[r] = False
            d[r, :], d[:, c] = np.inf, np.inf
    return proposed[keep]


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

    def proposal_k(self, total: int) -> int:
        # Weights trained at one k propose that many, whatever the total: the fixed contacts'
        # nearest give way, and the search draws any still missing.
        return int(self.trained_k) if self.trained_k is not None else super().proposal_k(total)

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
    start: int = 0, fixed: Sequence[np.ndarray] | None = None,
):
    """Best of ``n`` random pose sets per film by the loss: (films, k, 3) poses and losses.

    The sets are :func:`candidate_sets` (films numbered from ``start``); the paper's
    stochastic label generator scores them so. With ``fixed`` (per film, (f, 3) canonical
    poses already on it), each set is scored together with the fixed poses, so the k drawn
    ones fill the room those leave and keep clear of them.
    """
    import torch

    from .loss import PoseLoss

    loss = loss or PoseLoss()
    _, _, prior, probe, sep = film_tensors(framed)
    best = np.zeros((len(framed), k, 3))
    best_loss = np.zeros(len(framed))
    for i in range(len(framed)):
        sets = candidate_sets(prior[i], k, n, seed, start + i, loss.yaw_range)
        scored = sets
        if fixed is not None and len(fixed[i]):
            held = torch.as_tensor(fixed[i], dtype=sets.dtype)
            scored = torch.cat([sets, held.expand(n, -1, -1)], 1)
        scores = score_sets(loss, scored, prior[i], probe[i], sep[i], chunk)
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
        return random_search(framed, k, self.n, self.seed, self._loss())[0]

    def propose_around(self, framed: Sequence[Framed], k: int,
                       fixed: Sequence[np.ndarray]) -> np.ndarray:
        # The search itself takes obstacles: score each set with the fixed poses in place.
        return random_search(framed, k, self.n, self.seed, self._loss(), fixed=fixed)[0]


# --- refine ---------------------------------------------------------------------------------


def refine_poses(framed: Sequence[Framed], start: np.ndarray, steps: int, lr: float,
                 yaw_range: tuple[float, float],
                 fixed: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """A few Adam steps on the loss from ``start`` (canonical), yaw kept in range.

    With ``fixed`` (per film, (f, 3) canonical poses already on it) the loss sees them beside
    the moving poses, pinned: the moving ones are pushed off them and into the room left.
    """
    import torch

    from .loss import PoseLoss, slot_mask

    loss = PoseLoss(yaw_range=yaw_range)
    _, _, prior, probe, sep = film_tensors(framed)
    start = np.where(np.isfinite(start), start, np.array([GRID / 2, GRID / 2, yaw_range[0]]))
    poses = torch.tensor(start, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([poses], lr=lr)

    held = slots = None
    if fixed is not None and any(len(f) for f in fixed):
        # Films hold different numbers of fixed poses: pad them, and leave the pads out.
        most, k = max(len(f) for f in fixed), start.shape[1]
        held = torch.zeros(len(framed), most, 3)
        for i, f in enumerate(fixed):
            held[i, : len(f)] = torch.as_tensor(f, dtype=torch.float32)
        slots = slot_mask(torch.tensor([k + len(f) for f in fixed]), k + most)

    def total(p: torch.Tensor) -> torch.Tensor:
        if held is None:
            return loss(p, prior, probe, sep).total
        return loss(torch.cat([p, held], 1), prior, probe, sep, slots).total

    for _ in range(steps):
        opt.zero_grad()
        total(poses).sum().backward()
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

    def propose_around(self, framed: Sequence[Framed], k: int,
                       fixed: Sequence[np.ndarray]) -> np.ndarray:
        # The k + f layout the network proposes is refined as usual before the f nearest the
        # fixed contacts give way; the new poses are then refined again with the fixed pinned.
        start = super().propose_around(framed, k, fixed)
        yaw = (self.rules.yaw_min_deg, self.rules.yaw_max_deg)
        return refine_poses(framed, start, self.steps, self.lr, yaw, fixed=fixed)


PREDICTORS = {
    "sdcnn": SdcnnPredictor,
    "random-search": RandomSearchPredictor,
    "refine": RefinePredictor,
}
DEFAULT_PREDICTOR = "sdcnn"
