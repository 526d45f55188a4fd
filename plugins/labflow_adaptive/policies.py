"""The built-in contact policies (:class:`~labflow.protocols.ContactPolicy`).

Each judges a film from its committed contacts (a contact counts when it is valid, measured
and finite, as for the ``film-maps`` analyser) and, when the film deserves more, asks the
placer for ``candidates`` poses and keeps the ones that add most: the farthest from the
film's contacts, or (``coverage``) those that cover most of what no contact covers.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.geometry import Pose
from labflow.protocols import FilmEvidence, Measurement, Placer
from labflow_adaptive.placement import distance_to_contacts, farthest, film_points, most_cover
from labflow_maps.analyser import usable_value
from labflow_maps.trend import local_prediction

log = logging.getLogger("labflow.adaptive")


class PolicyParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    value_field: str = Field("g_ph_S", description="measurement field the policy judges")
    count: int | None = Field(
        None, ge=1, description="extra contacts to ask for when it fires (None: max_extra)")
    candidates: int = Field(6, ge=1, le=50, description="poses asked of the placer to pick from")


class Policy:
    """What every built-in policy shares: fire on a reason, then pick where to add."""

    Params: type[PolicyParams] = PolicyParams

    def __init__(self, **options: Any) -> None:
        self.p = self.Params(**options)

    def reason(self, evidence: FilmEvidence) -> str:
        """Why the film deserves more contacts ('' when it does not)."""
        raise NotImplementedError

    def choose(self, evidence: FilmEvidence, candidates: list[Pose], n: int) -> list[Pose]:
        return farthest(candidates, touched(evidence.measurements), n)

    def extra_contacts(self, evidence: FilmEvidence, place: Placer,
                       max_extra: int) -> list[Pose]:
        why = self.reason(evidence)
        return self.extras(evidence, place, max_extra, why) if why else []

    def extras(self, evidence: FilmEvidence, place: Placer, max_extra: int,
               why: str) -> list[Pose]:
        """The extra contacts for a film that deserves more, for reason ``why``."""
        n = min(max_extra, self.p.count or max_extra)
        chosen = self.choose(evidence, place(max(n, self.p.candidates)), n)
        log.info("film %s: %s: %d extra contact(s)", evidence.film.id, why, len(chosen))
        return chosen


def touched(measurements: Sequence[Measurement]) -> list[Pose]:
    """The poses the probe touched (a skipped contact never was)."""
    return [m.pose for m in measurements if m.status != "skipped"]


def counted(measurements: Sequence[Measurement], field: str) -> np.ndarray:
    values = np.array([usable_value(m, field) for m in measurements], float)
    return values[np.isfinite(values)]


# --- disagreement ---------------------------------------------------------------------------


class DisagreementParams(PolicyParams):
    rel_spread: float = Field(
        0.3, gt=0, description="the film's contacts disagree when (max - min) / median is above")
    noise_field: str | None = Field(
        None, description="a field holding each contact's 1-sigma noise in value_field's units; "
        "then they disagree only beyond `sigmas` times the noise of a difference too")
    sigmas: float = Field(3.0, gt=0, description="how many sigmas of noise a difference must pass")
    min_counted: int = Field(
        2, ge=0, description="fewer counted contacts than this fires too (a film left unsure)")


class DisagreementPolicy(Policy):
    """More contacts on a film whose contacts disagree beyond the measurement's noise."""

    Params = DisagreementParams
    p: DisagreementParams

    def reason(self, evidence: FilmEvidence) -> str:
        p = self.p
        values = counted(evidence.measurements, p.value_field)
        if len(values) < p.min_counted:
            return f"{len(values)} counted contact(s), fewer than {p.min_counted}"
        if len(values) < 2:
            return ""
        median = float(np.median(values))
        if median == 0:
            return ""
        spread = float(values.max() - values.min())
        rel = spread / abs(median)
        if rel <= p.rel_spread:
            return ""
        if p.noise_field is not None:
            noise = counted(evidence.measurements, p.noise_field)
            sigma = float(np.sqrt(np.mean(noise ** 2))) if len(noise) else 0.0
            if spread <= p.sigmas * math.sqrt(2) * sigma:
                return ""
        return f"contacts disagree by {rel:.2f}x their median (> {p.rel_spread:g})"


