"""The ``predict_poses`` pipeline stage: segmenter crops in, robot-frame contact poses out.

Each :class:`~labflow.protocols.FilmSet` arriving carries films with a binary ``crop`` and the
``crop_frame`` (a :class:`~labflow.geometry.PixelFrame`) that maps the crop's pixels to robot
mm. The stage predicts k poses per crop, maps them to the robot frame, keeps those that pass
the core check against the film's own region, and emits the FilmSet with ``poses`` filled in.
Anything else in the inbox passes through untouched.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from labflow.checks import PluginRef


class PredictPosesParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    predictor: Annotated[str, PluginRef("pose_predictor")] = Field(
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
        self._by_scale: dict[float, Any] = {}

    def describe(self, graph: Any) -> str:
        return f"{self.predictor_name}, k={self.k} per film"

    def estimate_s(self, graph: Any) -> float:
        graph.planned_contacts = len(getattr(graph, "layout", []) or []) * self.k
        return 0.0

    def _predictor(self, mm_per_px: float) -> Any:
        if mm_per_px not in self._by_scale:
            from .commands import make_predictor

            self._by_scale[mm_per_px] = make_predictor(
                self.predictor_name, **{**self.options, "mm_per_px": mm_per_px}
            )
        return self._by_scale[mm_per_px]

    def predict(self, films: list[Any], log: Any = None) -> dict[str, list[Any]]:
        """Robot-frame poses per film id; films without a crop get none (logged)."""
        from labflow.geometry import ContactRules, check_contacts

        out: dict[str, list[Any]] = {}
        groups: dict[float, list[Any]] = {}
        for film in films:
            if film.crop is None or film.crop_frame is None:
                if log:
                    log.warning("film %s has no crop: no poses predicted", film.id)
                out[film.id] = []
                continue
            groups.setdefault(float(film.crop_frame.mm_per_px), []).append(film)
        for scale, group in groups.items():
            predictor = self._predictor(scale)
            crops = [f.crop for f in group]
            # Any PosePredictor will do; labflow's own also explain what they could not fit.
            if hasattr(predictor, "predict_detailed"):
                results = [(r.poses, r.notes) for r in predictor.predict_detailed(crops, self.k)]
            else:
                results = [(poses, []) for poses in predictor.predict(crops, self.k)]
            rules: ContactRules = getattr(predictor, "rules", None) or ContactRules()
            for film, (crop_poses, result_notes) in zip(group, results, strict=True):
                poses = [film.crop_frame.pose_to_mm(p) for p in crop_poses]
                # The crop is a resampled picture of the film: judge again on its own region.
                verdicts = check_contacts(poses, film.region, rules)
                kept = [p for p, v in zip(poses, verdicts, strict=True) if v]
                notes = list(result_notes)
                if len(kept) < len(poses):
                    notes.append(f"{len(poses) - len(kept)} pose(s) failed on the film's region")
                for note in notes:
                    if log:
                        log.warning("film %s: %s", film.id, note)
                out[film.id] = kept
        return out

    async def run(
        self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Callable[[Any], Awaitable[None]]
    ) -> None:
        from labflow.protocols import FilmSet

        if inbox is None:
            raise ValueError("predict_poses needs an upstream stage that emits films")
        async for item in inbox:
            if isinstance(item, FilmSet):
                # CPU work off the event loop, so devices keep being served meanwhile.
                poses = await asyncio.to_thread(self.predict, item.films, ctx.log)
                item.poses.update(poses)
                await ctx.publish("poses", batch=item.batch, poses=item.poses)
            await emit(item)
