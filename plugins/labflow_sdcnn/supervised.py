"""The paper's seven supervised baselines: regression losses and the random-search labels.

Labels follow the paper: for each training film, the best of N = 100 random pose sets by the
spatially differentiable loss (:func:`.predictors.candidate_sets`, no gradient), with one
change in the baselines' favour: sets whose contacts all pass the core check come first, so a
label is valid wherever one of the N sets is (the loss alone picked an invalid set on about one
film in eight of those). Contacts are ordered left to right. The losses act on
the error between the network's k poses and the label's, elementwise, in canonical pixels for x
and y and degrees for yaw (the units the default parameters below are meant for, as pixels and
degrees were the paper's), then averaged per film.

The paper groups them as *conventional* (MSE, MAE, Huber, Poisson negative log-likelihood) and
*robust*, designed for spatial tasks (Wing, reverse Huber, Barron's general loss).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence

import numpy as np
import torch

HUBER_DELTA = 1.0  # px or deg: quadratic below, linear above
WING_W, WING_EPS = 10.0, 2.0  # Wing: log-shaped below w, linear above
BERHU_FRACTION = 0.2  # reverse Huber's threshold: this share of the batch's largest error
BARRON_ALPHA, BARRON_SCALE = 1.0, 1.0  # Barron's shape and scale (alpha = 1: pseudo-Huber)
POISSON_MIN_RATE = 1e-3  # a Poisson rate must be positive: predictions are floored here
_SAMPLES = 9  # points per segment in the labels' pre-filter


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target) ** 2


def mae(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target).abs()


def huber(pred: torch.Tensor, target: torch.Tensor, delta: float = HUBER_DELTA) -> torch.Tensor:
    a = (pred - target).abs()
    return torch.where(a <= delta, 0.5 * a**2, delta * (a - 0.5 * delta))


def poisson(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of ``target`` under a Poisson of rate ``pred``, less log(y!)."""
    rate = pred.clamp(min=POISSON_MIN_RATE)
    return rate - target * torch.log(rate)


def wing(pred: torch.Tensor, target: torch.Tensor, w: float = WING_W,
         eps: float = WING_EPS) -> torch.Tensor:
    a = (pred - target).abs()
    joint = w - w * math.log(1.0 + w / eps)  # makes the two pieces meet at |e| = w
    return torch.where(a < w, w * torch.log1p(a / eps), a - joint)


def berhu(pred: torch.Tensor, target: torch.Tensor,
          fraction: float = BERHU_FRACTION) -> torch.Tensor:
    """Reverse Huber: linear below c, quadratic above; c from the batch's largest error."""
    a = (pred - target).abs()
    c = (fraction * a.detach().max()).clamp(min=1e-6)
    return torch.where(a <= c, a, (a**2 + c**2) / (2 * c))


def barron(pred: torch.Tensor, target: torch.Tensor, alpha: float = BARRON_ALPHA,
           scale: float = BARRON_SCALE) -> torch.Tensor:
    """Barron's general robust loss for a fixed shape ``alpha`` (not 0 or 2) and ``scale``."""
    if alpha in (0.0, 2.0):
        raise ValueError("barron: alpha 0 and 2 are limits this form does not take")
    b = abs(alpha - 2.0)
    z = ((pred - target) / scale) ** 2
    return b / alpha * ((z / b + 1.0) ** (alpha / 2.0) - 1.0)


LOSSES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "mse": mse,
    "mae": mae,
    "huber": huber,
    "poisson": poisson,
    "wing": wing,
    "berhu": berhu,
    "barron": barron,
}
CONVENTIONAL = ("mse", "mae", "huber", "poisson")
ROBUST = ("wing", "berhu", "barron")
# The paper's claims for its SDCNN: relative gain in the median valid-pose rate.
PAPER_GAIN = {"robust": 0.200, "conventional": 0.162}


def order_contacts(poses: torch.Tensor) -> torch.Tensor:
    """Each film's contacts sorted left to right (canonical x), so that slot i of a label is
    always the same kind of contact; unordered labels ask every slot for the mean contact."""
    idx = poses[..., 0].argsort(dim=-1, stable=True)
    return torch.gather(poses, -2, idx[..., None].expand_as(poses))


def flip_half_turn(poses: torch.Tensor, grid: int) -> torch.Tensor:
    """Labels of a film turned by 180 degrees (a half turn keeps every yaw), re-ordered."""
    turned = torch.cat([grid - 1 - poses[..., :2], poses[..., 2:]], -1)
    return order_contacts(turned)


def label_film(f, region, px_rules, k: int, n: int, seed: int, index: int, loss) -> torch.Tensor:
    """One film's label: of its ``n`` random pose sets, the one of lowest loss among those
    whose every contact passes the core check, or the lowest-loss set when none does."""
    from labflow.geometry import Pose, check_contacts

    from .predictors import candidate_sets, score_sets

    prior = torch.from_numpy(f.prior)
    sets = candidate_sets(prior, k, n, seed, index, loss.yaw_range)
    scores = score_sets(loss, sets, prior, torch.tensor(f.probe_px), torch.tensor(f.sep_px))
    order = scores.argsort(stable=True)
    xy = f.to_input(sets[..., :2].double().numpy())  # (n, k, 2) mask px
    yaw = sets[..., 2].double().numpy()
    # A set can only pass if points along its segments clear the edge: a cheap necessary
    # condition (with half a pixel to spare), so the core check runs on few sets.
    ends = 0.5 * px_rules.contact_length * np.stack([np.cos(np.radians(yaw)),
                                                   np.sin(np.radians(yaw))], -1)
    along = np.linspace(-1.0, 1.0, _SAMPLES)[:, None]
    points = xy[..., None, :] + along * ends[..., None, :]  # (n, k, samples, 2)
    clear = region.signed_distance(points).reshape(len(sets), -1).min(1)
    possible = clear >= px_rules.edge_clearance - 0.5
    for j in order.tolist():
        if not possible[j]:
            continue
        poses = [Pose(float(x), float(y), float(t))
                 for (x, y), t in zip(xy[j], yaw[j], strict=True)]
        if all(check_contacts(poses, region, px_rules)):
            return sets[j]
    return sets[int(order[0])]


def make_labels(framed: Sequence, regions: Sequence, k: int, n: int = 100, seed: int = 0,
                rules=None, mm_per_px: float = 0.117, progress: bool = False) -> torch.Tensor:
    """The paper's stochastic labels for films ``framed`` (their core regions ``regions``,
    :func:`.framing.film_region`): per film, the best of ``n`` random pose sets by the loss,
    valid sets first (:func:`label_film`), contacts ordered left to right.
    (films, k, 3) float32, canonical px and degrees."""
    from labflow.geometry import ContactRules

    from .loss import PoseLoss

    rules = rules or ContactRules()
    px_rules = rules.in_units(1.0 / mm_per_px)
    loss = PoseLoss(yaw_range=(rules.yaw_min_deg, rules.yaw_max_deg))
    labels = []
    for i, (f, region) in enumerate(zip(framed, regions, strict=True)):
        labels.append(label_film(f, region, px_rules, k, n, seed, i, loss))
        if progress and (i + 1) % 500 == 0 or progress and i + 1 == len(framed):
            print(f"labels: {i + 1} of {len(framed)} films", file=sys.stderr, flush=True)
    return order_contacts(torch.stack(labels).float())


def supervised_loss(name: str, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-film mean of loss ``name`` over the k contacts' x, y and yaw: (B,)."""
    return LOSSES[name](pred, target).flatten(1).mean(1)
