"""The spatially differentiable loss: contacts rendered as soft pixels on a smooth film prior.

Following the paper's construction, in the canonical frame (:mod:`.framing`):

* The film's measurable area (at least the edge clearance inside) is Gaussian-filtered once per
  image into a smooth prior ``I'``; it does not depend on the network.
* Each predicted contact is rendered as soft pixels: Gaussian peaks placed densely along its
  segment (summed in closed form: a Gaussian across the segment times a difference of error
  functions along it), then a sigmoid as a soft threshold.
* The loss is the negated, weighted sum of the objectives, plus penalties:

  - ``inside``: the contacts' soft pixels composed onto ``I'`` (the paper's coverage term),
    as the share of each contact on the measurable area;
  - ``coverage``: the share of the measurable area covered by the union of the contacts'
    footprints, each sized so that k of them could tile the film: it rewards spreading the
    contacts over the film, as a domain expert would (the paper's "unique contact" with the
    film's area);
  - ``angular``: the variance of the k yaw angles, over its largest possible value;
  - penalties for ``overlap`` (soft pixels of two contacts, widened to the separation rule,
    on the same pixel), for leaving the ``image`` and for leaving the ``yaw`` range.

All lengths are canonical pixels, angles degrees. Every term is per film, in about [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from .framing import GRID

_HALF_WIDTH = math.sqrt(2 * math.log(2))  # a unit Gaussian ridge is 0.5 this far out


@dataclass(frozen=True)
class LossWeights:
    """How much each term counts. Objectives are rewards; the rest are penalties."""

    inside: float = 20.0  # steep: a contact 4% over the edge costs more than all the spread
    coverage: float = 1.0
    angular: float = 0.25
    overlap: float = 4.0
    image: float = 10.0
    yaw: float = 10.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class Render:
    """Soft-pixel widths, canonical px."""

    contact_sigma: float = 0.5  # a contact's own soft pixels (composed onto the prior)
    gain: float = 10.0  # sigmoid steepness of the soft threshold
    taper: float = 0.3  # overlap peaks weaken towards the ends: crossings slide off the ends


@dataclass
class LossTerms:
    """Per-film values of each term and the total, shape (B,)."""

    total: torch.Tensor
    inside: torch.Tensor
    coverage: torch.Tensor
    angular: torch.Tensor
    overlap: torch.Tensor
    image: torch.Tensor
    yaw: torch.Tensor

    def means(self) -> dict[str, float]:
        return {k: float(v.detach().mean()) for k, v in vars(self).items()}


def _ridge(
    poses: torch.Tensor, length: torch.Tensor, sigma: torch.Tensor, grid: int, taper: float = 0.0
) -> torch.Tensor:
    """Gaussian peaks along each contact segment, summed in closed form; peak value 1.

    ``poses`` (B, K, 3) in grid px; ``length`` and ``sigma`` (B,) in grid px; returns
    (B, K, G, G). Coordinates are pre-scaled by 1 / (sqrt(2) sigma), so that the across
    profile is exp(-v^2) and the along profile a difference of erf.
    """
    coords = torch.arange(grid, dtype=poses.dtype, device=poses.device)
    t = torch.deg2rad(poses[..., 2])
    inv = 1.0 / (math.sqrt(2.0) * sigma.reshape(-1, 1, 1))
    c, s = torch.cos(t)[..., None] * inv, torch.sin(t)[..., None] * inv
    dx = coords - poses[..., 0, None]  # (B, K, G)
    dy = coords - poses[..., 1, None]
    u = (dx * c)[..., None, :] + (dy * s)[..., :, None]  # along the segment
    v = (dy * c)[..., :, None] - (dx * s)[..., None, :]  # across it
    half = (0.5 * length.reshape(-1, 1, 1) * inv)[..., None]
    # Clamped where erf and exp have long saturated: their slow underflow paths otherwise cost
    # most of the training time.
    along = 0.5 * (torch.erf((half - u).clamp(-5, 5)) + torch.erf((half + u).clamp(-5, 5)))
    ridge = along * torch.exp(-(v * v).clamp(max=30))
    if taper:
        ridge = ridge * (1.0 - taper * torch.clamp(u / half, -1.0, 1.0) ** 2)
    return ridge


def _soft(ridge: torch.Tensor, gain: float) -> torch.Tensor:
    """Sigmoid soft threshold at half height, rescaled to run from 0 to 1."""
    lo, hi = torch.sigmoid(torch.tensor(-0.5 * gain)), torch.sigmoid(torch.tensor(0.5 * gain))
    return (torch.sigmoid(gain * (ridge - 0.5)) - lo) / (hi - lo)


def footprint_radius(measurable_px: torch.Tensor, probe_px: torch.Tensor, k: torch.Tensor):
    """Radius r of k stadiums (a segment of the probe's length, grown by r) tiling the area."""
    per = measurable_px / k.clamp(min=1)
    return (-probe_px + torch.sqrt(probe_px**2 + math.pi * per)) / math.pi


class PoseLoss(torch.nn.Module):
    """The spatially differentiable loss of k contact poses on one film each.

    ``forward(poses, prior, probe_px, sep_px, slots)``: poses (B, K, 3) canonical px and
    degrees, prior (B, G, G), probe_px and sep_px (B,), slots (B, K) 1 for the slots in use
    (k of them). Returns :class:`LossTerms`.
    """

    def __init__(
        self,
        weights: LossWeights | None = None,
        render: Render | None = None,
        yaw_range: tuple[float, float] = (0.0, 44.0),
    ) -> None:
        super().__init__()
        self.weights = weights or LossWeights()
        self.render = render or Render()
        self.yaw_range = yaw_range

    def forward(
        self,
        poses: torch.Tensor,
        prior: torch.Tensor,
        probe_px: torch.Tensor,
        sep_px: torch.Tensor,
        slots: torch.Tensor | None = None,
    ) -> LossTerms:
        b, kmax, _ = poses.shape
        slots = torch.ones(b, kmax, dtype=poses.dtype) if slots is None else slots.to(poses.dtype)
        k = slots.sum(1)
        rnd, w = self.render, self.weights
        lo, hi = self.yaw_range

        # Render on the prior's grid, which may be coarser than the canonical one.
        res = prior.shape[-1]
        f = res / GRID
        on_grid = torch.cat([(poses[..., :2] + 0.5) * f - 0.5, poses[..., 2:]], -1)
        probe, sep = probe_px * f, sep_px * f
        prior4 = prior[:, None]

        # The paper's composition: each contact's soft pixels on the smooth prior.
        sigma = torch.full_like(probe, rnd.contact_sigma)
        soft = _soft(_ridge(on_grid, probe, sigma, res), rnd.gain)
        area = soft.sum((2, 3)).clamp(min=1e-6)
        inside_each = (soft * prior4).sum((2, 3)) / area
        inside = (inside_each * slots).sum(1) / k

        # Union of footprints over the measurable area.
        measurable = prior.sum((1, 2)).clamp(min=1.0)
        radius = torch.maximum(footprint_radius(measurable, probe, k), sep)
        feet = _soft(_ridge(on_grid, probe, radius / _HALF_WIDTH, res), rnd.gain)
        feet = feet * slots[..., None, None]
        union = 1.0 - torch.prod(1.0 - feet, dim=1)
        coverage = (union * prior).sum((1, 2)) / measurable

        # Angular variance of the in-range angles, over its maximum, (range / 2)^2.
        theta = poses[..., 2]
        clamped = theta.clamp(lo, hi)
        mean = (clamped * slots).sum(1) / k
        var = (((clamped - mean[:, None]) ** 2) * slots).sum(1) / k
        angular = var / (0.5 * (hi - lo)) ** 2

        # Overlap: contacts widened to 3/4 of the separation rule each, so a pair registers
        # before it breaks the rule.
        band = 0.75 * sep / _HALF_WIDTH
        wide = _soft(_ridge(on_grid, probe, band, res, taper=rnd.taper), rnd.gain)
        wide = wide * slots[..., None, None]
        # Shared soft pixels, in units of a square crossing of two bands: a crossing costs
        # about 1 whatever the probe's length, and a side-by-side overlap more.
        crossing = (2 * band * _HALF_WIDTH) ** 2
        shared = torch.einsum("bihw,bjhw->bij", wide, wide) / crossing[:, None, None]
        eye = torch.eye(kmax, dtype=poses.dtype)
        overlap = (shared * (1 - eye)).sum((1, 2)) / (2 * k)

        # Leaving the image: both ends and the midpoint, squared, over the grid side.
        t = torch.deg2rad(theta)
        step = 0.5 * probe_px[:, None, None] * torch.stack([torch.cos(t), torch.sin(t)], -1)
        ends = torch.stack([poses[..., :2] - step, poses[..., :2], poses[..., :2] + step], 2)
        out = torch.relu(-ends) + torch.relu(ends - (GRID - 1))
        image = ((out / GRID) ** 2).sum((2, 3))
        image = (image * slots).sum(1) / k

        yaw_out = torch.relu(lo - theta) + torch.relu(theta - hi)
        yaw = (((yaw_out / (hi - lo)) ** 2 + yaw_out / (hi - lo)) * slots).sum(1) / k

        total = (
            -w.inside * inside
            - w.coverage * coverage
            - w.angular * angular
            + w.overlap * overlap
            + w.image * image
            + w.yaw * yaw
        )
        return LossTerms(total, inside, coverage, angular, overlap, image, yaw)


def slot_mask(k: torch.Tensor | int, kmax: int, batch: int | None = None) -> torch.Tensor:
    """(B, kmax) with ones in the first k slots of each row."""
    k = torch.as_tensor(k)
    if k.ndim == 0:
        k = k.expand(batch or 1)
    return (torch.arange(kmax)[None, :] < k[:, None]).float()


__all__ = ["GRID", "LossTerms", "LossWeights", "PoseLoss", "Render", "slot_mask"]
