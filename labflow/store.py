"""The durable run journal: one SQLite database per run directory, in WAL mode.

Every measurement is committed before the engine moves on. ``synchronous=NORMAL`` (default)
survives a killed process: a committed transaction is in the WAL before ``commit`` returns.
``synchronous=FULL`` also fsyncs the WAL on every commit, so it survives power loss, at a cost
measured by ``labflow bench engine``.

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
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np

from labflow.errors import UsageError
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

DB_NAME = "store.sqlite"
_NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY, started REAL NOT NULL, wall_s REAL DEFAULT 0, sim_s REAL DEFAULT 0,
    outcome TEXT DEFAULT 'running');
CREATE TABLE IF NOT EXISTS films (
    batch TEXT NOT NULL, id TEXT NOT NULL, cx REAL, cy REAL, metadata TEXT NOT NULL,
    PRIMARY KEY (batch, id));
CREATE TABLE IF NOT EXISTS film_regions (
    batch TEXT NOT NULL, id TEXT NOT NULL, kind TEXT NOT NULL, frame TEXT NOT NULL,
    shape TEXT NOT NULL, data BLOB NOT NULL, PRIMARY KEY (batch, id));
CREATE TABLE IF NOT EXISTS targets (
    batch TEXT NOT NULL, seq INTEGER NOT NULL, film TEXT NOT NULL, idx INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, yaw REAL NOT NULL,
    status TEXT NOT NULL DEFAULT 'planned', reason TEXT,
    PRIMARY KEY (batch, seq), UNIQUE (batch, film, idx));
CREATE TABLE IF NOT EXISTS measurements (
    id INTEGER PRIMARY KEY, batch TEXT NOT NULL, film TEXT NOT NULL, idx INTEGER NOT NULL,
    x REAL, y REAL, yaw REAL, status TEXT NOT NULL, valid INTEGER NOT NULL, reason TEXT,
    fields TEXT NOT NULL, t_sim REAL, t_wall REAL, session INTEGER,
    UNIQUE (batch, film, idx));
CREATE TABLE IF NOT EXISTS arrays (
    measurement INTEGER NOT NULL REFERENCES measurements(id), name TEXT NOT NULL,
    dtype TEXT NOT NULL, shape TEXT NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (measurement, name));
"""


class StoreError(UsageError):
    """The run directory cannot be used as asked (the message says what to do)."""


# SQLite's codes for a file whose pages are not a sound database.
_DAMAGED = ("SQLITE_CORRUPT", "SQLITE_NOTADB")


def damaged(path: Path, exc: sqlite3.DatabaseError) -> StoreError | None:
    """The error to show for a store that SQLite finds damaged; None for any other error."""
    if getattr(exc, "sqlite_errorname", "") not in _DAMAGED:
        return None
    return StoreError(
        f"{path} is damaged ({exc}); recover what it holds into a new file with: "
        f"sqlite3 {path} .recover | sqlite3 {path.with_name('recovered.sqlite')}"
    )


