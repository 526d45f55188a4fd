"""The ``predict_poses`` pipeline stage: segmenter crops in, robot-frame contact poses out.

Each :class:`~labflow.protocols.FilmSet` arriving carries films with a binary ``crop`` and the
``crop_frame`` (a :class:`~labflow.geometry.PixelFrame`) that maps the crop's pixels to robot
mm. The stage predicts k poses per crop, maps them to the robot frame, keeps those that pass
the core check against the film's own region, and emits the FilmSet with ``poses`` filled in.
A film that got fewer than k poses is announced first, as an
:class:`~labflow.protocols.Unplaced` item per reason, so the measure stage counts the contacts
that were asked for and could not be placed. Anything else in the inbox passes through
untouched.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from labflow.checks import PluginRef


class PredictPosesParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    predictor: Annotated[str, PluginRef("pose_predictor", options="options")] = Field(
        "sdcnn", description="a registered pose predictor")
    k: int = Field(3, ge=1, le=50, description="contacts per film")
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="the predictor's own parameters (weights, probe_mm, ...) but mm_per_px, "
        "which comes from each crop's frame",
    )


class PredictPosesStage:
    """Fills ``FilmSet.poses`` (robot frame) from each film's crop."""

    Params = PredictPosesParams

    def __init__(self, predictor: str = "sdcnn", k: int = 3,
                 options: dict[str, Any] | None = None) -> None:
        self.predictor_name, self.k = predictor, k
        self.options = dict(options or {})
        from labflow.placing import PredictorsByScale

        from .commands import make_predictor

        self._predictor = PredictorsByScale(lambda params: make_predictor(predictor, **params),
                                            self.options)

    def describe(self, graph: Any) -> str:
        return f"{self.predictor_name}, k={self.k} per film"

    def planned_contacts(self, graph: Any) -> int:
        return len(graph.layout) * self.k

    def predict(self, films: list[Any], log: Any = None) -> dict[str, list[Any]]:
        """Robot-frame poses per film id; films without a crop get none (logged)."""
        return self.place(films, log=log)[0]

    def place(self, films: list[Any], batch: str = "0", log: Any = None
              ) -> tuple[dict[str, list[Any]], list[Any]]:
        """Robot-frame poses per film id, and the contacts that could not be placed.

        Kept poses take indices 0, 1, ...; the rest of the film's k are unplaced, each
        :class:`~labflow.protocols.Unplaced` naming why: the film has no crop, no room on
        the film (the predictor fitted fewer), or the pose failed on the film's region.
        """
        from labflow.placing import NO_CROP, place_on_films
        from labflow.protocols import Unplaced

        out: dict[str, list[Any]] = {}
        unplaced: list[Unplaced] = []
        groups: dict[float, list[Any]] = {}
        for film in films:
            if film.crop is None or film.crop_frame is None:
                if log:
                    log.warning("film %s has no crop: no poses predicted", film.id)
                out[film.id] = []
                unplaced.append(Unplaced(film.id, tuple(range(self.k)), NO_CROP, batch))
                continue
            groups.setdefault(float(film.crop_frame.mm_per_px), []).append(film)
        for scale, group in groups.items():
            # Any PosePredictor will do (labflow.placing maps, judges and counts).
            for film, placed in zip(group, place_on_films(self._predictor(scale), group, self.k),
                                    strict=True):
                for note in placed.notes:
                    if log:
                        log.warning("film %s: %s", film.id, note)
                out[film.id] = placed.poses
                unplaced += placed.unplaced_items(film.id, batch=batch)
        return out, unplaced

    async def run(
        self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Callable[[Any], Awaitable[None]]
    ) -> None:
        from labflow.protocols import FilmSet

        if inbox is None:
            raise ValueError("predict_poses needs an upstream stage that emits films")
        async for item in inbox:
            if isinstance(item, FilmSet):
                # CPU work off the event loop, so devices keep being served meanwhile.
                poses, unplaced = await asyncio.to_thread(self.place, item.films, item.batch,
                                                          ctx.log)
                item.poses.update(poses)
                await ctx.publish("poses", batch=item.batch, poses=item.poses)
                for u in unplaced:  # ahead of the films, so they reach the measure stage first
                    await emit(u)
            await emit(item)
