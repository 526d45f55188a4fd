"""Synthetic film masks for training and held-out testing, seeded and deterministic.

Each outline is star-shaped about its centre: a radius function of angle, stretched, turned,
scaled to an exact equivalent diameter and filled at sub-pixel precision on the predictors'
200 x 200 px, 0.117 mm/px crop. Families:

* ``drop``: near-round, a faint rim wobble (a plain drop-cast film);
* ``elongated``: stretched up to 1.6:1;
* ``squarish``: a superellipse, as when a drop wets a patterned pad;
* ``wobbly``: a rim with several harmonics of a few percent each;
* ``dented``: one or two smooth bites out of the rim;
* ``egg`` and ``peanut`` (two drops merged): only in the held-out mix, so the held-out
  films differ from the training ones in kind as well as in seed.

Film *n* of a set with seed *s* draws from ``default_rng([s, n])``: the same film whatever the
set size, order or process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .params import MODEL_CROP_PX, MODEL_MM_PER_PX

_N_VERTICES = 180
_PHI = np.linspace(0.0, 2 * math.pi, _N_VERTICES, endpoint=False)


@dataclass(frozen=True)
class FilmMix:
    """A distribution of films: outline families with weights, and a size range."""

    kinds: dict[str, float]
    diameter_mm: tuple[float, float]  # equivalent diameter range, drawn log-uniformly
    max_elongation: float = 1.6
    offset_px: float = 10.0  # how far the film's centre may sit from the crop's
    name: str = field(default="custom", compare=False)


# What the network trains on: round-ish films from just below the size where one contact
# fits (about 5.5 mm for a disc) to large ones, and the harder families.
TRAIN_MIX = FilmMix(
    {"drop": 0.3, "elongated": 0.2, "squarish": 0.15, "wobbly": 0.2, "dented": 0.15},
    diameter_mm=(5.0, 18.0),
    name="train",
)
# Held out: other seeds, a different mix (two families never trained on), sizes where three
# contacts fit on a round film (>= 5.6 mm), up to 16 mm.
HELD_OUT_MIX = FilmMix(
    {
        "drop": 0.15,
        "elongated": 0.15,
        "squarish": 0.1,
        "wobbly": 0.15,
        "dented": 0.15,
        "egg": 0.15,
        "peanut": 0.15,
    },
    diameter_mm=(6.5, 16.0),
    name="held-out",
)
# The simulator's ranges (issue 4): 4-8 mm, elongation <= 1.4, about 1 in 8 dented. Many of
# these films are too small for any 4.5 mm contact; figures on it need that caveat.
SIM_LIKE_MIX = FilmMix(
    {"drop": 0.5, "elongated": 0.25, "wobbly": 0.125, "dented": 0.125},
    diameter_mm=(4.0, 8.0),
    max_elongation=1.4,
    name="sim-like",
)
MIXES = {m.name: m for m in (TRAIN_MIX, HELD_OUT_MIX, SIM_LIKE_MIX)}
HELD_OUT_SEED = 1_000_003  # never used for training sets


@dataclass(frozen=True)
class SynthFilm:
    mask: np.ndarray  # (200, 200) bool
    kind: str
    diameter_mm: float


def _harmonics(rng: np.random.Generator, amplitude: float, orders: range) -> np.ndarray:
    r = np.ones_like(_PHI)
    for n in orders:
        a = amplitude * rng.uniform(0.3, 1.0) / math.sqrt(n)
        r += a * np.cos(n * _PHI + rng.uniform(0, 2 * math.pi))
    return r


def _dents(rng: np.random.Generator, r: np.ndarray, count: int) -> np.ndarray:
    for _ in range(count):
        at = rng.uniform(0, 2 * math.pi)
        width = rng.uniform(0.2, 0.5)
        depth = rng.uniform(0.12, 0.3)
        gap = np.angle(np.exp(1j * (_PHI - at)))
        r = r - depth * np.exp(-0.5 * (gap / width) ** 2)
    return r


def _peanut(rng: np.random.Generator) -> np.ndarray:
    """Radius of the union of two overlapping discs, seen from the midpoint of their centres."""
    c = rng.uniform(0.25, 0.55)  # half the centre distance, in disc radii
    rho2 = rng.uniform(0.8, 1.0)  # second disc's radius
    out = np.zeros_like(_PHI)
    for sign, rho in ((1.0, 1.0), (-1.0, rho2)):
        along = sign * c * np.cos(_PHI)
        across2 = (c * np.sin(_PHI)) ** 2
        out = np.maximum(out, along + np.sqrt(np.maximum(rho**2 - across2, 0.0)))
    return out


def _radius(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, float]:
    """Unit-scale radius function for a family, and its elongation."""
    faint = 0.02
    if kind == "drop":
        return _harmonics(rng, faint, range(2, 7)), rng.uniform(1.0, 1.15)
    if kind == "elongated":
        return _harmonics(rng, faint, range(2, 7)), rng.uniform(1.2, 1.6)
    if kind == "squarish":
        p = rng.uniform(3.0, 6.0)
        sq = (np.abs(np.cos(_PHI)) ** p + np.abs(np.sin(_PHI)) ** p) ** (-1.0 / p)
        return sq * _harmonics(rng, faint, range(2, 5)), rng.uniform(1.0, 1.3)
    if kind == "wobbly":
        return _harmonics(rng, rng.uniform(0.03, 0.06), range(2, 11)), rng.uniform(1.0, 1.25)
    if kind == "dented":
        r = _dents(rng, _harmonics(rng, faint, range(2, 7)), int(rng.integers(1, 3)))
        return r, rng.uniform(1.0, 1.25)
    if kind == "egg":
        r = 1.0 + rng.uniform(0.1, 0.25) * np.cos(_PHI)
        return r * _harmonics(rng, faint, range(2, 6)), rng.uniform(1.0, 1.2)
    if kind == "peanut":
        return _peanut(rng) * _harmonics(rng, faint, range(2, 6)), 1.0
    raise ValueError(f"unknown outline kind '{kind}'")


def _polygon_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def draw_film(
    rng: np.random.Generator,
    mix: FilmMix,
    size_px: int = MODEL_CROP_PX,
    mm_per_px: float = MODEL_MM_PER_PX,
) -> SynthFilm:
    """One film mask drawn from ``mix``."""
    kinds = list(mix.kinds)
    weights = np.array([mix.kinds[k] for k in kinds], float)
    kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
    lo, hi = mix.diameter_mm
    diameter = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    r, elong = _radius(rng, kind)
    elong = min(elong, mix.max_elongation)
    stretch = math.sqrt(elong)
    pts = np.column_stack([r * np.cos(_PHI) * stretch, r * np.sin(_PHI) / stretch])
    turn = rng.uniform(0, math.pi)
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    pts = pts @ rot.T
    target_area = math.pi * (diameter / mm_per_px) ** 2 / 4
    pts *= math.sqrt(target_area / _polygon_area(pts))
    # Keep the film inside the crop, shrinking the rare one that would not fit.
    room = 0.5 * size_px - 3.0
    reach = float(np.abs(pts).max())
    if reach > room:
        pts *= room / reach
        diameter *= room / reach
    slack = max(0.0, room - float(np.abs(pts).max()))
    offset = rng.uniform(-1, 1, 2) * min(mix.offset_px, slack)
    centre = np.array([(size_px - 1) / 2, (size_px - 1) / 2]) + offset
    shift = 4  # sub-pixel vertices for cv2.fillPoly
    poly = np.round((pts + centre) * (1 << shift)).astype(np.int32)
    mask = np.zeros((size_px, size_px), np.uint8)
    cv2.fillPoly(mask, [poly], 1, lineType=cv2.LINE_8, shift=shift)
    return SynthFilm(mask.astype(bool), kind, diameter)


def make_films(mix: FilmMix, n: int, seed: int, start: int = 0) -> list[SynthFilm]:
    """Films ``start .. start + n - 1`` of the set (``mix``, ``seed``)."""
    return [draw_film(np.random.default_rng([seed, i]), mix) for i in range(start, start + n)]
