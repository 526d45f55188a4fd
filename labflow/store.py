"""The durable run journal: SQLite in the run directory (WAL mode), or a lab's shared
PostgreSQL database (``output.store``). The backends are in :mod:`labflow.storage`; every query
is here, written once for both, and the tables are made by :mod:`labflow.migrations`.

Every measurement is committed, in one transaction with its arrays, before the engine moves on.

The store is generic: it keeps whatever arrays and scalar fields the end effector declared
(its :class:`~labflow.protocols.MeasurementSchema` is saved with the run), plus the films and
the planned targets, so a resumed run measures exactly the recorded poses. A target is
``planned`` (a pose to touch) or ``unplaced`` (a contact asked for that no valid pose fitted,
with the reason); the two together are what the run asked for, and survive a resume.
"""

from __future__ import annotations

import csv
import json
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame, PolygonRegion, Pose, Region
from labflow.protocols import (
    ArraySpec,
    FieldSpec,
    Film,
    Measurement,
    MeasurementSchema,
    Target,
    Unplaced,
)
from labflow.storage import Backend, Execute, StoreError, is_postgresql, mask
from labflow.storage.sqlite import damaged

__all__ = ["DB_NAME", "Store", "StoreError", "damaged", "open_existing"]

DB_NAME = "store.sqlite"
POINTER_NAME = "store.url"  # a run kept in PostgreSQL: its store's URL, password masked
_NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")

