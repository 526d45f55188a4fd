"""How a pipeline run's maps and flags compare with the simulator's truth (benchmarks only).

Pure functions of rasters, plus thin wrappers that read them from a ``labflow_sim`` slide:

* a film's **defect coverage**: the share of its area where the truth's defect weight is at
  least one half (the defect's nominal outline: for a disc, its radius). A film is a *defect
  film* when that share is at least :data:`DEFECT_AREA` (issue 21), *clean* when it has no
  defect at all, and *minor* in between (neither kind: flagging it is neither a hit nor a
  false alarm);
* a map's **relative RMSE** against the truth's G_ph over the film's area: the RMS of
  (map - truth) over the map cells that lie on the true film, over the truth's mean there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from labflow.protocols import Film

DEFECT_AREA = 0.10  # a defect covering this share of a film makes it a defect film
Kind = Literal["defect", "minor", "clean"]


def coverage(weight: np.ndarray, inside: np.ndarray) -> float:
    """Share of the ``inside`` cells whose defect ``weight`` (0..1) is at least 0.5."""
    inside = np.asarray(inside, bool)
    if not inside.any():
        return 0.0
    return float((np.asarray(weight, float)[inside] >= 0.5).mean())


def film_kind(defect_share: float | None) -> Kind:
    """Defect, minor or clean, from the truth's coverage (None: the film has no defect)."""
    if defect_share is None:
        return "clean"
    return "defect" if defect_share >= DEFECT_AREA else "minor"


def relative_rmse(mapped: np.ndarray, truth: np.ndarray, on_film: np.ndarray) -> float | None:
    """RMS of ``mapped - truth`` over the cells ``on_film`` where the map has a value, over the
    truth's mean there; None when no such cell has a value or the truth's mean is not > 0."""
    mapped = np.asarray(mapped, float)
    keep = np.asarray(on_film, bool) & np.isfinite(mapped)
    if not keep.any():
        return None
    truth = np.asarray(truth, float)[keep]
    scale = float(truth.mean())
    if scale <= 0:
        return None
    return math.sqrt(float(np.mean((mapped[keep] - truth) ** 2))) / scale


# --- reading them off a simulated slide ---------------------------------------------------------


def defect_share(slide: Any, index: int) -> float | None:
    """Coverage of ``slide.films[index]``'s defect on the truth raster (None: no defect).

    The raster's ``degraded`` field is the defect weight times the kind's appearance scale
    (``labflow_sim.maps``: 0.5 for a degraded patch, 0.15 for pinholes)."""
    film = slide.films[index]
    if film.defect is None:
        return None
    m = slide.maps
    rows, cols = m.window(film.center, film.outline.r_max)
    scale = 0.5 if film.defect.kind == "degraded" else 0.15
    return coverage(m.degraded[rows, cols] / scale, m.label[rows, cols] == index + 1)


def map_rmse(slide: Any, index: int, film_map: Mapping[str, Any]) -> float | None:
    """:func:`relative_rmse` of an analyser's film map (``analyse_film``'s ``map``: values,
    mask, origin and cell size, in the frame of the slide as imaged) against
    ``slide.films[index]``'s true G_ph."""
    from labflow.geometry import PixelFrame

    values = np.asarray(film_map["values"], float)
    ii, jj = np.nonzero(np.asarray(film_map["mask"], bool))
    if len(ii) == 0:
        return None
    frame = PixelFrame(tuple(film_map["origin_mm"]), float(film_map["mm_per_px"]))
    pts = frame.to_mm(np.column_stack([jj, ii]).astype(float))
    on_film = slide.film_index_at(pts) == index
    return relative_rmse(values[ii, jj], slide.g_ph_at(pts), on_film)


def judge_slide(slide: Any, films: Sequence[Film], results: Sequence[Mapping[str, Any]]
                ) -> list[dict[str, Any]]:
    """One row per analysed film that lies on a true film (the truth's film under the
    centroid labflow found for it): its kind, defect coverage, flag, map RMSE and counted
    contacts. Joined by place, not by name, so a misnamed film is still judged as what it is.
    """
    centroids = {f.id: f.centroid for f in films}
    rows = []
    for r in results:
        centroid = centroids.get(r["film"])
        if centroid is None:
            continue
        index = int(slide.film_index_at(np.asarray(centroid, float)))
        if index < 0:
            continue
        share = defect_share(slide, index)
        rows.append({
            "film": r["film"],
            "truth_film": slide.films[index].id,
            "kind": film_kind(share),
            "defect_share": share,
            "flagged": bool(r["flagged"]),
            "counted": int(r["n"]),
            "rmse": map_rmse(slide, index, r["map"]),
        })
    return rows
