"""One image to films: segment, make films in mm, assign them to the layout, label them.

Shared by ``labflow segment`` and the ``segment`` pipeline stage, so both give the same films.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from labflow.errors import UsageError, first_problem
from labflow.protocols import Film
from labflow_vision.films import CROP_MM_PER_PX, CROP_PX, make_films
from labflow_vision.layout import Assignment, assign
from labflow_vision.rectify import PixelMap, local_scale

SIM_BENCH = "simulated-bench"  # the calibration shipped for the simulated lab's camera
SIM_BENCH_FILE = Path(__file__).with_name("sim_bench.json")
DEFAULT_SEGMENTER = "classical"


def load_calibration(spec: str | Path) -> Any:
    """A Calibration from a file, or the simulated bench's with ``"simulated-bench"``."""
    from labflow_vision.calibration import Calibration

    return Calibration.load(SIM_BENCH_FILE if str(spec) == SIM_BENCH else spec)


def make_segmenter(name: str = DEFAULT_SEGMENTER, params: dict | None = None) -> Any:
    """A registered segmenter; unknown names and bad params are one-line UsageErrors."""
    from pydantic import ValidationError

    from labflow.engine import instantiate
    from labflow.plugins import UnknownPluginError, get_registry

    try:
        factory = get_registry().get("segmenter", name)
    except UnknownPluginError as exc:
        raise UsageError(str(exc)) from None
    try:
        return instantiate(factory, dict(params or {}))
    except ValidationError as exc:
        raise UsageError(f"segmenter '{name}': {first_problem(exc)}") from None


@dataclass
class FilmResult:
    """Films in their final order; ``labels`` (image pixels) uses label i + 1 for films[i]."""

    labels: np.ndarray
    films: list[Film]
    warnings: list[str] = field(default_factory=list)
    assignment: Assignment | None = None


def find_films(pixels: np.ndarray, pixel_map: PixelMap, segmenter: Any, *,
               layout: Sequence[Any] | None = None, grid: Any = None,
               keep_unassigned: bool = False, crop_px: int = CROP_PX,
               crop_mm_per_px: float = CROP_MM_PER_PX,
               region_mm_per_px: float | None = None) -> FilmResult:
    """Segment a frame and build its films; with a layout, name them by it.

    Unassigned films (see :mod:`labflow_vision.layout`) are dropped unless
    ``keep_unassigned``; either way each is reported in ``warnings``.
    """
    seg = segmenter.find(pixels, 1.0 / local_scale(pixel_map, pixels.shape))
    films = make_films(seg, pixel_map, crop_px=crop_px, crop_mm_per_px=crop_mm_per_px,
                       region_mm_per_px=region_mm_per_px)
    warnings = list(seg.warnings)
    assignment = None
    if layout:
        assignment = assign(films, layout, grid)
        for film, why in assignment.unassigned:
            warnings.append(f"film {film.id} at ({film.centroid[0]:.2f}, {film.centroid[1]:.2f})"
                            f" mm not assigned: {why}")
        films = assignment.films + ([f for f, _ in assignment.unassigned]
                                    if keep_unassigned else [])
    # Relabel: label k in the output image is films[k - 1].
    lut = np.zeros(len(seg.films) + 1, np.uint16)
    out = []
    for k, film in enumerate(films, start=1):
        lut[film.metadata["label"]] = k
        out.append(replace(film, metadata={**film.metadata, "label": k}))
    return FilmResult(lut[seg.labels], out, warnings, assignment)


def check_scale(pixels: np.ndarray, pixel_map: Any) -> None:
    """A calibration only describes frames of the size it was made for."""
    size = getattr(pixel_map, "size", None)
    if size is not None and tuple(size) != (pixels.shape[1], pixels.shape[0]):
        raise UsageError(f"the image is {pixels.shape[1]}x{pixels.shape[0]} px but the "
                         f"calibration is for {size[0]}x{size[1]} px frames")
