"""Pipeline stages: ``capture`` (camera -> Image), ``rectify`` (Image -> Image in the robot
frame), ``segment`` (Image -> FilmSet of films named by the layout).

Heavy work (rectification maps, segmentation) runs in a worker thread, so the event loop keeps
serving devices meanwhile.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow.checks import PluginRef
from labflow.protocols import FilmSet, Image

Emit = Callable[[Any], Awaitable[None]]


AUTO = "auto"  # the calibration the run's calibrate stage made (calibration.json in the run)
AUTO_FILE = "calibration.json"


def _calibration(path: str, ctx: Any = None) -> Any:
    """Load a calibration: as given, else relative to the recipe's folder; ``auto``: the one
    the run's ``calibrate`` stage wrote."""
    from labflow_vision.pipeline import SIM_BENCH, load_calibration

    if path == SIM_BENCH:
        return load_calibration(path)
    if path == AUTO:
        made = Path(ctx.run.run_dir) / AUTO_FILE if ctx is not None else None
        if made is None or not made.exists():
            raise ValueError("calibration 'auto' needs a calibrate stage before this one")
        return load_calibration(made)
    p = Path(path)
    source = getattr(getattr(getattr(ctx, "graph", None), "loaded", None), "source", None)
    if not p.is_absolute() and not p.exists() and source:
        p = Path(source).parent / p
    return load_calibration(p)


class CaptureParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    count: int = Field(1, ge=1, le=10000, description="frames to take, one batch (slide) each")
    first: int = Field(0, ge=0, description="number of the first batch (a station's slide)")


class CaptureStage:
    """A source stage: ``count`` frames from the device in role ``camera``, one batch each.

    With a device in role ``handler`` (a ``SlideHandler``), each batch's slide is first
    presented to the camera, so a campaign images slide after slide.
    """

    Params = CaptureParams

    def __init__(self, count: int = 1, first: int = 0) -> None:
        self.count, self.first = count, first

    def describe(self, graph: Any) -> str:
        return f"{self.count} frame(s) from the camera"

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Emit) -> None:
        from labflow_vision.imageio import as_bgr8

        camera = ctx.device("camera")
        handler = ctx.devices.get("handler")
        for i in range(self.count):
            await ctx.checkpoint()
            batch = str(self.first + i)
            meta = dict(await handler.present(batch)) if handler is not None else {}
            pixels = as_bgr8(await camera.capture(), "camera frame")
            image = Image(pixels, None, {**meta, "batch": batch})
            await ctx.publish("image", batch=batch, image=image, stage="capture")
            await emit(image)


class CalibrateParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    intrinsics: str = Field("simulated-bench", description="calibration file with the lens")
    sightings: int = Field(16, ge=8, le=500, description="tip sightings to fit")
    probe_mm: float = Field(4.5, gt=0, description="outer tip to outer tip")
    tips: int = Field(4, ge=2, le=8, description="tips on the probe")


class CalibrateStage:
    """``labflow calibrate --auto`` at the start of a run: the bed camera (role ``camera``)
    sights the tips moved by the motion device (role ``motion``); the fit's camera map goes
    to ``<run>/calibration.json`` (``rectify`` with ``calibration: auto`` reads it) and its arm
    model to the motion device. Upstream items pass on once it is done, so nothing downstream
    rectifies or moves before it."""

    Params = CalibrateParams

    def __init__(self, **params: Any) -> None:
        self.params = CalibrateParams.model_validate(params)

    def describe(self, graph: Any) -> str:
        return f"camera map and arm model from {self.params.sightings} tip sightings"

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Emit) -> None:
        from labflow.kinematics import ArmModel
        from labflow_vision import autocal

        p = self.params
        lens = await asyncio.to_thread(_calibration, p.intrinsics, ctx)
        if lens.intrinsics is None:
            raise ValueError(f"{p.intrinsics} holds no lens intrinsics")
        settings = autocal.AutoSettings(lens.intrinsics, lens, p.sightings, p.probe_mm, p.tips)
        motion, camera = ctx.device("motion"), ctx.device("camera")
        cal = await self._cached(ctx, camera, motion, settings)
        if cal is None:
            cal = await autocal.calibrate_devices(camera, motion, settings)
            cal.save(Path(ctx.run.run_dir) / AUTO_FILE)
        assert cal.kinematics is not None
        motion.set_kinematics(ArmModel.from_dict(cal.kinematics))
        k = cal.kinematics
        ctx.log.info("calibrated: held-out tips %.4f mm RMS; arm %+.3f mm, yaw zero %+.3f deg",
                     cal.report["held_out_rms_mm"] or 0.0, k["arm_length_error_mm"],
                     k["yaw_zero_deg"])
        await ctx.publish("calibration", report=cal.report, kinematics=k)
        if inbox is not None:
            async for item in inbox:
                await emit(item)

    async def _cached(self, ctx: Any, camera: Any, motion: Any, settings: Any) -> Any:
        """A resumed run's calibration, if a few fresh sightings still agree with it."""
        from labflow.errors import UsageError
        from labflow_vision import autocal
        from labflow_vision.calibration import Calibration

        path = Path(ctx.run.run_dir) / AUTO_FILE
        if not path.exists():
            return None
        try:
            cal = Calibration.load(path)
        except UsageError as exc:
            ctx.log.warning("recalibrating: %s", exc)
            return None
        off = await autocal.still_valid(camera, motion, cal, settings)
        if off is None or off > autocal.recheck_limit(cal):
            ctx.log.info("recalibrating: the tips are %s mm from the run's calibration",
                         "?" if off is None else f"{off:.3f}")
            return None
        ctx.log.info("kept the run's calibration: %d fresh sightings agree to %.4f mm",
                     autocal.RECHECK_SIGHTINGS, off)
        return cal


class RectifyParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    calibration: str = Field(
        description="calibration file, 'simulated-bench', or 'auto' (the calibrate stage's)")
    mm_per_px: float = Field(0.05, gt=0, le=10, description="rectified pixel size")
    bounds_mm: tuple[float, float, float, float] | None = Field(
        None, description="x0, y0, x1, y1 to keep (default: the camera's whole field)")


class RectifyStage:
    """Resamples each camera Image onto a robot-frame grid (its ``frame`` is then set)."""

    Params = RectifyParams

    def __init__(self, calibration: str, mm_per_px: float = 0.05,
                 bounds_mm: tuple[float, float, float, float] | None = None) -> None:
        self.path, self.mm_per_px, self.bounds = calibration, mm_per_px, bounds_mm
        self._rectifier: Any = None

    def describe(self, graph: Any) -> str:
        return f"to the robot frame at {self.mm_per_px:g} mm/px ({self.path})"

    def _make(self, ctx: Any) -> Any:
        from labflow_vision.rectify import Rectifier

        rect = Rectifier(_calibration(self.path, ctx), self.mm_per_px, self.bounds)
        rect.maps()
        return rect

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Emit) -> None:
        if inbox is None:
            raise ValueError("the rectify stage needs an upstream stage that captures images")
        async for item in inbox:
            if not isinstance(item, Image):
                await emit(item)
                continue
            if item.frame is not None:
                await emit(item)  # already in the robot frame
                continue
            if self._rectifier is None:
                self._rectifier = await asyncio.to_thread(self._make, ctx)
            from labflow_vision.pipeline import check_scale

            check_scale(item.pixels, self._rectifier.calibration)
            out = await asyncio.to_thread(self._rectifier.rectify_image, item)
            await ctx.publish("image", batch=out.metadata.get("batch", "0"), image=out,
                              stage="rectify")
            await emit(out)


class SegmentParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    segmenter: Annotated[str, PluginRef("segmenter")] = Field(
        "classical", description="a registered segmenter")
    segmenter_params: dict[str, Any] = Field(default_factory=dict)
    calibration: str | None = Field(
        None, description="for camera frames not rectified upstream (or 'simulated-bench')")
    crop_px: int = Field(200, ge=16, le=4096, description="predictor crop side")
    crop_mm_per_px: float = Field(0.117, gt=0, description="predictor crop scale")
    region_mm_per_px: float | None = Field(
        None, gt=0, description="finer film regions for the contact check (default: the crop)")
    assign: bool = Field(True, description="name films by the recipe's layout")
    keep_unassigned: bool = Field(
        False, description="also emit films that match no layout position (no metadata)")

    @model_validator(mode="after")
    def _segmenter_exists(self) -> SegmentParams:
        """So that ``labflow check`` catches a misspelt segmenter or segmenter parameter."""
        from labflow.errors import UsageError
        from labflow_vision.pipeline import make_segmenter

        try:
            make_segmenter(self.segmenter, self.segmenter_params)
        except UsageError as exc:
            raise ValueError(str(exc)) from None
        return self


class SegmentStage:
    """Image in, :class:`FilmSet` out: films in the robot frame with crops for the predictor."""

    Params = SegmentParams

    def __init__(self, **params: Any) -> None:
        from labflow_vision.pipeline import make_segmenter

        self.params = p = SegmentParams.model_validate(params)
        self.segmenter = make_segmenter(p.segmenter, p.segmenter_params)
        self._calibration: Any = None

    def describe(self, graph: Any) -> str:
        n = len(getattr(graph, "layout", []) or [])
        return f"{self.params.segmenter} segmenter" + (f", {n} layout positions" if n else "")

    def _pixel_map(self, image: Image, ctx: Any) -> Any:
        if image.frame is not None:
            return image.frame
        if self.params.calibration is None:
            raise ValueError("the segment stage got a camera frame that is not rectified: add "
                             "a rectify stage before it, or give it a 'calibration'")
        if self._calibration is None:
            self._calibration = _calibration(self.params.calibration, ctx)
        from labflow_vision.pipeline import check_scale

        check_scale(image.pixels, self._calibration)
        return self._calibration

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Emit) -> None:
        from labflow_vision.pipeline import find_films

        if inbox is None:
            raise ValueError("the segment stage needs an upstream stage that emits images")
        p = self.params
        grid = ctx.recipe.layout.grid if p.assign else None
        layout = ctx.layout if p.assign and grid is not None else None
        async for item in inbox:
            if not isinstance(item, Image):
                await emit(item)
                continue
            batch = str(item.metadata.get("batch", "0"))
            result = await asyncio.to_thread(
                find_films, item.pixels, self._pixel_map(item, ctx), self.segmenter,
                layout=layout, grid=grid, keep_unassigned=p.keep_unassigned,
                crop_px=p.crop_px, crop_mm_per_px=p.crop_mm_per_px,
                region_mm_per_px=p.region_mm_per_px)
            for warning in result.warnings:
                ctx.log.warning("batch %s: %s", batch, warning)
            ctx.record_films(batch, result.films)
            summary = result.assignment.summary() if result.assignment else {}
            await ctx.publish("films", batch=batch, films=result.films, labels=result.labels,
                              warnings=result.warnings, missing=summary.get("missing", []),
                              unassigned=summary.get("unassigned", []))
            image = Image(item.pixels, item.frame, {**item.metadata, "labels": result.labels})
            await emit(FilmSet(result.films, image=image, batch=batch))
