"""Pipeline stages: ``capture`` (camera -> Image), ``rectify`` (Image -> Image in the robot
frame), ``segment`` (Image -> FilmSet of films named by the layout), ``register`` (Plan ->
Plan moved onto the slide as the bed camera sees it, :mod:`labflow_vision.registration`).

Heavy work (rectification maps, segmentation) runs in a worker thread, so the event loop keeps
serving devices meanwhile.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow.checks import PluginRef
from labflow.geometry import Pose
from labflow.protocols import FilmSet, Image, Plan, Target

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


class SegmenterChoice(BaseModel):
    """The segmenter fields every stage that finds films shares, checked at ``labflow check``."""

    model_config = ConfigDict(extra="forbid")
    segmenter: Annotated[str, PluginRef("segmenter")] = Field(
        "classical", description="a registered segmenter")
    segmenter_params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _segmenter_exists(self) -> SegmenterChoice:
        """So that ``labflow check`` catches a misspelt segmenter or segmenter parameter."""
        from labflow.errors import UsageError
        from labflow_vision.pipeline import make_segmenter

        try:
            make_segmenter(self.segmenter, self.segmenter_params)
        except UsageError as exc:
            raise ValueError(str(exc)) from None
        return self


class SegmentParams(SegmenterChoice):
    calibration: str | None = Field(
        None, description="for camera frames not rectified upstream (or 'simulated-bench')")
    crop_px: int = Field(200, ge=16, le=4096, description="predictor crop side")
    crop_mm_per_px: float = Field(0.117, gt=0, description="predictor crop scale")
    region_mm_per_px: float | None = Field(
        None, gt=0, description="finer film regions for the contact check (default: the crop)")
    assign: bool = Field(True, description="name films by the recipe's layout")
    keep_unassigned: bool = Field(
        False, description="also emit films that match no layout position (no metadata)")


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


class RegisterParams(SegmenterChoice):
    calibration: str = Field(description="the bed camera's calibration file (or "
                             "'simulated-bench'); the station's serves when it is the same")
    mm_per_px: float = Field(0.05, gt=0, le=10, description="rectified pixel size")
    min_films: int = Field(3, ge=2, description="films that must match to trust a fit")
    max_shift_mm: float = Field(2.0, gt=0, description="larger shifts are refused")
    max_rotation_deg: float = Field(3.0, gt=0, le=45, description="larger rotations are refused")
    max_residual_mm: float = Field(0.08, gt=0, description="a worse fit (RMS) is refused")
    outlier_mm: float = Field(0.3, gt=0, description="a film further off the fit is dropped")


class RegisterStage:
    """Before a slide's first contact, a look through the bed camera (role ``camera``) finds
    where the slide really lies; its plan (poses and film regions) moves by that rigid motion.

    A slide whose registration cannot be trusted (too few films matched, a motion beyond the
    limits, a poor fit) is not measured blind: its plan goes on with a ``refusal``, so every
    contact is stored as skipped with the reason, and the run goes on to the next slide.
    Each slide's measured motion goes to ``summary.json`` under ``registration``. The stage
    takes its next item only once the stage after it is done with a plan, so a ``load_slide``
    stage before it still exchanges a slide only after the last one is measured.
    """

    Params = RegisterParams

    def __init__(self, **params: Any) -> None:
        from labflow_vision.pipeline import make_segmenter

        self.params = p = RegisterParams.model_validate(params)
        self.segmenter = make_segmenter(p.segmenter, p.segmenter_params)
        self._rectifier: Any = None

    def describe(self, graph: Any) -> str:
        p = self.params
        return (f"each slide on the bed by its films (refused beyond {p.max_shift_mm:g} mm, "
                f"{p.max_rotation_deg:g} deg or {p.max_residual_mm:g} mm RMS)")

    def _make(self, ctx: Any) -> Any:
        from labflow_vision.rectify import Rectifier

        rect = Rectifier(_calibration(self.params.calibration, ctx), self.params.mm_per_px)
        rect.maps()
        return rect

    def _seen(self, pixels: Any) -> Any:
        """The centroids (n, 2) in mm of the films in one bed-camera frame (on a thread)."""
        import numpy as np

        from labflow_vision.films import mask_centroid
        from labflow_vision.pipeline import check_scale

        check_scale(pixels, self._rectifier.calibration)
        frame = self._rectifier.frame
        seg = self.segmenter.find(self._rectifier.rectify(pixels), 1.0 / frame.mm_per_px)
        return np.array([mask_centroid(soft, frame) for soft in seg.films]).reshape(-1, 2)

    async def run(self, ctx: Any, inbox: AsyncIterator[Any] | None, emit: Emit) -> None:
        from labflow_vision.imageio import as_bgr8

        if inbox is None:
            raise ValueError("the register stage needs an upstream stage that plans targets")
        camera = ctx.device("camera")
        rules = getattr(ctx.effector, "rules", None)
        async for item in inbox:
            if not isinstance(item, Plan):
                await emit(item)
                continue
            await ctx.checkpoint()
            if item.targets:  # (a plan with no targets touches nothing: nothing to move)
                if self._rectifier is None:
                    self._rectifier = await asyncio.to_thread(self._make, ctx)
                pixels = as_bgr8(await camera.capture(), "bed camera frame")
                seen = await asyncio.to_thread(self._seen, pixels)
                item = await self._registered(ctx, item, seen, rules)
            await emit(item)
            # Hold the next item until this slide is measured: a load_slide stage upstream
            # waits on this stage, so it exchanges the slide only once the measure stage is done.
            await ctx.wait_downstream()

    async def _registered(self, ctx: Any, plan: Plan, seen: Any, rules: Any) -> Plan:
        """The plan moved onto the slide as the bed camera sees it, or refused."""
        from labflow_vision.registration import Registration, register

        p = self.params
        imaged = {f.id: f.centroid for f in plan.films}
        radius = max((math.dist(c, (sum(x for x, _ in imaged.values()) / len(imaged),
                                    sum(y for _, y in imaged.values()) / len(imaged)))
                      for c in imaged.values()), default=0.0)
        gate = p.max_shift_mm + radius * math.radians(p.max_rotation_deg) + p.outlier_mm
        found = register(imaged, seen, gate_mm=gate, outlier_mm=p.outlier_mm,
                         min_films=p.min_films)
        problem = found if isinstance(found, str) else self._implausible(found)
        record = found.record() if isinstance(found, Registration) else {
            "films_imaged": len(imaged), "films_seen": len(seen)}
        if problem:
            ctx.log.warning("slide %s is not measured: its registration on the bed failed: %s",
                            plan.batch, problem)
            ctx.record_slide("registration", plan.batch, {**record, "refused": problem})
            await ctx.publish("registration", batch=plan.batch, refused=problem, **record)
            return replace(plan, refusal=f"slide not registered on the bed: {problem}")
        assert isinstance(found, Registration)
        ctx.log.info("slide %s on the bed: %+.3f, %+.3f mm, %+.3f deg (%d films, %.3f mm RMS)",
                     plan.batch, record["dx_mm"], record["dy_mm"], record["rotation_deg"],
                     found.films_matched, found.residual_mm)
        ctx.record_slide("registration", plan.batch, record)
        await ctx.publish("registration", batch=plan.batch, **record)
        return _moved(plan, found.motion, rules)

    def _implausible(self, found: Any) -> str:
        p = self.params
        dx, dy = found.shift_at_center
        if max(abs(dx), abs(dy)) > p.max_shift_mm:
            return f"a shift of ({dx:+.2f}, {dy:+.2f}) mm is beyond {p.max_shift_mm:g} mm"
        if abs(found.motion.rotation_deg) > p.max_rotation_deg:
            return (f"a rotation of {found.motion.rotation_deg:+.2f} deg is beyond "
                    f"{p.max_rotation_deg:g} deg")
        if found.residual_mm > p.max_residual_mm:
            return (f"the fit is off by {found.residual_mm:.3f} mm RMS over "
                    f"{found.films_matched} films (at most {p.max_residual_mm:g} mm)")
        return ""


def _moved(plan: Plan, motion: Any, rules: Any) -> Plan:
    """Every pose and film region of ``plan`` carried by ``motion``.

    A yaw the rotation pushes just past the head's range is held at its end: the contact
    check judges the held pose against the moved film, as for any pose.
    """
    lo, hi = (rules.yaw_min_deg, rules.yaw_max_deg) if rules is not None else (-math.inf,
                                                                                math.inf)

    def pose(p: Pose) -> Pose:
        q = motion.pose(p)
        return Pose(q.x, q.y, min(max(q.theta_deg, lo), hi)) if lo <= p.theta_deg <= hi else q

    films = []
    for f in plan.films:
        cx, cy = motion.apply(f.centroid)
        films.append(replace(f, region=motion.region(f.region), centroid=(float(cx), float(cy))))
    targets = [Target(t.film, t.index, pose(t.pose)) for t in plan.targets]
    return replace(plan, targets=targets, films=films)
