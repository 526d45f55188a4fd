"""Pose-prediction metrics, shared by the tests, the training progress and ``labflow bench poses``.

Every verdict comes from the core check on ``MaskRegion(mask)`` in the mask's pixel frame with
``ContactRules.in_units(1 / mm_per_px)``.

* valid-pose rate: valid poses / (k x films); a pose not returned counts as invalid;
* all-valid film rate: the share of films with all k poses valid;
* coverage: convex-hull area of the valid contacts' endpoints / film area;
* angular variance: population variance of the valid contacts' yaw, deg^2;
* ms per film: a predictor's whole ``predict`` (framing, network, check and repair) over a
  batch, divided by the films, on the CPU at the current torch thread count.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from labflow.geometry import ContactRules, MaskRegion, Pose, check_contacts


@dataclass(frozen=True)
class FilmScore:
    k: int
    valid: int
    coverage: float
    angular_var: float


@dataclass(frozen=True)
class Summary:
    films: int
    k: int
    valid_rate: float
    all_valid_rate: float
    coverage: float
    angular_var: float

    def row(self) -> list[float]:
        return [self.valid_rate, self.all_valid_rate, self.coverage, self.angular_var]


def hull_coverage(poses: Sequence[Pose], probe_px: float, film_area_px: float) -> float:
    """Convex-hull area of the contacts' endpoints over the film's area (same pixel units)."""
    if not poses or film_area_px <= 0:
        return 0.0
    ends = np.concatenate([np.stack(p.endpoints(probe_px)) for p in poses]).astype(np.float32)
    return float(cv2.contourArea(cv2.convexHull(ends))) / film_area_px


def score_film(
    mask: np.ndarray,
    poses: Sequence[Pose],
    k: int,
    mm_per_px: float,
    rules: ContactRules,
    region: MaskRegion | None = None,
) -> FilmScore:
    """Score one film's poses (input-mask pixels) against ``rules`` (mm)."""
    px_rules = rules.in_units(1.0 / mm_per_px)
    region = region if region is not None else MaskRegion(mask)
    verdicts = check_contacts(list(poses)[:k], region, px_rules)
    valid = [p for p, v in zip(poses, verdicts, strict=False) if v]
    area = float(np.count_nonzero(mask))
    angles = [p.theta_deg for p in valid]
    return FilmScore(
        k=k,
        valid=len(valid),
        coverage=hull_coverage(valid, px_rules.contact_length, area),
        angular_var=float(np.var(angles)) if len(angles) > 1 else 0.0,
    )


def summarise(scores: Sequence[FilmScore]) -> Summary:
    if not scores:
        return Summary(0, 0, 0.0, 0.0, 0.0, 0.0)
    k = scores[0].k
    return Summary(
        films=len(scores),
        k=k,
        valid_rate=sum(s.valid for s in scores) / sum(s.k for s in scores),
        all_valid_rate=float(np.mean([s.valid == s.k for s in scores])),
        coverage=float(np.mean([s.coverage for s in scores])),
        angular_var=float(np.mean([s.angular_var for s in scores])),
    )


@dataclass(frozen=True)
class Evaluation:
    raw: Summary
    repaired: Summary
    ms_per_film: float


def evaluate(
    predictor,
    masks: Sequence[np.ndarray],
    k: int,
    mm_per_px: float,
    rules: ContactRules,
    regions: Sequence[MaskRegion] | None = None,
) -> Evaluation:
    """Run ``predictor.predict_detailed`` once on all masks; score raw and repaired poses."""
    t0 = time.perf_counter()
    results = predictor.predict_detailed(masks, k)
    ms = (time.perf_counter() - t0) * 1000 / max(len(masks), 1)
    regions = regions if regions is not None else [MaskRegion(m) for m in masks]
    raw, fixed = [], []
    for mask, result, region in zip(masks, results, regions, strict=True):
        raw.append(score_film(mask, result.raw, k, mm_per_px, rules, region))
        fixed.append(score_film(mask, result.poses, k, mm_per_px, rules, region))
    return Evaluation(summarise(raw), summarise(fixed), ms)


def time_per_film(predictor, masks: Sequence[np.ndarray], k: int, repeats: int = 3) -> float:
    """Best-of-``repeats`` wall time of one batched ``predict`` call, ms per film."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.predict(masks, k)
        best = min(best, time.perf_counter() - t0)
    return best * 1000 / max(len(masks), 1)
