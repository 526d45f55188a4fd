"""The spatially differentiable loss: rendering, and gradients that point the right way."""

from __future__ import annotations

import math

import pytest
import torch

from labflow_sdcnn.loss import LossWeights, PoseLoss, _ridge, _soft, footprint_radius, slot_mask

G = 32  # the loss grid
PROBE = 16.0  # canonical px (the loss maps canonical 64-px coordinates onto its grid)
SEP = 2.0


def square_prior(lo: int = 4, hi: int = 28) -> torch.Tensor:
    prior = torch.zeros(1, G, G)
    prior[:, lo:hi, lo:hi] = 1.0
    return prior


def grad_of(poses, prior=None, weights=None, slots=None):
    """d loss / d poses for one film."""
    p = torch.tensor([poses], dtype=torch.float32, requires_grad=True)
    loss = PoseLoss(weights or LossWeights())
    prior = square_prior() if prior is None else prior
    terms = loss(p, prior, torch.tensor([PROBE]), torch.tensor([SEP]), slots)
    terms.total.sum().backward()
    return p.grad[0], terms.means()


def only(**w: float) -> LossWeights:
    zero = dict.fromkeys(LossWeights().as_dict(), 0.0)
    return LossWeights(**{**zero, **w})


def test_soft_pixels_cover_the_segment_and_nothing_far_away():
    pose = torch.tensor([[[16.0, 16.0, 0.0]]])
    soft = _soft(_ridge(pose, torch.tensor([12.0]), torch.tensor([0.5]), G), 10.0)[0, 0]
    assert soft[16, 11:22].min() > 0.95  # along the segment, ends excluded
    assert soft[16, :8].max() < 0.05 and soft[16, 25:].max() < 0.05  # beyond its ends
    assert soft[20:, :].max() < 0.05  # across it
    # The soft area is about length x band width (band width ~ 2.35 sigma).
    assert float(soft.sum()) == pytest.approx(12 * 2.35 * 0.5, rel=0.35)


def test_footprints_of_k_stadiums_tile_the_area():
    area, probe, k = torch.tensor([600.0]), torch.tensor([10.0]), torch.tensor([3.0])
    r = footprint_radius(area, probe, k)
    assert float(k * (2 * r * probe + math.pi * r**2)) == pytest.approx(600.0, rel=1e-5)


def test_gradients_reach_every_network_weight():
    from labflow_sdcnn.network import SDCNN

    torch.manual_seed(0)
    net = SDCNN(widths=(4, 8, 8), hidden=16)
    image = torch.rand(3, 2, 64, 64)
    k = torch.tensor([1, 3, 6])
    poses = net(image, torch.tensor([[0.3, 0.03]] * 3), k)
    loss = PoseLoss()(poses, torch.rand(3, G, G), torch.full((3,), 20.0), torch.full((3,), 2.0),
                      slot_mask(k, 6))
    loss.total.mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_a_contact_over_the_edge_is_pulled_inside():
    # Canonical x = 50 puts the right end (x + 8) over the prior's edge at 2 * 28 = 56.
    grad, terms = grad_of([[50.0, 32.0, 0.0]], weights=only(inside=1.0))
    assert terms["inside"] < 0.99
    assert grad[0, 0] > 0  # descent lowers x: inwards


def test_two_overlapping_contacts_are_pushed_apart():
    grad, terms = grad_of([[32.0, 30.0, 10.0], [32.0, 31.0, 10.0]], weights=only(overlap=1.0))
    assert terms["overlap"] > 0
    assert grad[0, 1] > 0 and grad[1, 1] < 0  # the upper one goes up, the lower one down


def test_crossing_contacts_slide_apart_rather_than_sit_still():
    # Crossing at their middles, a pure overlap penalty would be flat; the taper is not.
    grad, _ = grad_of([[30.0, 32.0, 0.0], [34.0, 32.0, 40.0]], weights=only(overlap=1.0))
    assert grad[0, 0] > 0 and grad[1, 0] < 0  # apart along x


def test_coverage_spreads_stacked_contacts():
    grad, _ = grad_of([[32.0, 31.0, 0.0], [32.0, 33.0, 0.0]], weights=only(coverage=1.0))
    assert grad[0, 1] > 0 and grad[1, 1] < 0


def test_angular_variance_separates_angles_within_range():
    grad, terms = grad_of([[20.0, 20.0, 20.0], [44.0, 44.0, 24.0]], weights=only(angular=1.0))
    assert grad[0, 2] > 0 and grad[1, 2] < 0  # 20 goes down, 24 up
    # Beyond the range the angles earn nothing more.
    grad, _ = grad_of([[20.0, 20.0, -5.0], [44.0, 44.0, 50.0]], weights=only(angular=1.0))
    assert grad[:, 2].abs().max() == 0


def test_yaw_outside_the_range_is_brought_back():
    grad, terms = grad_of([[32.0, 20.0, 50.0], [32.0, 44.0, -6.0]], weights=only(yaw=1.0))
    assert terms["yaw"] > 0
    assert grad[0, 2] > 0 and grad[1, 2] < 0


def test_leaving_the_image_is_brought_back():
    grad, terms = grad_of([[70.0, -4.0, 0.0]], weights=only(image=1.0))
    assert terms["image"] > 0
    assert grad[0, 0] > 0 and grad[0, 1] < 0


def test_unused_slots_do_not_count():
    poses = [[32.0, 32.0, 10.0], [32.0, 32.0, 10.0]]  # the second would overlap the first
    _, one = grad_of(poses, slots=slot_mask(1, 2))
    _, single = grad_of(poses[:1])
    assert one["total"] == pytest.approx(single["total"], abs=1e-5)
    assert one["overlap"] == 0


def test_a_valid_spread_set_scores_better_than_an_invalid_one():
    loss = PoseLoss()
    prior, probe, sep = square_prior(), torch.tensor([PROBE]), torch.tensor([SEP])
    good = torch.tensor([[[20.0, 20.0, 0.0], [40.0, 32.0, 22.0], [24.0, 44.0, 44.0]]])
    stacked = torch.tensor([[[32.0, 32.0, 10.0], [32.0, 32.5, 10.0], [32.0, 33.0, 10.0]]])
    outside = torch.tensor([[[60.0, 20.0, 0.0], [40.0, 32.0, 22.0], [24.0, 44.0, 44.0]]])
    scores = [float(loss(p, prior, probe, sep).total) for p in (good, stacked, outside)]
    assert scores[0] < scores[1] and scores[0] < scores[2]