class Store:
    """A run's database. Open one per process; all writes go through this object."""

    def __init__(self, run_dir: str | Path, synchronous: str = "normal") -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / DB_NAME
        level = synchronous.upper()
        if level not in ("NORMAL", "FULL"):
            raise StoreError(f"synchronous must be normal or full, not {synchronous!r}")
        self.db = sqlite3.connect(self.path, isolation_level=None)
        try:
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute(f"PRAGMA synchronous={level}")
            self.db.executescript(_SCHEMA)
            _add_target_status(self.db)
        except sqlite3.DatabaseError as exc:
            self.db.close()
            raise damaged(self.path, exc) or exc from None
        self.session: int | None = None

    def close(self) -> None:
        self.db.close()

    # --- metadata ---------------------------------------------------------------------------

    def set_meta(self, **values: Any) -> None:
        with self._tx():
            for key, value in values.items():
                self.db.execute(
                    "INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value))
                )

    def meta(self, key: str, default: Any = None) -> Any:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else default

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
        with self._tx():
            cur = self.db.execute("INSERT INTO sessions (started) VALUES (?)", (time.time(),))
        self.session = cast(int, cur.lastrowid)  # set by every INSERT
        return self.session

    def end_session(self, wall_s: float, sim_s: float, outcome: str) -> None:
        with self._tx():
            self.db.execute(
                "UPDATE sessions SET wall_s = ?, sim_s = ?, outcome = ? WHERE id = ?",
                (wall_s, sim_s, outcome, self.session),
            )

    def last_outcome(self) -> str | None:
        """How the latest session ended ('running' if it was killed); None before any."""
        row = self.db.execute("SELECT outcome FROM sessions ORDER BY id DESC LIMIT 1").fetchone()
        return row[0] if row else None

    def totals(self) -> tuple[float, float]:
        """Wall and simulated seconds over every session of the run."""
        wall, sim = self.db.execute(
            "SELECT COALESCE(SUM(wall_s), 0), COALESCE(SUM(sim_s), 0) FROM sessions"
        ).fetchone()
        return float(wall), float(sim)

    # --- films and targets ------------------------------------------------------------------

    def record_films(self, batch: str, films: Sequence[Film]) -> None:
        with self._tx():
            for f in films:
                self.db.execute(
                    "INSERT OR IGNORE INTO films VALUES (?, ?, ?, ?, ?)",
                    (batch, f.id, f.centroid[0], f.centroid[1], json.dumps(f.metadata)),
                )
                self._record_region(batch, f.id, f.region)

    def _record_region(self, batch: str, film_id: str, region: Region) -> None:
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
        self.db.execute(
            "INSERT OR IGNORE INTO film_regions VALUES (?, ?, ?, ?, ?, ?)",
            (batch, film_id, kind, json.dumps(frame), json.dumps(shape), data),
        )

    def film_objects(self) -> list[tuple[str, Film]]:
        """``(batch, Film)`` for every recorded film, regions rebuilt from what was stored.

        A film whose region kind is not kept has ``region`` None.
        """
        regions: dict[tuple[str, str], Region] = {}
        for batch, fid, kind, frame, shape, data in self.db.execute(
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
        rows = self.db.execute("SELECT batch, id, cx, cy, metadata FROM films ORDER BY rowid")
        return [
            {"batch": b, "id": i, "cx": x, "cy": y, "metadata": json.loads(m)}
            for b, i, x, y, m in rows
        ]

    def targets(self, batch: str) -> list[Target]:
        """The batch's planned targets (poses to touch), in the order to visit them."""
        rows = self.db.execute(
            "SELECT film, idx, x, y, yaw FROM targets WHERE batch = ? AND status = 'planned' "
            "ORDER BY seq", (batch,)
        )
        return [Target(f, i, Pose(x, y, yaw)) for f, i, x, y, yaw in rows]

    def unplaced(self, batch: str | None = None) -> list[Unplaced]:
        """Contacts asked for that no valid pose fitted, one per film and reason."""
        rows = self.db.execute(
            "SELECT batch, film, idx, COALESCE(reason, '') FROM targets WHERE status = "
            "'unplaced' AND (? IS NULL OR batch = ?) ORDER BY batch, seq", (batch, batch)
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
        if self.db.execute("SELECT 1 FROM targets WHERE batch = ? LIMIT 1", (batch,)).fetchone():
            return self.targets(batch)
        first = {t.film: t.pose for t in reversed(targets)}
        with self._tx():
            for seq, t in enumerate(targets):
                self.db.execute(
                    "INSERT INTO targets VALUES (?, ?, ?, ?, ?, ?, ?, 'planned', NULL)",
                    (batch, seq, t.film, t.index, t.pose.x, t.pose.y, t.pose.theta_deg),
                )
            seq = len(targets)
            for u in unplaced:
                pose = first.get(u.film, Pose(0.0, 0.0, 0.0))
                for idx in u.indices:
                    self.db.execute(
                        "INSERT INTO targets VALUES (?, ?, ?, ?, ?, ?, ?, 'unplaced', ?)",
                        (batch, seq, u.film, idx, pose.x, pose.y, pose.theta_deg, u.reason),
                    )
                    seq += 1
        return list(targets)

    # --- measurements -----------------------------------------------------------------------

    def done(self, batch: str) -> set[tuple[str, int]]:
        """(film, pose index) pairs with a committed measurement in ``batch``."""
        rows = self.db.execute("SELECT film, idx FROM measurements WHERE batch = ?", (batch,))
        return {(f, i) for f, i in rows}

    def record(self, batch: str, m: Measurement) -> int:
        """Commit one measurement with its arrays, in one transaction."""
        with self._tx():
            cur = self.db.execute(
                "INSERT INTO measurements (batch, film, idx, x, y, yaw, status, valid, reason,"
                " fields, t_sim, t_wall, session) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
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
            mid = cast(int, cur.lastrowid)
            for name, arr in m.arrays.items():
                a = np.ascontiguousarray(arr)
                self.db.execute(
                    "INSERT INTO arrays VALUES (?, ?, ?, ?, ?)",
                    (mid, name, a.dtype.str, json.dumps(a.shape), a.tobytes()),
                )
        return mid

    def measurements(self, with_arrays: bool = False) -> Iterator[dict[str, Any]]:
        rows = self.db.execute(
            "SELECT id, batch, film, idx, x, y, yaw, status, valid, reason, fields, t_sim "
            "FROM measurements ORDER BY id"
        ).fetchall()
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
                arrays=r["arrays"], t_sim=r["t_sim"] or 0.0,
            )
            for r in self.measurements(with_arrays=True)
            if batch is None or r["batch"] == batch
        ]

    def arrays(self, measurement_id: int) -> dict[str, np.ndarray]:
        rows = self.db.execute(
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
        rows = self.db.execute(
            "SELECT status, COALESCE(reason, ''), COUNT(*) FROM measurements "
            "WHERE status != 'measured' GROUP BY status, reason"
        )
        unplaced = self.db.execute(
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

        ``planned`` (every contact asked for) = ``measurements`` (touched: measured, flagged
        or failed) + ``skipped`` (refused before touchdown) + ``unplaced`` (no valid pose
        fitted) + ``pending`` (not reached yet: 0 once a run has finished).
        """
        by_status = dict(
            self.db.execute("SELECT status, COUNT(*) FROM measurements GROUP BY status")
        )
        valid = self.db.execute("SELECT COALESCE(SUM(valid), 0) FROM measurements").fetchone()[0]
        by_target = dict(self.db.execute("SELECT status, COUNT(*) FROM targets GROUP BY status"))
        films = self.db.execute("SELECT COUNT(*) FROM films").fetchone()[0]
        skipped = int(by_status.get("skipped", 0))
        touched = sum(int(n) for status, n in by_status.items() if status != "skipped")
        unplaced = int(by_target.get("unplaced", 0))
        # A measurement a stage made without recording its target was asked for too.
        planned = self.db.execute(
            "SELECT COUNT(*) FROM (SELECT batch, film, idx FROM targets "
            "UNION SELECT batch, film, idx FROM measurements)"
        ).fetchone()[0]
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
                self.db.execute("SELECT id, t_wall, session FROM measurements")}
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
        return _Transaction(self.db)


def _add_target_status(db: sqlite3.Connection) -> None:
    """A store made before targets had a status gets the columns (every old row: planned)."""
    columns = {row[1] for row in db.execute("PRAGMA table_info(targets)")}
    if "status" not in columns:
        db.execute("ALTER TABLE targets ADD COLUMN status TEXT NOT NULL DEFAULT 'planned'")
        db.execute("ALTER TABLE targets ADD COLUMN reason TEXT")


class _Transaction:
    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> None:
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self.db.execute("ROLLBACK" if exc_type else "COMMIT")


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


def open_existing(run_dir: str | Path) -> Store:
    """Open a finished or stopped run's store; a clear error if there is none."""
    path = Path(run_dir) / DB_NAME
    if not path.is_file():
        raise StoreError(f"{run_dir}: no labflow run here (missing {DB_NAME})")
    return Store(run_dir)
