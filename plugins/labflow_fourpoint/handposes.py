"""``hand-poses``: a source stage emitting a plan of hand-placed contact poses.

Films come from ``sim-truth`` (the simulated slide's exact outlines, read from the stage's
``lab`` device; see :mod:`labflow_fourpoint.simtruth`); each pose is placed by hand relative
to its film's centroid. Poses are visited in the order given, and are NOT checked here: the
measure stage and the end effector judge each one with the core contact check, so a
deliberately bad pose comes out skipped with its reason.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field

from labflow.geometry import Pose
from labflow.protocols import FilmSet, Plan, Target
from labflow_fourpoint.simtruth import SimTruthFilms


class HandPose(BaseModel):
    model_config = ConfigDict(extra="forbid")
    film: str = Field(description="film id, e.g. C4")
    dx_mm: float = Field(0.0, description="offset of the contact midpoint from the centroid")
    dy_mm: float = 0.0
    theta_deg: float = Field(0.0, description="contact yaw")


class HandPosesParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    poses: list[HandPose] = Field(min_length=1, description="contacts, in visiting order")
    films: Literal["sim-truth"] = Field(
        "sim-truth", validation_alias=AliasChoices("films", "segmenter"),
        description="where the films come from: 'sim-truth', the simulated slide's outlines "
        "(also accepted under its old name 'segmenter')")
    start: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="x, y, yaw")


class HandPoses:
    Params = HandPosesParams

    def __init__(self, **params: Any) -> None:
        self.p = HandPosesParams(**params)

    def describe(self, graph: Any) -> str:
        films = len({p.film for p in self.p.poses})
        return f"{len(self.p.poses)} hand-placed poses on {films} films ({self.p.films})"

    def planned_contacts(self, graph: Any) -> int:
        return len(self.p.poses)

    async def run(
        self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Callable[[Any], Awaitable[None]]
    ) -> None:
        source = SimTruthFilms()
        source.bind(ctx.device("lab"))
        films = source.films()
        by_id = {f.id: f for f in films}
        unknown = sorted({p.film for p in self.p.poses} - set(by_id))
        if unknown:
            raise ValueError(f"hand-poses: no film {', '.join(unknown)} on this slide")
        counts: dict[str, int] = {}
        targets = []
        for hp in self.p.poses:
            cx, cy = by_id[hp.film].centroid
            index = counts[hp.film] = counts.get(hp.film, -1) + 1
            targets.append(Target(hp.film, index, Pose(cx + hp.dx_mm, cy + hp.dy_mm, hp.theta_deg)))
        used = [by_id[f] for f in dict.fromkeys(t.film for t in targets)]
        await emit(FilmSet(used))
        await ctx.publish("plan", batch="0", targets=targets, stage="hand-poses")
        await emit(Plan(targets, Pose(*self.p.start), films=used))
