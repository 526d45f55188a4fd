"""Planning graphs: the start and the nodes (mm, degrees), and reading GRAPH.json.

GRAPH.json (DESIGN.md section 5): ``{"start": [x, y] or [x, y, yaw_deg],
"nodes": [[x, y, yaw_deg], ...]}``. A start without a yaw is at yaw 0, where the head homes.
Every problem in a file is reported as one line naming the file and the place.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labflow.errors import UsageError


@dataclass(frozen=True)
class Graph:
    """A planning problem: the start (x, y, yaw) and n nodes as an (n, 3) array."""

    start: np.ndarray
    nodes: np.ndarray

    @property
    def poses(self) -> np.ndarray:
        """Start first, then the nodes: the rows and columns of a cost matrix."""
        return np.vstack([self.start, self.nodes])


def load_graph(path: str | Path) -> Graph:
    """Read and check GRAPH.json; raise :class:`UsageError` with one line on any problem."""
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"{name}: no such graph file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{name}: cannot read graph: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{name}: not valid JSON: {exc.msg} (line {exc.lineno}, "
                         f"column {exc.colno})") from None
    return parse_graph(data, name)


def parse_graph(data: Any, source: str = "graph") -> Graph:
    """Check a decoded GRAPH object and turn it into arrays."""
    if not isinstance(data, dict):
        raise UsageError(f"{source}: expected an object with 'start' and 'nodes'")
    if "start" not in data:
        raise UsageError(f"{source}: missing 'start' (the robot's position, [x, y] or "
                         "[x, y, yaw_deg])")
    if "nodes" not in data:
        raise UsageError(f"{source}: missing 'nodes' ([[x, y, yaw_deg], ...])")
    start = _pose(data["start"], f"{source}: 'start'", (2, 3))
    if len(start) == 2:
        start.append(0.0)
    raw_nodes = data["nodes"]
    if not isinstance(raw_nodes, list):
        raise UsageError(f"{source}: 'nodes' must be a list of [x, y, yaw_deg]")
    if not raw_nodes:
        raise UsageError(f"{source}: 'nodes' is empty: nothing to plan")
    nodes = [_pose(p, f"{source}: nodes[{i}]", (3,)) for i, p in enumerate(raw_nodes)]
    first_seen: dict[tuple[float, ...], int] = {}
    for i, p in enumerate(nodes):
        j = first_seen.setdefault(tuple(p), i)
        if j != i:
            raise UsageError(f"{source}: nodes[{j}] and nodes[{i}] are the same pose {p}; "
                             "each contact must be listed once")
    return Graph(np.array(start, float), np.array(nodes, float))


def _pose(value: Any, where: str, lengths: tuple[int, ...]) -> list[float]:
    shape = "[x, y] or [x, y, yaw_deg]" if 2 in lengths else "[x, y, yaw_deg]"
    ok = isinstance(value, list) and len(value) in lengths and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    )
    if not ok:
        raise UsageError(f"{where} must be {shape} (numbers), got {json.dumps(value)[:60]}")
    bad = [v for v in value if not math.isfinite(v)]
    if bad:
        raise UsageError(f"{where} holds a non-finite value ({bad[0]})")
    return [float(v) for v in value]
