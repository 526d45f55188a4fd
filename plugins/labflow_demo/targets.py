"""`demo-targets`: circular films on the recipe's grid, each with k fixed contact poses."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.geometry import PolygonRegion, Pose
from labflow.protocols import Film, FilmSet, Plan, Target


class TargetParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    k: int = Field(6, ge=1, le=50, description="contact poses per film")
    radius_mm: float = Field(3.0, gt=0, description="film radius")


class DemoTargets:
    """A source stage: emits the films, then a serpentine plan over their fixed poses."""

    Params = TargetParams

    def __init__(self, k: int = 6, radius_mm: float = 3.0) -> None:
        self.k, self.radius = k, radius_mm

    def describe(self, graph: Any) -> str:
        return f"{len(graph.layout)} films x {self.k} fixed poses"

    def planned_contacts(self, graph: Any) -> int:
        return len(graph.layout) * self.k

    def films(self, layout: list[Any], pitch: float, origin: tuple[float, float]) -> list[Film]:
        out = []
        angles = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        for spec in layout:
            cx = origin[0] + (spec.col or 0) * pitch
            cy = origin[1] + (spec.row or 0) * pitch
            ring = np.column_stack(
                [cx + self.radius * np.cos(angles), cy + self.radius * np.sin(angles)]
            )
            out.append(Film(spec.id, PolygonRegion(ring), (cx, cy), dict(spec.metadata)))
        return out

    def poses(self, film: Film) -> list[Pose]:
        """k poses on a ring at half the radius, each pointing along its spoke."""
        cx, cy = film.centroid
        out = []
        for i in range(self.k):
            a = 2 * math.pi * i / self.k
            r = 0.5 * self.radius if self.k > 1 else 0.0
            out.append(Pose(cx + r * math.cos(a), cy + r * math.sin(a), math.degrees(a) % 180))
        return out

    async def run(
        self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Callable[[Any], Awaitable[None]]
    ) -> None:
        grid = ctx.recipe.layout.grid
        pitch = grid.pitch_mm if grid else 10.0
        origin = grid.origin_mm if grid else (0.0, 0.0)
        films = self.films(ctx.layout, pitch, origin)
        await emit(FilmSet(films))
        rows: dict[int, list[Film]] = {}
        for spec, film in zip(ctx.layout, films, strict=True):
            rows.setdefault(spec.row or 0, []).append(film)
        order = []
        for r in sorted(rows):  # serpentine: alternate direction row by row
            order += rows[r] if r % 2 == 0 else rows[r][::-1]
        targets = [Target(f.id, i, p) for f in order for i, p in enumerate(self.poses(f))]
        await emit(Plan(targets, Pose(0.0, 0.0, 0.0), films=films))
