"""`rerun` sink: films, contacts, path, probe, curves and values, logged as the run happens.

Everything is drawn in the robot frame (mm). A contact is drawn as its segment, coloured by
state: planned (grey), measured (green), flagged (orange), skipped or failed (red). Curves are
every declared array plotted against one of them (``x_array``), on a timeline of that array's
values; each measurement also logs its ``value_field`` on the ``measurement`` timeline, and,
when ``trend_key`` names film metadata, a point of value against that metadata.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.protocols import Event, Film, Measurement, RunInfo

COLOURS = {
    "planned": (150, 150, 150, 255),
    "measured": (40, 190, 90, 255),
    "flagged": (240, 150, 30, 255),
    "skipped": (220, 50, 50, 255),
    "failed": (220, 50, 50, 255),
}
X_SCALE = 1000  # timeline sequences are integers: an x array in V becomes mV steps


class RerunParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    viewer: Literal["file", "native"] = Field("file", description="record run.rrd, or spawn")
    x_array: str | None = Field(None, description="array on the curves' x axis")
    value_field: str | None = Field(None, description="scalar field to plot per contact")
    trend_key: str | None = Field(None, description="film metadata for the trend plot's x")
    log_value: bool = Field(True, description="plot log10 of the value in the trend")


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
        self.x_array = p.x_array or (arrays[0] if arrays else None)
        self.y_arrays = [a for a in arrays if a != self.x_array]
        fields = [k for k, v in run.schema.fields.items() if v.type == "float"]
        self.value_field = p.value_field or (fields[0] if fields else None)
        self.rec = rr.RecordingStream("labflow", recording_id=str(Path(run.run_dir).resolve()))
        self.path = _next_free(Path(run.run_dir) / "run.rrd")
        if p.viewer == "native":
            self.rec.spawn(default_blueprint=default_blueprint())
        else:
            self.rec.save(self.path, default_blueprint=default_blueprint())
        self.films: dict[tuple[str, str], Film] = {}
        self.contact_mm = 1.0
        self.count = 0
        self.trend: dict[str, list[float]] = {}

    # -- events --

    def handle(self, event: Event) -> None:
        handler = getattr(self, f"_on_{event.kind}", None)
        if handler is not None:
            self.rec.set_time("sim_time", duration=event.t_sim)
            handler(**event.data)

    def _on_films(self, batch: str, films: list[Film], image: Any = None) -> None:
        rr = self.rr
        if image is not None and image.frame is not None:
            rgb = np.ascontiguousarray(image.pixels[..., ::-1])
            frame = image.frame
            ox, oy = (o - 0.5 * frame.mm_per_px for o in frame.origin)
            self.rec.log(
                f"slide/{batch}/image",
                rr.Transform3D(translation=[ox, oy, 0], scale=frame.mm_per_px),
                static=True,
            )
            self.rec.log(f"slide/{batch}/image", rr.Image(rgb), static=True)
        for film in films:
            self.films[(batch, film.id)] = film
            outline = _outline(film)
            if outline is not None:
                self.rec.log(
                    f"slide/{batch}/films/{film.id}",
                    rr.LineStrips2D([outline], labels=[film.id], radii=0.05),
                    static=True,
                )

    def _on_plan(
        self, batch: str, targets: list, start: Any = None, contact_mm: float | None = None
    ) -> None:
        rr = self.rr
        self.contact_mm = contact_mm or self.contact_mm
        for t in targets:
            self._contact(batch, t.film, t.index, t.pose, "planned")
        path = [[t.pose.x, t.pose.y] for t in targets]
        if start is not None:
            path.insert(0, [start.x, start.y])
        self.rec.log(
            f"slide/{batch}/path", rr.LineStrips2D([path], radii=0.03, colors=[(80, 140, 255, 200)])
        )

    def _on_measurement(self, batch: str, measurement: Measurement) -> None:
        rr, m = self.rr, measurement
        self.rec.set_time("measurement", sequence=self.count)
        self.count += 1
        self._contact(batch, m.film, m.pose_index, m.pose, m.status)
        self.rec.log(f"slide/{batch}/probe", rr.Points2D([[m.pose.x, m.pose.y]], radii=0.3))
        self._curves(batch, m)
        value = m.fields.get(self.value_field) if self.value_field else None
        if m.valid and isinstance(value, int | float) and math.isfinite(value):
            self.rec.log(f"values/{self.value_field}", rr.Scalars(value))
            self._trend(batch, m.film, float(value))

    # -- pieces --

    def _contact(self, batch: str, film: str, index: int, pose: Any, state: str) -> None:
        a, b = pose.endpoints(self.contact_mm)
        self.rec.log(
            f"slide/{batch}/contacts/{film}/{index}",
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
        for name in self.y_arrays:
            y = np.asarray(m.arrays.get(name, ()), float)
            if y.shape != x.shape:
                continue
            self.rec.send_columns(
                f"curves/{name}/{batch}/{m.film}/{m.pose_index}",
                indexes=[self.rr.TimeColumn(f"{self.x_array} x{X_SCALE}", sequence=steps)],
                columns=self.rr.Scalars.columns(scalars=y),
            )

    def _trend(self, batch: str, film_id: str, value: float) -> None:
        film = self.films.get((batch, film_id))
        key = self.p.trend_key
        if film is None or key is None or not isinstance(film.metadata.get(key), int | float):
            return
        y = math.log10(value) if self.p.log_value and value > 0 else value
        x = float(film.metadata[key])
        self.trend.setdefault(film_id, []).append(y)
        self.rec.log(
            f"trend/points/{film_id}",
            self.rr.Points2D([[x, v] for v in self.trend[film_id]], radii=0.004),
        )
        self.rec.log(
            f"trend/medians/{film_id}",
            self.rr.Points2D(
                [[x, float(np.median(self.trend[film_id]))]], radii=0.01, colors=[(0, 0, 0, 255)]
            ),
        )

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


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


def _next_free(path: Path) -> Path:
    """run.rrd, or run-2.rrd ... for a resumed run, so no session's recording is overwritten."""
    n, candidate = 1, path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate
