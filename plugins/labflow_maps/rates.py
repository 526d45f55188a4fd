"""How well the non-uniformity flag finds a simulated slide's defects: detection and false alarms.

The truth is the simulator's: a film has at most one defect, a disc (``center``, ``radius``)
inside which G_ph falls by ``factor``. Three detection rates, from strict to fair:

* among **all defect films** analysed (a defect no contact touched is still a miss);
* among defect films where a counted contact **crossed** the defect (its segment passes within
  the defect's radius of its centre);
* among defect films where a counted contact lost at least ``loss`` of its line-averaged value
  to the defect (share of the segment inside the disc times 1 - 1/factor): the defects the
  measured values can show at all.

The false-alarm rate is over clean films with at least one counted contact (a film with no
value is never flagged, so counting it would flatter the rate).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from labflow.geometry import Pose, point_segment_distance


def _film_results(results: Mapping[str, Any] | Sequence[Mapping[str, Any]]
                  ) -> list[Mapping[str, Any]]:
    if isinstance(results, Mapping):
        return list(results["films"])
    return list(results)


def _segments(result: Mapping[str, Any], probe_mm: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ends of the film's counted contacts."""
    return [Pose(*pose).endpoints(probe_mm)
            for pose, v in zip(result["poses"], result["values"], strict=True)
            if v is not None and np.isfinite(v)]


def defect_loss(defect: Any, a: np.ndarray, b: np.ndarray, samples: int = 91) -> float:
    """Share of a contact's line-averaged value that a defect takes away."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    pts = a + t * (b - a)
    inside = np.hypot(*(pts - defect.center).T) < defect.radius
    return float(inside.mean()) * (1.0 - 1.0 / defect.factor)


def _rate(hits: int, n: int) -> float | None:
    return hits / n if n else None


def flag_rates(results: Mapping[str, Any] | Sequence[Mapping[str, Any]], truth_slide: Any,
               probe_mm: float = 4.5, loss: float = 0.25) -> dict[str, Any]:
    """Detection and false-alarm rates of ``results`` (``FilmMaps.analyse``'s dict, or a list
    of ``analyse_film`` dicts) against ``truth_slide`` (a ``labflow_sim`` slide, e.g. from
    ``labflow_sim.truth.load_slide``). Films the truth does not know are ignored."""
    truth = {f.id: f for f in truth_slide.films}
    tally = {k: 0 for k in ("defect", "detected", "crossed", "detected_crossed", "marked",
                            "detected_marked", "clean", "false_alarms")}
    missed: list[str] = []
    false_alarms: list[str] = []
    for r in _film_results(results):
        film = truth.get(r["film"])
        if film is None:
            continue
        flagged = bool(r["flagged"])
        segments = _segments(r, probe_mm)
        if film.defect is None:
            if segments:
                tally["clean"] += 1
                if flagged:
                    tally["false_alarms"] += 1
                    false_alarms.append(film.id)
            continue
        d = film.defect
        crossed = any(float(point_segment_distance(d.center, a, b)) < d.radius
                      for a, b in segments)
        marked = any(defect_loss(d, a, b) >= loss for a, b in segments)
        tally["defect"] += 1
        tally["detected"] += flagged
        tally["crossed"] += crossed
        tally["detected_crossed"] += crossed and flagged
        tally["marked"] += marked
        tally["detected_marked"] += marked and flagged
        if not flagged:
            missed.append(film.id)
    return {
        "defect_films": tally["defect"],
        "detection_rate": _rate(tally["detected"], tally["defect"]),
        "crossed_films": tally["crossed"],
        "detection_rate_crossed": _rate(tally["detected_crossed"], tally["crossed"]),
        "marked_films": tally["marked"],
        "detection_rate_marked": _rate(tally["detected_marked"], tally["marked"]),
        "clean_films": tally["clean"],
        "false_alarm_rate": _rate(tally["false_alarms"], tally["clean"]),
        "counts": tally,
        "missed": missed,
        "false_alarms": false_alarms,
    }