class Store:
    """A run's database. Open one per process; all writes go through this object.

    ``url`` None keeps the run in ``run_dir/store.sqlite``; a ``postgresql://`` URL keeps it
    in that database, as the run named after ``run_dir``'s last part.
    """

    def __init__(self, run_dir: str | Path, synchronous: str = "normal",
                 url: str | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / DB_NAME
        level = synchronous.upper()
        if level not in ("NORMAL", "FULL"):
            raise StoreError(f"synchronous must be normal or full, not {synchronous!r}")
        self.backend: Backend
        pointer = self.run_dir / POINTER_NAME  # where a run kept in PostgreSQL says it is
        self._pointer: str | None = None
        if is_postgresql(url):
            from labflow.storage.postgresql import PostgresBackend

            if self.path.exists():
                raise StoreError(f"{self.run_dir}: this run is kept in its {DB_NAME}, not in "
                                 "PostgreSQL: leave out --db (and the recipe's output.store)")
            self.backend = PostgresBackend(str(url), self.run_dir.resolve().name)
            self._pointer = mask(str(url))
        else:
            from labflow.storage.sqlite import SQLiteBackend

            if pointer.exists() and not self.path.exists():
                raise StoreError(f"{self.run_dir}: this run is kept in the PostgreSQL store "
                                 f"{pointer.read_text().strip()}; give its URL with --db")
            self.backend = SQLiteBackend(self.path, level)
        self._rows = self.backend.rows
        self.session: int | None = None

    def close(self) -> None:
        self.backend.close()

    # --- metadata ---------------------------------------------------------------------------

    def set_meta(self, **values: Any) -> None:
        with self._tx() as run:
            for key, value in values.items():
                run("INSERT INTO meta (key, value) VALUES (?, ?) "
                    "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                    (key, json.dumps(value)))

    def meta(self, key: str, default: Any = None) -> Any:
        rows = self._rows("SELECT value FROM meta WHERE key = ?", (key,))
        return json.loads(rows[0][0]) if rows else default

    def record_slide(self, key: str, batch: str, data: dict[str, Any]) -> None:
        """Keep what a stage found about one slide (its registration on the bed, say);
        ``summary.json`` lists these as ``{key: {batch: data}}``."""
        records = self.slide_records()
        records.setdefault(key, {})[batch] = data
        self.set_meta(slide_records=records)

    def slide_records(self) -> dict[str, dict[str, Any]]:
        """Every per-slide record kept with :meth:`record_slide`, by key and then batch."""
        return dict(self.meta("slide_records", {}))

    def save_schema(self, schema: MeasurementSchema) -> None:
        self.set_meta(
            schema={
                "fields": {k: asdict(v) for k, v in schema.fields.items()},
                "arrays": {k: asdict(v) for k, v in schema.arrays.items()},
            }
        )

    def schema(self) -> MeasurementSchema:
        raw = self.meta("schema") or {"fields": {}, "arrays": {}}
        return MeasurementSchema(
            fields={k: FieldSpec(**v) for k, v in raw["fields"].items()},
            arrays={k: ArraySpec(**v) for k, v in raw["arrays"].items()},
        )

    # --- sessions (one per `labflow run` or `--resume`) -------------------------------------

    def begin_session(self) -> int:
        with self._tx() as run:
            rows = run("INSERT INTO sessions (started) VALUES (?) RETURNING id", (time.time(),))
        self.session = int(rows[0][0])
        if self._pointer:  # so that a resume without the URL is refused, not run afresh
            (self.run_dir / POINTER_NAME).write_text(self._pointer + "\n")
        return self.session

    def end_session(self, wall_s: float, sim_s: float, outcome: str) -> None:
        with self._tx() as run:
            run("UPDATE sessions SET wall_s = ?, sim_s = ?, outcome = ? WHERE id = ?",
                (wall_s, sim_s, outcome, self.session))

    def last_outcome(self) -> str | None:
        """How the latest session ended ('running' if it was killed); None before any."""
        rows = self._rows("SELECT outcome FROM sessions ORDER BY id DESC LIMIT 1")
        return rows[0][0] if rows else None

    def totals(self) -> tuple[float, float]:
        """Wall and simulated seconds over every session of the run."""
        ((wall, sim),) = self._rows(
            "SELECT COALESCE(SUM(wall_s), 0), COALESCE(SUM(sim_s), 0) FROM sessions")
        return float(wall), float(sim)

    # --- films and targets ------------------------------------------------------------------

    def record_films(self, batch: str, films: Sequence[Film]) -> None:
        with self._tx() as run:
            for f in films:
                run("INSERT INTO films (batch, id, cx, cy, metadata) VALUES (?, ?, ?, ?, ?) "
                    "ON CONFLICT DO NOTHING",
                    (batch, f.id, f.centroid[0], f.centroid[1], json.dumps(f.metadata)))
                self._record_region(run, batch, f.id, f.region)

    def _record_region(self, run: Execute, batch: str, film_id: str, region: Region) -> None:
        # Masks are bit-packed (a 200 x 200 film is 5 kB); other region kinds are not kept.
        if isinstance(region, MaskRegion):
            kind, frame = "mask", {"origin": list(region.frame.origin),
                                   "mm_per_px": region.frame.mm_per_px}
            shape, data = list(region.mask.shape), np.packbits(region.mask).tobytes()
        elif isinstance(region, PolygonRegion):
            kind, frame = "polygon", {}
            shape, data = list(region.vertices.shape), region.vertices.astype("<f8").tobytes()
        else:
            return
        run("INSERT INTO film_regions VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
            (batch, film_id, kind, json.dumps(frame), json.dumps(shape), data))

    def film_objects(self) -> list[tuple[str, Film]]:
        """``(batch, Film)`` for every recorded film, regions rebuilt from what was stored.

        A film whose region kind is not kept has ``region`` None.
        """
        regions: dict[tuple[str, str], Region] = {}
        for batch, fid, kind, frame, shape, data in self._rows(
            "SELECT batch, id, kind, frame, shape, data FROM film_regions"
        ):
            dims = tuple(json.loads(shape))
            if kind == "mask":
                bits = np.unpackbits(np.frombuffer(data, np.uint8), count=int(np.prod(dims)))
                fr = json.loads(frame)
                regions[batch, fid] = MaskRegion(
                    bits.reshape(dims).astype(bool),
                    PixelFrame(tuple(fr["origin"]), float(fr["mm_per_px"])),
                )
            else:
                regions[batch, fid] = PolygonRegion(np.frombuffer(data, "<f8").reshape(dims))
        return [
            (f["batch"], Film(f["id"], regions.get((f["batch"], f["id"])),  # type: ignore[arg-type]
                              (f["cx"], f["cy"]), f["metadata"]))  # (None: documented above)
            for f in self.films()
        ]

    def films(self) -> list[dict[str, Any]]:
        # Insertion order: SQLite's implicit rowid, a column of that name on PostgreSQL.
        rows = self._rows("SELECT batch, id, cx, cy, metadata FROM films ORDER BY rowid")
        return [
            {"batch": b, "id": i, "cx": x, "cy": y, "metadata": json.loads(m)}
            for b, i, x, y, m in rows
        ]

    def targets(self, batch: str) -> list[Target]:
        """The batch's targets to touch, planned and extra, in the order they were kept."""
        rows = self._rows(
            "SELECT film, idx, x, y, yaw FROM targets WHERE batch = ? "
            "AND status IN ('planned', 'extra') ORDER BY seq", (batch,)
        )
        return [Target(f, i, Pose(x, y, yaw)) for f, i, x, y, yaw in rows]

    def unplaced(self, batch: str | None = None) -> list[Unplaced]:
        """Contacts asked for that no valid pose fitted, one per film and reason."""
        where, params = ("", ()) if batch is None else (" AND batch = ?", (batch,))
        rows = self._rows(
            "SELECT batch, film, idx, COALESCE(reason, '') FROM targets "
            f"WHERE status = 'unplaced'{where} ORDER BY batch, seq", params
        )
        grouped: dict[tuple[str, str, str], list[int]] = {}
        for b, film, idx, reason in rows:
            grouped.setdefault((b, film, reason), []).append(int(idx))
        return [Unplaced(film, tuple(ix), reason, b) for (b, film, reason), ix in grouped.items()]

    def record_targets(
        self, batch: str, targets: Sequence[Target], unplaced: Sequence[Unplaced] = ()
    ) -> list[Target]:
        """Keep a batch's planned targets and its unplaced contacts, in one transaction; if
        the batch was kept already, return its planned targets instead.

        So a resumed run measures exactly the poses first planned, never a re-plan, and counts
        the same unplaced contacts. An unplaced row has no pose: it holds the film's first
        planned pose, or zeros (x, y and yaw are required columns), and is never visited.
        """
        if self._rows("SELECT 1 FROM targets WHERE batch = ? LIMIT 1", (batch,)):
            return self.targets(batch)
        first = {t.film: t.pose for t in reversed(targets)}
        with self._tx() as run:
            for seq, t in enumerate(targets):
                run("INSERT INTO targets VALUES (?, ?, ?, ?, ?, ?, ?, 'planned', NULL)",
                    (batch, seq, t.film, t.index, t.pose.x, t.pose.y, t.pose.theta_deg))
            seq = len(targets)
            for u in unplaced:
                pose = first.get(u.film, Pose(0.0, 0.0, 0.0))
                for idx in u.indices:
                    run("INSERT INTO targets VALUES (?, ?, ?, ?, ?, ?, ?, 'unplaced', ?)",
                        (batch, seq, u.film, idx, pose.x, pose.y, pose.theta_deg, u.reason))
                    seq += 1
        return list(targets)

    def append_targets(self, batch: str, film: str, poses: Sequence[Pose]) -> list[Target]:
        """Keep a contact policy's decision on one film, before any of it is measured: its
        extra poses as targets (status ``extra``, indices after the film's others, kept
        after the batch's other targets), and that the film was decided, even with none; all
        in one transaction.

        So a resumed run measures each extra contact once and never asks again for a film
        already decided: a film decided already keeps its first decision (its extras are
        returned).
        """
        decided = self.extra_targets(batch)
        if film in decided:
            return [t for t in self.targets(batch) if t.film == film and t.index in decided[film]]
        with self._tx() as run:
            ((seq,),) = run("SELECT COALESCE(MAX(seq), -1) + 1 FROM targets WHERE batch = ?",
                            (batch,))
            ((idx,),) = run(
                "SELECT COALESCE(MAX(idx), -1) + 1 FROM (SELECT idx FROM targets WHERE batch = ? "
                "AND film = ? UNION SELECT idx FROM measurements WHERE batch = ? AND film = ?) "
                "AS taken", (batch, film, batch, film))
            added = [Target(film, int(idx) + i, pose) for i, pose in enumerate(poses)]
            for i, t in enumerate(added):
                run("INSERT INTO targets VALUES (?, ?, ?, ?, ?, ?, ?, 'extra', NULL)",
                    (batch, int(seq) + i, t.film, t.index, t.pose.x, t.pose.y, t.pose.theta_deg))
            run("INSERT INTO meta (key, value) VALUES (?, ?)",
                (_decision_key(batch, film), json.dumps([t.index for t in added])))
        return added

    def extra_targets(self, batch: str) -> dict[str, list[int]]:
        """The films of ``batch`` a contact policy has decided on, each with the pose
        indices of its extra targets (none: the policy wanted no more there)."""
        prefix = _decision_key(batch, "")
        rows = self._rows("SELECT key, value FROM meta WHERE key LIKE ?", (_DECISIONS + "%",))
        return {key[len(prefix):]: json.loads(value) for key, value in rows
                if key.startswith(prefix)}

    def _extra_keys(self) -> set[tuple[str, str, int]]:
        """(batch, film, pose index) of every extra target."""
        rows = self._rows("SELECT batch, film, idx FROM targets WHERE status = 'extra'")
        return {(b, f, int(i)) for b, f, i in rows}

    # --- measurements -----------------------------------------------------------------------

    def done(self, batch: str) -> set[tuple[str, int]]:
        """(film, pose index) pairs with a committed measurement in ``batch``."""
        rows = self._rows("SELECT film, idx FROM measurements WHERE batch = ?", (batch,))
        return {(f, i) for f, i in rows}

    def record(self, batch: str, m: Measurement) -> int:
        """Commit one measurement with its arrays, in one transaction."""
        with self._tx() as run:
            rows = run(
                "INSERT INTO measurements (batch, film, idx, x, y, yaw, status, valid, reason,"
                " fields, t_sim, t_wall, session) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)"
                " RETURNING id",
                (
                    batch,
                    m.film,
                    m.pose_index,
                    m.pose.x,
                    m.pose.y,
                    m.pose.theta_deg,
                    m.status,
                    int(m.valid),
                    m.reason,
                    json.dumps(_jsonable(m.fields)),
                    m.t_sim,
                    m.t_wall,
                    self.session,
                ),
            )
            mid = int(rows[0][0])
            for name, arr in m.arrays.items():
                a = np.ascontiguousarray(arr)
                run("INSERT INTO arrays VALUES (?, ?, ?, ?, ?)",
                    (mid, name, a.dtype.str, json.dumps(a.shape), a.tobytes()))
        return mid

    def measurements(self, with_arrays: bool = False) -> Iterator[dict[str, Any]]:
        rows = self._rows(
            "SELECT id, batch, film, idx, x, y, yaw, status, valid, reason, fields, t_sim "
            "FROM measurements ORDER BY id"
        )
        extra = self._extra_keys()
        for mid, batch, film, idx, x, y, yaw, status, valid, reason, fields, t_sim in rows:
            row = {
                "id": mid,
                "batch": batch,
                "film": film,
                "pose": idx,
                "x_mm": x,
                "y_mm": y,
                "yaw_deg": yaw,
                "status": status,
                "valid": bool(valid),
                "reason": reason or "",
                "fields": json.loads(fields),
                "t_sim": t_sim,
                "adaptive": (batch, film, int(idx)) in extra,
            }
            if with_arrays:
                row["arrays"] = self.arrays(mid)
            yield row

    def measurement_objects(self, batch: str | None = None) -> list[Measurement]:
        """Stored measurements (arrays included) as :class:`Measurement`, in commit order."""
        return [
            Measurement(
                film=r["film"], pose_index=r["pose"], pose=Pose(r["x_mm"], r["y_mm"], r["yaw_deg"]),
                status=r["status"], valid=r["valid"], reason=r["reason"], fields=r["fields"],
                arrays=r["arrays"], t_sim=r["t_sim"] or 0.0, adaptive=r["adaptive"],
            )
            for r in self.measurements(with_arrays=True)
            if batch is None or r["batch"] == batch
        ]

    def arrays(self, measurement_id: int) -> dict[str, np.ndarray]:
        rows = self._rows(
            "SELECT name, dtype, shape, data FROM arrays WHERE measurement = ?", (measurement_id,)
        )
        return {
            n: np.frombuffer(d, dtype=np.dtype(t)).reshape(json.loads(s)) for n, t, s, d in rows
        }

    def reasons(self) -> dict[str, int]:
        """Why each pose that was not simply measured is not: a tally by reason.

        The numbers in a reason (distances, heights) are blanked, so like reasons count
        together: ``{"skipped: too close to the edge (# mm)": 3, ...}``, sorted by reason.
        """
        tally: dict[str, int] = {}
        rows = self._rows(
            "SELECT status, COALESCE(reason, ''), COUNT(*) FROM measurements "
            "WHERE status != 'measured' GROUP BY status, reason"
        )
        unplaced = self._rows(
            "SELECT 'unplaced', COALESCE(reason, ''), COUNT(*) FROM targets "
            "WHERE status = 'unplaced' GROUP BY reason"
        )
        for status, reason, n in [*rows, *unplaced]:
            text = _NUMBER.sub("#", reason) or "no reason given"
            key = text if text.startswith(status) else f"{status}: {text}"
            tally[key] = tally.get(key, 0) + int(n)
        return dict(sorted(tally.items()))

    def counts(self) -> dict[str, int]:
        """What the run asked for and what became of it.

        ``planned`` (every contact asked for, extra contacts of a contact policy included) =
        ``measurements`` (touched: measured, flagged or failed) + ``skipped`` (refused before
        touchdown) + ``unplaced`` (no valid pose fitted) + ``pending`` (not reached yet: 0
        once a run has finished). ``extra_contacts`` counts the policy's extras.
        """
        by_status = dict(self._rows("SELECT status, COUNT(*) FROM measurements GROUP BY status"))
        ((valid,),) = self._rows("SELECT COALESCE(SUM(valid), 0) FROM measurements")
        by_target = dict(self._rows("SELECT status, COUNT(*) FROM targets GROUP BY status"))
        films = self._rows("SELECT COUNT(*) FROM films")[0][0]
        skipped = int(by_status.get("skipped", 0))
        touched = sum(int(n) for status, n in by_status.items() if status != "skipped")
        unplaced = int(by_target.get("unplaced", 0))
        # A measurement a stage made without recording its target was asked for too.
        ((planned,),) = self._rows(
            "SELECT COUNT(*) FROM (SELECT batch, film, idx FROM targets "
            "UNION SELECT batch, film, idx FROM measurements) AS asked"
        )
        return {
            "planned": int(planned),
            "measurements": touched,
            "valid": int(valid),
            "films": int(films),
            "skipped": skipped,
            "unplaced": unplaced,
            "pending": int(planned) - touched - skipped - unplaced,
            "flagged_contacts": int(by_status.get("flagged", 0)),
            "failed": int(by_status.get("failed", 0)),
            "extra_contacts": int(by_target.get("extra", 0)),
        }

    # --- export -----------------------------------------------------------------------------

    def export_csv(self, out: str | Path) -> int:
        """One row per measurement, with film metadata and the declared scalar fields.

        Then when it was committed: ``committed_utc`` (wall clock, ISO 8601 in UTC),
        ``t_sim_s`` (simulated seconds into its session; empty on a real clock) and
        ``session`` (1 for the first ``labflow run``, one more for each ``--resume``).
        """
        from datetime import UTC, datetime

        schema = self.schema()
        meta = {(f["batch"], f["id"]): f["metadata"] for f in self.films()}
        meta_keys = sorted({k for m in meta.values() for k in m})
        field_keys = list(schema.fields)
        header = ["batch", "film", "pose", "x_mm", "y_mm", "yaw_deg", "valid", "status", "reason"]
        header += [k for k in meta_keys if k not in header]
        header += [k for k in field_keys if k not in header]
        times = ("committed_utc", "t_sim_s", "session")
        header += [k for k in times if k not in header]
        when = {mid: (t_wall, session) for mid, t_wall, session in
                self._rows("SELECT id, t_wall, session FROM measurements")}
        simulated = self._simulated()
        n = 0
        with open(out, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            for row in self.measurements():
                film_meta = meta.get((row["batch"], row["film"]), {})
                t_wall, session = when[row["id"]]
                committed = None if t_wall is None else (
                    datetime.fromtimestamp(t_wall, UTC).isoformat(timespec="milliseconds")
                    .replace("+00:00", "Z"))
                stamps = {"committed_utc": committed, "session": session,
                          "t_sim_s": row["t_sim"] if simulated else None}
                values = {**row, **film_meta, **row["fields"], **stamps}
                w.writerow([_cell(values.get(k, "")) for k in header])
                n += 1
        return n

    def _simulated(self) -> bool:
        """Whether the run's recipe ran on a simulated clock (its text is kept in the store)."""
        from labflow.recipe import RecipeError, parse

        try:
            return parse(self.meta("recipe_text") or "").recipe.clock.simulated
        except RecipeError:
            return False

    # --- internals --------------------------------------------------------------------------

    def _tx(self) -> Any:
        """All or nothing: ``with self._tx() as run: run(sql, params)``."""
        return self.backend.transaction()


_DECISIONS = "adaptive/"  # meta keys: a contact policy's decision per (batch, film)


def _decision_key(batch: str, film: str) -> str:
    return f"{_DECISIONS}{json.dumps(batch)}/{film}"


def _jsonable(fields: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in fields.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and v != v:  # NaN is not JSON; keep it as null
            v = None
        out[k] = v
    return out


def _cell(value: Any) -> Any:
    if isinstance(value, bool):
        return int(value)
    return "" if value is None else value


def open_existing(run_dir: str | Path, url: str | None = None) -> Store:
    """Open a finished or stopped run's store (in PostgreSQL at ``url``, if given); a clear
    error if there is none."""
    path = Path(run_dir) / DB_NAME
    if url is None and not path.is_file() and not (Path(run_dir) / POINTER_NAME).is_file():
        raise StoreError(f"{run_dir}: no labflow run here (missing {DB_NAME})")
    if url is not None and not Path(run_dir).is_dir():
        raise StoreError(f"{run_dir}: no labflow run here")
    store = Store(run_dir, url=url)
    if store.meta("recipe_hash") is None:
        store.close()
        raise StoreError(f"{run_dir}: no labflow run kept in {store.backend.where}")
    return store