# --- coverage -------------------------------------------------------------------------------


class CoverageParams(PolicyParams):
    radius_mm: float = Field(
        1.5, gt=0, description="a point of the film is covered this near a contact segment")
    max_uncovered: float = Field(
        0.4, ge=0, lt=1, description="fires when more of the film's area than this is uncovered")
    probe_mm: float = Field(4.5, gt=0, description="contact segment length")


class CoveragePolicy(Policy):
    """More contacts on a film a large part of which is far from every contact."""

    Params = CoverageParams
    p: CoverageParams

    def reason(self, evidence: FilmEvidence) -> str:
        p = self.p
        points = film_points(evidence.film.region)
        if not len(points):
            return ""
        far = distance_to_contacts(points, touched(evidence.measurements), p.probe_mm)
        share = float(np.mean(far > p.radius_mm))
        if share <= p.max_uncovered:
            return ""
        return (f"{share:.0%} of the film is over {p.radius_mm:g} mm from every contact "
                f"(> {p.max_uncovered:.0%})")

    def choose(self, evidence: FilmEvidence, candidates: list[Pose], n: int) -> list[Pose]:
        return most_cover(candidates, touched(evidence.measurements), n,
                          film_points(evidence.film.region), self.p.radius_mm, self.p.probe_mm)


# --- trend ----------------------------------------------------------------------------------


class TrendParams(PolicyParams):
    trend_key: str = Field("composition", description="film metadata key of the slide trend")
    ratio: float = Field(
        0.8, gt=0, lt=1, description="off the trend: a contact below this x what the films "
        "nearest in trend_key predict, or above 1/ratio x")
    neighbours: int = Field(8, ge=2, description="films nearest in the key that predict")
    min_films: int = Field(4, ge=2, description="fewest other films measured so far to judge")


class TrendPolicy(Policy):
    """More contacts on a film whose contacts read off the trend of the slide so far."""

    Params = TrendParams
    p: TrendParams

    def reason(self, evidence: FilmEvidence) -> str:
        p = self.p
        values = counted(evidence.measurements, p.value_field)
        if not len(values) or values.min() <= 0:
            return ""
        films = [(evidence.film, evidence.measurements), *evidence.slide]
        key = np.array([_number(f.metadata.get(p.trend_key)) for f, _ in films])
        medians = [counted(ms, p.value_field) for _, ms in films]
        log_med = np.array([math.log(np.median(v)) if len(v) and np.median(v) > 0 else math.nan
                            for v in medians])
        predicted = local_prediction(key, log_med, 0, p.neighbours, p.min_films)
        if predicted is None:
            return ""
        low, high = values.min() / math.exp(predicted), values.max() / math.exp(predicted)
        if low < p.ratio:
            return f"a contact reads {low:.2f}x the slide's trend (< {p.ratio:g})"
        if high > 1 / p.ratio:
            return f"a contact reads {high:.2f}x the slide's trend (> {1 / p.ratio:.3g})"
        return ""


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


# --- any ------------------------------------------------------------------------------------


class AnyParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    disagreement: dict[str, Any] | None = Field(
        default_factory=dict, description="its options (None: not asked)")
    coverage: dict[str, Any] | None = Field(None, description="its options (None: not asked)")
    trend: dict[str, Any] | None = Field(
        default_factory=dict, description="its options (None: not asked)")


class AnyPolicy:
    """The first of ``disagreement``, ``coverage`` and ``trend`` (those given) that fires
    decides, and places the extras its way."""

    Params = AnyParams

    def __init__(self, **options: Any) -> None:
        p = AnyParams(**options)
        kinds = {"disagreement": DisagreementPolicy, "coverage": CoveragePolicy,
                 "trend": TrendPolicy}
        self.policies: list[Policy] = [kind(**opts) for name, kind in kinds.items()
                                       if (opts := getattr(p, name)) is not None]

    def extra_contacts(self, evidence: FilmEvidence, place: Placer,
                       max_extra: int) -> list[Pose]:
        for policy in self.policies:
            why = policy.reason(evidence)
            if why:
                return policy.extras(evidence, place, max_extra, why)
        return []
