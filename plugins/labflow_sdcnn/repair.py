"""Validity repair: make every returned contact pass the core check, moving it as little as can be.

Validity is only ever decided by :func:`labflow.geometry.check_contact` on a
:class:`~labflow.geometry.MaskRegion` in the mask's pixel frame. The cheap geometry below merely
*ranks* candidate replacements so that the core check runs a few times, not thousands.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from labflow.geometry import (
    ContactRules,
    MaskRegion,
    Pose,
    Verdict,
    check_contact,
    segment_distance,
)

MAX_CHECKS = 40  # core checks tried per contact before it is given up
_SAMPLES = 7  # points per candidate segment for the ranking pre-filter
_ENDS_FIRST = (0, 6, 1, 5, 2, 4, 3)  # the order they are read in


def _candidates(region: MaskRegion, rules: ContactRules, step: float, yaw_step: float):
    """Poses on a grid over the film whose sampled points clear the edge: (n, 4) rows of
    x, y, theta_deg and the sampled clearance."""
    m = region.mask
    ox, oy = region.frame.origin
    ys, xs = np.mgrid[0 : m.shape[0] : step, 0 : m.shape[1] : step]
    pts = np.column_stack([xs.ravel() + ox, ys.ravel() + oy])
    pts = pts[region.signed_distance(pts) >= rules.edge_clearance]
    if len(pts) == 0:
        return np.zeros((0, 4))
    n_yaw = max(2, int(math.ceil((rules.yaw_max_deg - rules.yaw_min_deg) / yaw_step)) + 1)
    yaws = np.linspace(rules.yaw_min_deg, rules.yaw_max_deg, n_yaw)
    cand = np.column_stack([np.repeat(pts, len(yaws), 0), np.tile(yaws, len(pts))])
    t = np.radians(cand[:, 2])
    direction = np.column_stack([np.cos(t), np.sin(t)])
    along = np.linspace(-0.5, 0.5, _SAMPLES) * rules.contact_length
    # A candidate's clearance is the least of its points' signed distances. On a small film
    # most candidates fail at an end, so the ends are read first and only the survivors read
    # on: the same clearance for every candidate that passes, for a fraction of the reads.
    clear = np.full(len(cand), np.inf)
    alive = np.arange(len(cand))
    for j in _ENDS_FIRST:
        d = region.signed_distance(cand[alive, :2] + along[j] * direction[alive])
        clear[alive] = np.minimum(clear[alive], d)
        alive = alive[d >= rules.edge_clearance]
    return np.column_stack([cand[alive], clear[alive]])


def _far_enough(cand: np.ndarray, accepted: Sequence[Pose], rules: ContactRules) -> np.ndarray:
    keep = np.ones(len(cand), bool)
    if not accepted or len(cand) == 0:
        return keep
    t = np.radians(cand[:, 2])
    half = 0.5 * rules.contact_length * np.column_stack([np.cos(t), np.sin(t)])
    a, b = cand[:, :2] - half, cand[:, :2] + half
    for other in accepted:
        oa, ob = other.endpoints(rules.contact_length)
        keep &= segment_distance(a, b, oa[None], ob[None]) >= rules.min_separation
    return keep


def _first_passing(cand, cost, region, accepted, rules) -> Pose | None:
    """The lowest-cost candidate that passes the core check (trying at most MAX_CHECKS)."""
    for i in np.argsort(cost, kind="stable")[:MAX_CHECKS]:
        moved = Pose(float(cand[i, 0]), float(cand[i, 1]), float(cand[i, 2]))
        if check_contact(moved, region, accepted, rules):
            return moved
    return None


def repair(
    poses: Sequence[Pose],
    region: MaskRegion,
    rules: ContactRules,
    target: Pose | None = None,
    fixed: Sequence[Pose] = (),
    checked: Sequence[Verdict] | None = None,
) -> list[Pose]:
    """Contacts that all pass the core check, in order; each invalid one is moved to the
    nearest passing pose (tip displacement), or dropped when none passes.

    ``fixed`` are contacts already on the film: treated as accepted before the first pose, so
    every returned pose clears them; they are never returned themselves.

    ``rules`` are in the region's units (pixels). A non-finite pose is moved from ``target``
    (if given) instead, else the deepest candidates are tried. When nothing near passes, a
    finer grid is searched deepest first: on a film with barely room for a contact, the few
    poses that fit lie between the coarse grid's. The result may hold fewer poses than given.

    ``checked``: the verdicts of :func:`~labflow.geometry.check_contacts` on ``poses`` with
    ``fixed``, if already made (the predictors check a whole batch at once): the poses before
    the first failure are kept as they stand.
    """
    passed = 0
    while checked is not None and passed < len(poses) and checked[passed]:
        passed += 1
    accepted: list[Pose] = [*fixed, *poses[:passed]]
    coarse: np.ndarray | None = None
    fine: np.ndarray | None = None
    # The fine search ranks by depth alone, so with the same accepted contacts it would find
    # nothing again: remember how many were accepted when it last came up empty.
    fine_failed_at: int | None = None
    step = max(1.0, rules.min_separation / 2)
    tip = 0.5 * rules.contact_length * math.pi / 180.0  # tip travel per degree of yaw
    for pose in poses[passed:]:
        if pose.is_finite() and check_contact(pose, region, accepted, rules):
            accepted.append(pose)
            continue
        if coarse is None:
            coarse = _candidates(region, rules, step, yaw_step=4.0)
        want = pose if pose.is_finite() else target
        cand = coarse[_far_enough(coarse, accepted, rules)]
        if want is None or not want.is_finite():
            cost = -cand[:, 3]  # nothing to stay near: the deepest first
        else:
            yaw = np.clip(want.theta_deg, rules.yaw_min_deg, rules.yaw_max_deg)
            cost = np.hypot(cand[:, 0] - want.x, cand[:, 1] - want.y)
            cost += tip * np.abs(cand[:, 2] - yaw)
        moved = _first_passing(cand, cost, region, accepted, rules)
        if moved is None and fine_failed_at != len(accepted):
            if fine is None:
                fine = _candidates(region, rules, max(0.5, step / 2), yaw_step=2.0)
            cand = fine[_far_enough(fine, accepted, rules)]
            moved = _first_passing(cand, -cand[:, 3], region, accepted, rules)
            if moved is None:
                fine_failed_at = len(accepted)
        if moved is not None:
            accepted.append(moved)
    return accepted[len(fixed):]
