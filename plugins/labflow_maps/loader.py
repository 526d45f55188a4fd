"""A finished run's films and measurements, read back from its store as the core's types.

Film regions come from ``Store.film_objects()`` (the masks or polygons the store kept). A film
without a kept region (an older store) has region None, and the analyser maps it over an
approximate disc (``labflow_maps.interpolate.approximate_region``).

The films are stored as imaged; a registered slide's poses as measured, on the bed. So each
contact is taken back onto the slide as imaged, through the run's own registration of its
slide (``Store.slide_records()``), before it is mapped over its film.
"""

from __future__ import annotations

import math
import sqlite3
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from labflow.errors import UsageError
from labflow.geometry import Pose
from labflow.protocols import Film, Measurement
from labflow.store import DB_NAME, Store


@dataclass
class RunData:
    """One run: films and measurements per batch (slide), in recorded order."""

    run_dir: Path
    films: dict[str, list[Film]] = field(default_factory=dict)
    measurements: dict[str, list[Measurement]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def batches(self) -> list[str]:
        return list(self.films)


def open_run(run_dir: str | Path) -> Store:
    """The run's store, or a one-line ``UsageError`` naming what is wrong with ``run_dir``."""
    path = Path(run_dir)
    if not path.exists():
        raise UsageError(f"{run_dir}: no such directory")
    if not path.is_dir():
        raise UsageError(f"{run_dir}: not a directory")
    if not (path / DB_NAME).is_file():
        raise UsageError(f"{run_dir}: not a labflow run directory (no {DB_NAME})")
    try:
        store = Store(path)
        store.counts()
    except sqlite3.DatabaseError as exc:
        raise UsageError(f"{run_dir}: cannot read its {DB_NAME} ({exc})") from None
    return store


def load_run(run_dir: str | Path, with_arrays: bool = False) -> RunData:
    """Read a run; a ``UsageError`` if it is not one or holds no measurement."""
    import json

    store = open_run(run_dir)
    try:
        data = RunData(Path(run_dir))
        rows = list(store.measurements(with_arrays=with_arrays))
        if not rows:
            raise UsageError(f"{run_dir}: the run has no measurements")
        by_batch: dict[str, list[Measurement]] = defaultdict(list)
        back = imaged_from_bed(store)
        for row in rows:
            m = measurement_from_row(row)
            motion = back.get(row["batch"])
            if motion is not None:
                m = replace(m, pose=motion.pose(m.pose))
            by_batch[row["batch"]].append(m)
        for batch, film in film_objects(store):
            data.films.setdefault(batch, []).append(film)
        data.measurements = {b: by_batch.get(b, []) for b in data.films}
        data.meta = {k: store.meta(k) for k in ("name", "seed", "started", "schema")}
        summary = Path(run_dir) / "summary.json"
        if summary.is_file():
            try:
                data.summary = json.loads(summary.read_text())
            except ValueError:
                data.summary = {}
        return data
    finally:
        store.close()


def measurement_from_row(row: dict[str, Any]) -> Measurement:
    fields = {k: (math.nan if v is None else v) for k, v in row["fields"].items()}
    return Measurement(
        film=row["film"], pose_index=int(row["pose"]),
        pose=Pose(float(row["x_mm"]), float(row["y_mm"]), float(row["yaw_deg"])),
        status=row["status"], valid=bool(row["valid"]), reason=row.get("reason", ""),
        fields=fields, arrays=dict(row.get("arrays", {})), t_sim=row.get("t_sim") or 0.0,
        adaptive=bool(row.get("adaptive", False)))


def imaged_from_bed(store: Store) -> dict[str, Any]:
    """Batch -> the rigid motion from the bed back to the slide as imaged, for every slide
    the run registered (a refused or absent registration leaves its poses as they are)."""
    from labflow_vision.registration import RigidMotion

    records: dict[str, Any] = store.slide_records().get("registration", {})
    return {batch: RigidMotion.from_record(r).inverse() for batch, r in records.items()
            if "refused" not in r and "center_mm" in r}


def film_objects(store: Store) -> list[tuple[str, Film]]:
    """(batch, Film) pairs with the regions the store kept (None where it kept none)."""
    if hasattr(store, "film_objects"):
        return list(store.film_objects())
    # A store from before film regions were kept.
    return [(f["batch"], Film(f["id"], None, (f["cx"], f["cy"]), f["metadata"]))
            for f in store.films()]
