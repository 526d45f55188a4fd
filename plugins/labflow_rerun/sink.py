"""`rerun` sink: films, contacts, path, probe, curves, maps and trends, logged as the run happens.

Everything is drawn in the robot frame (mm). A contact is drawn as its segment, coloured by
state: planned (grey), measured (green), flagged (orange), skipped or failed (red); an extra
contact that a contact policy added is violet, pale until it is measured (flagged, skipped or
failed, it takes that state's colour), and the path is redrawn from there. Curves are
every declared array plotted against one of them (``x_array``), on a timeline of that array's
values (e.g. ``voltage (mV)``), plus any ``differences`` (e.g. photocurrent = lit - dark). Each
measurement also logs its ``value_field`` and, when ``trend_key`` names film metadata, a point
of value against that metadata. Analysis events add each film's map under the slide, its
analysed median on the trend, and the slide's trend line. Every series is named (film, contact,
slide), and every plot names its axes with their units. The trend is a 2-D view set up as a
plot, +Y up, so that it sits beside the curves whatever the active timeline.

Timelines: ``measurement`` (index) and ``sim_time`` on everything but the curves, to scrub
through the run. Rerun plots against the active timeline only, so the curve timeline is the
default one, and everything else is also pinned at its 0: the live view then shows the slide,
the curves and the trend together.

The recording always goes to ``run.rrd``; ``viewer: web`` or ``native`` also streams it to a
viewer child process (see :mod:`labflow_rerun.viewer`). A viewer that fails is detached with one
warning and the recording goes on. At the end of the run, on a terminal, the viewer serves on
until Ctrl-C (a web page whose server is gone shows an error); elsewhere it is stopped.

A campaign's recording comes in parts: each slide after the first starts the next free
``run-N.rrd`` (as a resumed session does), all under one recording id, so the viewer shows them
as one. The SDK's file sink indexes every chunk it writes, and for every entity path, until its
file is closed; one file for a day's slides would hold that index for the whole day and make
the process grow slide by slide. A finished part is closed, footer and all.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.protocols import Event, Film, Measurement, RunInfo
from labflow_rerun import viewer as viewers
from labflow_rerun.colour import colourise

log = logging.getLogger("labflow.rerun")

COLOURS = {
    "planned": (150, 150, 150, 255),
    "measured": (40, 190, 90, 255),
    "flagged": (240, 150, 30, 255),
    "skipped": (220, 50, 50, 255),
    "failed": (220, 50, 50, 255),
    # A contact policy's extra contacts (adaptive): pale when planned, full once measured.
    "extra": (200, 160, 255, 255),
    "extra_measured": (140, 60, 220, 255),
}
X_SCALE = 1000  # timeline sequences are integers: an x array in V becomes mV steps
PIN = 0  # where non-curve data sits on the curve timeline (latest-at shows it from there on)
MAP_RANGE = (0.5, 1.5)  # a film's map is coloured from 0.5x to 1.5x its own median
MAP_DRAW_ORDER = -5.0  # above the slide image (-10), below outlines, contacts and the path
# The viewer draws an image of opacity 1 without blending (alpha ignored: NaN would be black),
# and defaults to 0.5 when images overlap. So: the slide opaque, the maps just below 1.
SLIDE_OPACITY, MAP_OPACITY = 1.0, 0.99
# The trend's axes differ in scale (composition 0..1 against decades of G_ph), so its marks are
# sized in screen points (negative radii), not in scene units.
TREND_POINT_R, TREND_MEDIAN_R, TREND_LINE_R = -2.0, -5.0, -1.5
# The view fits what is drawn, so marks at the data's edge would be cut in half and their labels
# run off: an invisible frame around the data, this much of its span wider, keeps them inside.
TREND_MARGIN = 0.12
FLUSH_S = 5.0  # a dead viewer must not hold up the end of a run


class RerunParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    viewer: Literal["file", "web", "native"] = Field(
        "file", description="run.rrd only, or also a web viewer on 127.0.0.1, or a native one"
    )
    web_port: int = Field(
        viewers.DEFAULT_WEB_PORT, ge=0, le=65535, description="web viewer port (0: any free)"
    )
    x_array: str | None = Field(None, description="array on the curves' x axis")
    value_field: str | None = Field(None, description="scalar field to plot per contact")
    trend_key: str | None = Field(None, description="film metadata for the trend plot's x")
    log_value: bool = Field(True, description="plot log10 of the value in the trend")
    differences: dict[str, tuple[str, str]] = Field(
        default_factory=dict, description="extra curves: name -> [array a, array b], a - b"
    )
    part_per_slide: bool = Field(
        True, description="start a new run-N.rrd at each new slide (bounded memory)"
    )


class RerunSink:
    """A :class:`labflow.protocols.Sink` writing a Rerun recording."""

    Params = RerunParams

    def __init__(self, run: RunInfo, **params: Any) -> None:
        import rerun as rr

        from labflow_rerun.blueprint import default_blueprint

        p = RerunParams.model_validate(params)
        self.p = p
        self.rr = rr
        arrays = list(run.schema.arrays)
        if arrays and p.x_array is not None and p.x_array not in arrays:
            log.warning(
                "rerun: x_array %r is not one of %s; using %r", p.x_array, arrays, arrays[0]
            )
        self.x_array = p.x_array if p.x_array in arrays else (arrays[0] if arrays else None)
        self.y_arrays = [a for a in arrays if a != self.x_array]
        fields = [k for k, v in run.schema.fields.items() if v.type == "float"]
        self.value_field = p.value_field or (fields[0] if fields else None)
        self.run_dir = Path(run.run_dir)
        self.rec = rr.RecordingStream("labflow", recording_id=str(self.run_dir.resolve()))
        self.paths = [_next_free(self.run_dir / "run.rrd")]
        self.viewer = self._start_viewer()
        unit = run.schema.arrays[self.x_array].unit if self.x_array else ""
        self.curve_timeline = _axis_name(self.x_array, unit) if self.x_array else None
        array_units = {name: spec.unit for name, spec in run.schema.arrays.items()}
        curve_units = {name: array_units[name] for name in self.y_arrays}
        curve_units |= {name: array_units.get(a, "") for name, (a, _b) in p.differences.items()}
        value_spec = run.schema.fields.get(self.value_field) if self.value_field else None
        value_unit = value_spec.unit if value_spec else ""
        self.value_title = _titled(self.value_field or "value", value_unit)
        trend_y = f"log10 {self.value_title}" if p.log_value else self.value_title
        self.blueprint = default_blueprint(
            {name: _titled(name, u) for name, u in curve_units.items()},
            (p.trend_key or "x", trend_y),
            self.curve_timeline,
            self.value_title,
        )
        self._set_sinks()
        # the trend is a plot: +Y up (a 2-D view's default is image coordinates, +Y down)
        self.rec.log("trend", rr.ViewCoordinates.for_2d(x="right", y="up"), static=True)
        if self.value_field:
            self.rec.log(
                f"values/{self.value_field}", rr.SeriesLines(names=self.value_title), static=True
            )
        if self.viewer is not None and self.viewer.url:
            print(f"labflow: web viewer at {self.viewer.url}", file=sys.stderr, flush=True)
        self.films: dict[tuple[str, str], Film] = {}
        self.contact_mm = 1.0
        self.count = 0
        self.t_sim = 0.0
        self.imaged: set[str] = set()
        self.current: str | None = None
        self.measuring = False  # whether a measure stage publishes its plans
        self.held: dict[str, list[tuple[Any, tuple]]] = {}
        self.retired: set[str] = set()
        self.trend: dict[tuple[str, str], list[float]] = {}
        self.drawn: dict[str, set[str]] = {}  # each slide's entities, to clear one by one
        self.trend_box: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1

    @property
    def path(self) -> Path:
        """The part being written."""
        return self.paths[-1]

    def _start_part(self) -> None:
        """Write from here on to the next free run-N.rrd.

        Replacing the sinks flushes and closes the last part's file. The viewer's connection
        is replaced too: same recording id, so it goes on showing one recording.
        """
        self.paths.append(_next_free(self.run_dir / "run.rrd", taken=self.paths))
        self._set_sinks()

    def _set_sinks(self) -> None:
        rr = self.rr
        sinks: list[Any] = [rr.FileSink(self.path)]
        if self.viewer is not None:
            sinks.append(rr.GrpcSink(self.viewer.grpc_url))
        # The layout goes with the first part only: sent again with every part, the SDK keeps
        # each copy (the viewer applies the first one to the whole recording anyway).
        first = len(self.paths) == 1
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint if first else None)

    def _start_viewer(self) -> viewers.ViewerProcess | None:
        """The viewer child the params ask for, or None; a failure is one warning, not fatal."""
        try:
            if self.p.viewer == "web":
                return viewers.start_web(web_port=self.p.web_port)
            if self.p.viewer == "native":
                return viewers.start_native()
        except viewers.ViewerError as exc:
            log.warning("%s; viewer detached, still recording %s", exc, self.path)
        return None

    # -- events --

    def handle(self, event: Event) -> None:
        handler = getattr(self, f"_on_{event.kind}", None)
        if handler is not None:
            self.t_sim = event.t_sim
            self.rec.set_time("sim_time", duration=event.t_sim)
            if self.curve_timeline:
                self.rec.set_time(self.curve_timeline, sequence=PIN)
            handler(**event.data)

    # Handlers take ``**_``: publishers may add keys (the segment stage adds labels, warnings).

    def _on_image(self, batch: str, image: Any, **_: Any) -> None:
        """The camera pipeline's images: the rectified one (with a frame) is the slide."""
        if self._on_stage(batch, self._slide_image, image):
            self._slide_image(batch, image)

    def _on_films(self, batch: str, films: list[Film], image: Any = None, **_: Any) -> None:
        for film in films:
            self.films[(batch, film.id)] = film
        if self._on_stage(batch, self._draw_films, films, image):
            self._draw_films(batch, films, image)

    def _draw_films(self, batch: str, films: list[Film], image: Any = None) -> None:
        self._slide_image(batch, image)
        for film in films:
            outline = _outline(film)
            if outline is not None:
                self._draw(
                    batch,
                    f"films/{film.id}",
                    self.rr.LineStrips2D([outline], labels=[film.id], radii=0.05),
                )

    def _on_plan(
        self,
        batch: str,
        targets: list,
        start: Any = None,
        contact_mm: float | None = None,
        stage: str | None = None,
        extras: Sequence[Sequence[Any]] = (),
        **_: Any,
    ) -> None:
        """The measure stage's plan puts its slide on the stage (``extras``: the (film,
        index) of its targets that a contact policy added, on a resumed run).

        A planner's plan comes earlier: in a campaign, while the slide before is still being
        measured. It is drawn only if its slide is already on, or if nothing measures (a
        plan-only recipe); the measure stage publishes the plan again when it gets there.
        """
        self.contact_mm = contact_mm or self.contact_mm
        if stage == "measure":
            self.measuring = True
        elif self.measuring and batch != self.current:
            return
        self._bring_on(batch)
        self._draw_plan(batch, targets, start, {tuple(key) for key in extras})

    def _draw_plan(self, batch: str, targets: list, start: Any,
                   extras: Collection[tuple[str, int]] = ()) -> None:
        for t in targets:
            extra = (t.film, t.index) in extras
            self._contact(batch, t.film, t.index, t.pose, "extra" if extra else "planned")
        self._path(batch, start, targets)

    def _on_extra_targets(self, batch: str, targets: list, here: Any = None,
                          path: list | None = None, **_: Any) -> None:
        """A contact policy's extra contacts, and the rest of the path re-planned with them."""
        self._bring_on(batch)
        for t in targets:
            self._contact(batch, t.film, t.index, t.pose, "extra")
        if path is not None:
            self._path(batch, here, path)

    def _path(self, batch: str, start: Any, targets: list) -> None:
        line = [[t.pose.x, t.pose.y] for t in targets]
        if start is not None:
            line.insert(0, [start.x, start.y])
        self._draw(
            batch, "path", self.rr.LineStrips2D([line], radii=0.03, colors=[(80, 140, 255, 200)])
        )

    def _on_measurement(self, batch: str, measurement: Measurement, **_: Any) -> None:
        rr, m = self.rr, measurement
        self.rec.set_time("measurement", sequence=self.count)
        self._bring_on(batch)
        self.count += 1
        extra = getattr(m, "adaptive", False) and m.status == "measured"
        self._contact(batch, m.film, m.pose_index, m.pose, "extra_measured" if extra else m.status)
        self._draw(batch, "probe", rr.Points2D([[m.pose.x, m.pose.y]], radii=0.3))
        self._curves(batch, m)
        value = m.fields.get(self.value_field) if self.value_field else None
        if m.valid and isinstance(value, int | float) and math.isfinite(value):
            self.rec.send_columns(  # explicit timelines: a value is not a point on a curve
                f"values/{self.value_field}",
                indexes=[
                    rr.TimeColumn("measurement", sequence=[self.count - 1]),
                    rr.TimeColumn("sim_time", duration=[self.t_sim]),
                ],
                columns=rr.Scalars.columns(scalars=[value]),
            )
            self._trend_point(batch, m.film, float(value))

    def _on_film_analysis(
        self,
        batch: str,
        film: str,
        median: float,
        flagged: bool = False,
        flag_reason: str | None = None,
        metadata: dict | None = None,
        map: dict | None = None,
        **_: Any,
    ) -> None:
        if map is not None and self._on_stage(batch, self._map, film, map, median):
            self._map(batch, film, map, median)
        x = self._trend_x(batch, film, metadata)
        y = self._trend_y(median)
        if x is None or y is None:
            return
        label = f"{film}: {flag_reason or 'flagged'}" if flagged else film
        self._frame_trend([(x, y)])
        self.rec.log(
            f"trend/{batch}/medians/{film}",
            self.rr.Points2D(
                [[x, y]],
                radii=TREND_MEDIAN_R,
                colors=[COLOURS["flagged"] if flagged else (0, 0, 0, 255)],
                labels=[label],
                show_labels=flagged,
            ),
        )

    def _on_registration(self, batch: str, refused: str | None = None, **found: Any) -> None:
        """The register stage's motion of a slide onto the bed (or why it refused), as text."""
        if refused:
            text, level = f"slide {batch} not registered on the bed: {refused}", "WARN"
        else:
            text, level = (f"slide {batch} on the bed: {found['dx_mm']:+.3f}, "
                           f"{found['dy_mm']:+.3f} mm, {found['rotation_deg']:+.3f} deg "
                           f"({found['films_matched']} films, {found['residual_mm']:.3f} mm RMS)"
                           ), "INFO"
        self.rec.log("registration", self.rr.TextLog(text, level=level))

    def _on_slide_analysis(self, batch: str, trend: dict, **_: Any) -> None:
        line = []
        for x, median, _film in sorted(trend.get("points", ()), key=lambda p: p[0]):
            y = self._trend_y(median)
            if y is not None and math.isfinite(x):
                line.append([float(x), y])
        if len(line) < 2:
            return
        rho = trend.get("spearman")
        label = f"slide {batch}: Spearman {rho:.2f}" if rho is not None else f"slide {batch}"
        self._frame_trend(line)
        self.rec.log(
            f"trend/{batch}/line",
            self.rr.LineStrips2D(  # its label on hover: drawn, it would sit on a median's
                [line],
                radii=TREND_LINE_R,
                colors=[(80, 140, 255, 255)],
                labels=[label],
                show_labels=False,
            ),
        )

    # -- one slide on the stage --
    #
    # The slide view shows the slide being measured. A later slide's image and films (processed
    # early, while this one is measured) are held until its plan or first measurement; then
    # the previous slide is cleared (at that point of the timelines, so replaying shows it).

    def _on_stage(self, batch: str, draw: Any, *args: Any) -> bool:
        """Whether ``batch`` is on the stage; if it is yet to come, hold ``draw(batch, *args)``."""
        if self.current is None:
            self.current = batch
        if batch == self.current:
            return True
        if batch not in self.retired:
            self.held.setdefault(batch, []).append((draw, args))
        return False  # a retired slide's late map: not drawn over the next slide

    def _bring_on(self, batch: str) -> None:
        if batch == self.current or batch in self.retired:  # a slide does not come back
            return
        if self.current is not None:
            if self.p.part_per_slide:
                self.rec.flush(timeout_sec=FLUSH_S)
                self._start_part()
            for path in sorted(self.drawn.pop(self.current, ())):
                self.rec.log(path, self.rr.Clear(recursive=False))
            self.retired.add(self.current)
            # A long campaign must not keep every slide's films (their regions) alive.
            old = self.current
            self.films = {key: f for key, f in self.films.items() if key[0] != old}
            self.trend = {key: v for key, v in self.trend.items() if key[0] != old}
        self.current = batch
        for draw, args in self.held.pop(batch, []):
            draw(batch, *args)

    # -- pieces --

    def _draw(self, batch: str, name: str, archetype: Any) -> None:
        """Log under ``slide/<batch>/``, remembering the entity for the slide's clear."""
        path = f"slide/{batch}/{name}"
        self.drawn.setdefault(batch, set()).add(path)
        self.rec.log(path, archetype)

    def _slide_image(self, batch: str, image: Any) -> None:
        """A rectified image, placed in the robot frame by its pixel frame; once per batch."""
        if image is None or getattr(image, "frame", None) is None or batch in self.imaged:
            return
        self.imaged.add(batch)
        pixels = np.asarray(image.pixels)
        if pixels.ndim == 3 and pixels.shape[2] == 3:
            pixels = pixels[..., ::-1]  # cameras give BGR
        frame = image.frame
        ox, oy = (o - 0.5 * frame.mm_per_px for o in frame.origin)  # pixel (0,0)'s corner
        transform = self.rr.Transform3D(translation=[ox, oy, 0], scale=frame.mm_per_px)
        self._draw(batch, "image", transform)
        picture = self.rr.Image(np.ascontiguousarray(pixels), opacity=SLIDE_OPACITY)
        self._draw(batch, "image", picture)

    def _contact(self, batch: str, film: str, index: int, pose: Any, state: str) -> None:
        a, b = pose.endpoints(self.contact_mm)
        self._draw(
            batch,
            f"contacts/{film}/{index}",
            self.rr.LineStrips2D(
                [[a.tolist(), b.tolist()]],
                radii=0.08,
                colors=[COLOURS.get(state, COLOURS["failed"])],
            ),
        )

    def _curves(self, batch: str, m: Measurement) -> None:
        if self.x_array is None or self.x_array not in m.arrays:
            return
        x = np.asarray(m.arrays[self.x_array], float)
        if x.ndim != 1 or not len(x):
            return
        steps = np.round(x * X_SCALE).astype(np.int64)
        curves = {name: m.arrays.get(name, ()) for name in self.y_arrays}
        for name, (a, b) in self.p.differences.items():
            if a in m.arrays and b in m.arrays:
                curves[name] = np.asarray(m.arrays[a], float) - np.asarray(m.arrays[b], float)
        for name, values in curves.items():
            y = np.asarray(values, float)
            if y.shape != x.shape:
                continue
            path = f"curves/{name}/{batch}/{m.film}/{m.pose_index}"
            series = f"{m.film}/{m.pose_index} slide {batch}"  # the legend's entry
            self.rec.log(path, self.rr.SeriesLines(names=series), static=True)
            self.rec.send_columns(
                path,
                indexes=[self.rr.TimeColumn(self.curve_timeline, sequence=steps)],
                columns=self.rr.Scalars.columns(scalars=y),
            )

    def _trend_x(self, batch: str, film_id: str, metadata: dict | None = None) -> float | None:
        """The trend's x for a film: its ``trend_key`` metadata, when that is a number."""
        key = self.p.trend_key
        film = self.films.get((batch, film_id))
        if metadata is None and film is not None:
            metadata = film.metadata
        x = (metadata or {}).get(key) if key else None
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            return None
        return float(x)

    def _trend_y(self, value: float) -> float | None:
        if not isinstance(value, int | float) or not math.isfinite(value):
            return None
        if not self.p.log_value:
            return float(value)
        return math.log10(value) if value > 0 else None  # no log of a non-positive value

    def _trend_point(self, batch: str, film_id: str, value: float) -> None:
        x, y = self._trend_x(batch, film_id), self._trend_y(value)
        if x is None or y is None:
            return
        values = self.trend.setdefault((batch, film_id), [])
        values.append(y)
        self._frame_trend([(x, y)])
        self.rec.log(
            f"trend/{batch}/points/{film_id}",
            self.rr.Points2D([[x, v] for v in values], radii=TREND_POINT_R),
        )
        # the running median; the film's analysis, when it comes, replaces it
        self.rec.log(
            f"trend/{batch}/medians/{film_id}",
            self.rr.Points2D(
                [[x, float(np.median(values))]], radii=TREND_MEDIAN_R, colors=[(0, 0, 0, 255)]
            ),
        )

    def _frame_trend(self, points: Sequence[Sequence[float]]) -> None:
        """Grow the trend's invisible frame to hold ``points`` with a margin all round."""
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        box = self.trend_box or (xs[0], ys[0], xs[0], ys[0])
        grown = (min(box[0], *xs), min(box[1], *ys), max(box[2], *xs), max(box[3], *ys))
        if grown == self.trend_box:
            return
        self.trend_box = grown
        x0, y0, x1, y1 = grown
        dx, dy = (max(b - a, 1e-3) * TREND_MARGIN for a, b in ((x0, x1), (y0, y1)))
        corners = [[x0 - dx, y0 - dy], [x1 + dx, y1 + dy]]
        self.rec.log("trend/frame", self.rr.Points2D(corners, radii=0.0, colors=[(0, 0, 0, 0)]))

    def _map(self, batch: str, film: str, grid: dict, median: float) -> None:
        """The film's map as an image in the robot frame, coloured relative to its median."""
        values = np.asarray(grid["values"], dtype=float)
        if values.ndim != 2 or not np.isfinite(values).any():
            return
        ref = median if isinstance(median, int | float) and median > 0 else np.nanmedian(values)
        if ref > 0:
            lo, hi = MAP_RANGE[0] * ref, MAP_RANGE[1] * ref
        else:  # a map of non-positive values: span what is there
            lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
            hi = hi if hi > lo else lo + 1.0
        mm = float(grid["mm_per_px"])
        ox, oy = (float(o) - 0.5 * mm for o in grid["origin_mm"])  # pixel (0,0)'s corner
        self._draw(batch, f"maps/{film}", self.rr.Transform3D(translation=[ox, oy, 0], scale=mm))
        rgba = colourise(values, lo, hi)
        picture = self.rr.Image(rgba, opacity=MAP_OPACITY, draw_order=MAP_DRAW_ORDER)
        self._draw(batch, f"maps/{film}", picture)

    def close(self) -> None:
        """Finish the recording. On a terminal a live viewer serves on (see docs/rerun.md)."""
        try:
            self.rec.flush(timeout_sec=FLUSH_S)
            self.rec.disconnect()
        finally:
            viewer = self.viewer
            if viewer is not None:
                again = f"labflow view {self.run_dir}" + (" --web" if viewer.url else "")
                if viewer.alive() and viewers.on_terminal():
                    # the viewer holds the whole recording: it serves on until Ctrl-C
                    viewers.keep_until_exit(viewer, f"labflow: viewer closed; reopen: {again}")
                else:
                    viewer.stop()
                    print(f"labflow: viewer closed with the run; reopen: {again}", file=sys.stderr)


def _outline(film: Film) -> list[list[float]] | None:
    """The film's edge as a closed polyline in mm, from a polygon or a mask region."""
    region = film.region
    vertices = getattr(region, "vertices", None)
    if vertices is not None:
        v = np.asarray(vertices, float)
        return np.vstack([v, v[:1]]).tolist()
    mask = getattr(region, "mask", None)
    if mask is None:
        return None
    import cv2

    contours, _ = cv2.findContours(
        mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    if not contours:
        return None
    c = max(contours, key=len)[:, 0, :].astype(float)
    mm = region.frame.to_mm(c)
    return np.vstack([mm, mm[:1]]).tolist()


def _titled(name: str, unit: str) -> str:
    """An axis title: ``g_ph_S (S)``, or the bare name for a quantity without a unit."""
    return f"{name} ({unit})" if unit else name


def _axis_name(array: str, unit: str) -> str:
    """The curve timeline's name: ``voltage (mV)`` for an array in V, else ``name x1000``."""
    return f"{array} (m{unit})" if len(unit) == 1 else f"{array} x{X_SCALE}"


def _next_free(path: Path, taken: Sequence[Path] = ()) -> Path:
    """run.rrd, or run-2.rrd ... : the first part no session or earlier slide has written."""
    n, candidate = 1, path
    while candidate.exists() or candidate in taken:
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate
