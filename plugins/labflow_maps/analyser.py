"""The ``film-maps`` analyser: per-film maps, medians, spreads and non-uniformity flags, and the
slide's trend against a metadata key.

A contact's value counts when the contact is valid, its status is ``measured`` (a ``flagged``
contact was measured but is suspect) and the value is finite. Statistics with no value to work
on are None; arrays and per-pose lists hold NaN for a contact that does not count.

The non-uniformity flag looks for anomalously low regions (degradation, pinholes) from the
measured values alone, two ways:

* **within the film**: a contact reads below ``within_ratio`` times the median of the film's
  upper half of contacts (with two or three, the others; needs two counted contacts);
* **against the slide's trend** (in :meth:`FilmMaps.analyse` only, as it needs the other
  films): the film's lowest contact reads below ``trend_ratio`` times what the films nearest
  in ``trend_key`` predict for it. This catches a defect under all of a film's contacts.

Where the trend is known, a within-film low must also be low against it (below
``confirm_ratio`` times the prediction): a defect takes G_ph *down*, while a film whose other
contacts read high is smooth variation, not a defect.

The thresholds were chosen with ``labflow bench maps`` (docs/analysis.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.protocols import Film, Measurement
from labflow_maps.interpolate import (
    approximate_region,
    gaussian_map,
    line_average_map,
    region_raster,
)
from labflow_maps.trend import local_prediction, spearman

SPREAD = "MAD"  # the spread reported: median absolute deviation from the median (unscaled)


class FilmMapsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    value_field: str = Field("g_ph_S", description="measurement field to map")
    trend_key: str = Field("composition", description="film metadata key of the slide trend")
    probe_mm: float = Field(4.5, gt=0, description="contact segment length")
    mm_per_px: float | None = Field(
        0.1, gt=0, le=5, description="map resolution (None: the film mask's own)")
    sigma_mm: float = Field(1.0, gt=0, le=50, description="Gaussian kernel width")
    map_model: Literal["gaussian", "line-gp"] = Field(
        "gaussian", description="gaussian: kernel-weighted contact values; line-gp: a Gaussian "
        "process fitted to the contacts as line averages")
    gp_length_mm: float = Field(
        2.0, gt=0, le=50, description="line-gp: the Gaussian process's length scale")
    within_ratio: float = Field(
        0.85, gt=0, lt=1,
        description="flag a contact below this x the film's upper half of contacts")
    trend_ratio: float = Field(
        0.65, gt=0, lt=1,
        description="flag a film whose lowest contact is below this x the trend")
    confirm_ratio: float = Field(
        0.95, gt=0, le=100,
        description="a within-film low counts only below this x the trend (where known)")
    trend_neighbours: int = Field(
        8, ge=2, description="films nearest in the trend key that predict a film's value")
    min_trend_films: int = Field(4, ge=2, description="fewest other films for the trend check")


def usable_value(m: Measurement, field: str) -> float:
    """The measurement's value if it counts, else NaN."""
    if not m.valid or m.status != "measured":
        return math.nan
    v = m.fields.get(field)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def median_spread(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Median and MAD of the finite values; (None, None) when there is none."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None, None
    med = float(np.median(v))
    return med, float(np.median(np.abs(v - med)))


class FilmMaps:
    """``factory(**params)``: see :class:`FilmMapsParams`."""

    Params = FilmMapsParams

    def __init__(self, **params: Any) -> None:
        self.p = FilmMapsParams(**params)

    # --- one film -------------------------------------------------------------------------

    def analyse_film(self, film: Film, measurements: Sequence[Measurement]) -> dict[str, Any]:
        """Map, statistics and within-film flag of one film (its measurements are picked out
        of ``measurements`` by film id). The flag is provisional: :meth:`analyse` confirms it
        against the slide's trend."""
        p = self.p
        ms = sorted((m for m in measurements if m.film == film.id), key=lambda m: m.pose_index)
        values = np.array([usable_value(m, p.value_field) for m in ms], float)
        segments = np.array([m.pose.endpoints(p.probe_mm) for m in ms], float).reshape(-1, 2, 2)
        median, spread = median_spread(values)
        try:
            mask, frame = region_raster(film.region, p.mm_per_px)
            approximate = False
        except TypeError:  # no outline known (e.g. a store that kept none): a disc will do
            region = approximate_region(film.centroid, [m.pose for m in ms if m.valid],
                                        film.metadata, p.probe_mm)
            mask, frame = region_raster(region, p.mm_per_px)
            approximate = True
        if p.map_model == "line-gp":
            grid = line_average_map(mask, frame, segments, values, p.gp_length_mm)
        else:
            grid = gaussian_map(mask, frame, segments, values, p.sigma_mm)
        result: dict[str, Any] = {
            "film": film.id,
            "n": int(np.isfinite(values).sum()),
            "median": median,
            "spread": spread,
            "spread_kind": SPREAD,
            "flagged": False,
            "flag_reason": "",
            "within_ratio": None,
            "trend_ratio": None,
            "values": values.tolist(),
            "pose_index": [m.pose_index for m in ms],
            "poses": [m.pose.as_list() for m in ms],
            # An extra contact a contact policy asked for (the measure stage's ``adaptive``).
            "adaptive": [m.adaptive for m in ms],
            "metadata": dict(film.metadata),
            "map": {"values": grid, "mask": mask, "origin_mm": tuple(frame.origin),
                    "mm_per_px": float(frame.mm_per_px), "approximate": approximate},
        }
        result["within_ratio"] = within_ratio(values)
        if result["within_ratio"] is not None and result["within_ratio"] < p.within_ratio:
            result["flagged"] = True
            result["flag_reason"] = (
                f"contact {_lowest(result)} reads {result['within_ratio']:.3f}x the film's "
                f"upper contacts (< {p.within_ratio:g})")
        return result

    # --- one slide ------------------------------------------------------------------------

    def analyse(self, films: Sequence[Film], measurements: Sequence[Measurement]
                ) -> dict[str, Any]:
        """Every film of one slide, the trend against ``trend_key`` and the trend flag."""
        results = [self.analyse_film(f, measurements) for f in films]
        key = np.array([_number(r["metadata"].get(self.p.trend_key)) for r in results])
        med = np.array([math.nan if r["median"] is None else r["median"] for r in results])
        self._against_trend(results, key, med)
        has = np.isfinite(key) & np.isfinite(med)
        points = sorted([float(key[i]), float(med[i]), results[i]["film"]]
                        for i in np.nonzero(has)[0])
        rho = spearman([pt[0] for pt in points], [pt[1] for pt in points])
        return {"films": results,
                "trend": {"key": self.p.trend_key, "points": points, "spearman": rho}}

    def _against_trend(self, results: list[dict[str, Any]], key: np.ndarray,
                       median: np.ndarray) -> None:
        """Judge each film's lowest contact against the trend, and confirm within-film lows."""
        p = self.p
        with np.errstate(divide="ignore", invalid="ignore"):
            log_med = np.where(median > 0, np.log(median), np.nan)
        for j, r in enumerate(results):
            v = np.asarray(r["values"], float)
            if not np.isfinite(v).any():
                continue
            pred = local_prediction(key, log_med, j, p.trend_neighbours, p.min_trend_films)
            if pred is None:
                continue
            ratio = r["trend_ratio"] = float(np.nanmin(v)) / math.exp(pred)
            if r["flagged"] and ratio >= p.confirm_ratio:
                r["flagged"] = False
                r["flag_reason"] = ""
            if ratio < p.trend_ratio and not r["flagged"]:
                r["flagged"] = True
                r["flag_reason"] = (
                    f"contact {_lowest(r)} reads {ratio:.3f}x the slide's trend at "
                    f"{p.trend_key} {key[j]:.3g} (< {p.trend_ratio:g})")
            elif r["flagged"]:
                r["flag_reason"] += f", and {ratio:.3f}x the slide's trend"


def within_ratio(values: np.ndarray) -> float | None:
    """The lowest counted value over the median of the film's upper half of counted values
    (its n - n // 2 highest: with two or three values, the others).

    The upper half, not all the others: a film given extra contacts because they disagree
    often has a defect under several of them, and the median of all the others would then
    be a low one, hiding the defect. None with fewer than two values, or when the reference
    is not positive (a ratio to it would mean nothing).
    """
    v = np.sort(np.asarray(values, float)[np.isfinite(values)])
    if len(v) < 2:
        return None
    reference = float(np.median(v[len(v) // 2:]))
    return float(v[0] / reference) if reference > 0 else None


def _lowest(result: dict[str, Any]) -> int:
    """Pose index of the film's lowest counted contact."""
    return result["pose_index"][int(np.nanargmin(np.asarray(result["values"], float)))]


def _number(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x
