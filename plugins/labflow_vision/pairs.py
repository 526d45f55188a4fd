"""Reading taught image/robot point pairs (YAML or JSON).

Three shapes are accepted. Pairs written out one by one:

    image_size: [1400, 900]          # optional: the camera frame the pixels belong to
    pairs:
      - {px: [212.4, 118.0], mm: [21.35, 14.02]}
      - {px: [705.1, 121.7], mm: [60.02, 13.87]}

a ``labflow motion jog`` recording (its ``points``, contact-point mm) with each mark's pixel
added under ``marks`` by label (points labelled ``touch...`` are touch-off points, not marks):

    points:
      - {label: m1, x: 21.35, y: 14.02, z: 1.0, yaw: 0.0}
    marks:
      m1: [212.4, 118.0]

and two parallel lists, as ``labflow sim fixtures`` writes them (``points.json``):

    {"image_px": [[212.4, 118.0], ...], "robot_mm": [[21.35, 14.02], ...]}
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labflow.errors import UsageError


@dataclass
class PairsFile:
    image_px: np.ndarray  # (n, 2) raw camera pixels
    robot_mm: np.ndarray  # (n, 2) robot frame
    image_size: tuple[int, int] | None = None


def _xy(value: object, where: str) -> list[float]:
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise UsageError(f"{where}: expected [x, y] numbers, got {value!r}")
    return [float(v) for v in value]


def read_pairs(path: str | Path) -> PairsFile:
    from labflow.userfiles import read_yaml

    p = Path(path)
    doc, lines = read_yaml(p, "pairs file")

    def at(*key: str | int) -> str:
        line = lines.get(tuple(key))
        return f"{p}:{line}" if line else str(p)

    if not isinstance(doc, dict):
        raise UsageError(f"{p}: expected a mapping with 'pairs' or 'image_px' and 'robot_mm'")
    size = None
    if doc.get("image_size") is not None:
        w, h = _xy(doc["image_size"], at("image_size"))
        size = (int(w), int(h))
    if "pairs" in doc:
        items = doc["pairs"]
        if not isinstance(items, list):
            raise UsageError(f"{at('pairs')}: 'pairs' must be a list of {{px, mm}} entries")
        px, mm = [], []
        for i, item in enumerate(items):
            if not isinstance(item, dict) or not {"px", "mm"} <= set(item):
                raise UsageError(f"{at('pairs', i)}: each pair needs 'px' and 'mm'")
            px.append(_xy(item["px"], at("pairs", i, "px")))
            mm.append(_xy(item["mm"], at("pairs", i, "mm")))
    elif "points" in doc and "marks" in doc:
        px, mm = _from_jog(doc, at)
    elif "image_px" in doc and "robot_mm" in doc:
        if not isinstance(doc["image_px"], list) or not isinstance(doc["robot_mm"], list):
            raise UsageError(f"{p}: 'image_px' and 'robot_mm' must be lists of [x, y]")
        px = [_xy(v, at("image_px", i)) for i, v in enumerate(doc["image_px"])]
        mm = [_xy(v, at("robot_mm", i)) for i, v in enumerate(doc["robot_mm"])]
        if len(px) != len(mm):
            raise UsageError(f"{p}: {len(px)} pixel points but {len(mm)} robot points")
    else:
        raise UsageError(f"{p}: expected 'pairs' (a list of {{px, mm}}), 'points' with "
                         "'marks', or 'image_px' and 'robot_mm'")
    return PairsFile(np.array(px, float).reshape(-1, 2), np.array(mm, float).reshape(-1, 2),
                     size)


def _from_jog(doc: dict, at: Callable[..., str]) -> tuple[list[list[float]], list[list[float]]]:
    """Pairs from a jog recording's points and the marks' pixels, matched by label."""
    points, marks = doc["points"], doc["marks"]
    if not isinstance(points, list) or not isinstance(marks, dict):
        raise UsageError(f"{at('points')}: 'points' must be a list and 'marks' a mapping")
    px, mm, seen = [], [], set()
    for i, point in enumerate(points):
        if not isinstance(point, dict) or not {"label", "x", "y"} <= set(point):
            raise UsageError(f"{at('points', i)}: each point needs 'label', 'x' and 'y'")
        label = str(point["label"])
        if label.startswith("touch"):
            continue
        if label not in marks:
            raise UsageError(f"{at('points', i)}: point '{label}' has no pixel under 'marks'")
        px.append(_xy(marks[label], at("marks", label)))
        mm.append(_xy([point["x"], point["y"]], at("points", i)))
        seen.add(label)
    unused = sorted(set(map(str, marks)) - seen)
    if unused:
        raise UsageError(f"{at('marks')}: mark(s) {', '.join(unused)} were never jogged to")
    return px, mm
