"""The lab's campaign queue, in the same PostgreSQL database as the store.

A campaign is a recipe and a number of slides. Stations claim slides one at a time with
``SELECT ... FOR UPDATE SKIP LOCKED`` (two stations never get one slide) and hold a lease on
the slide that they renew while they work; a slide whose lease ran out (its station was
killed) is claimed again by the next station, which continues it from the store. The queue's
tables live in the schema ``labflow`` and are made by ``labflow/migrations/queue/``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from labflow.migrations import upgrade
from labflow.storage import Execute, StoreError, mask
from labflow.storage.postgresql import connect

SCHEMA = "labflow"


def run_name(campaign: int) -> str:
    """The store run that keeps a campaign's measurements (one batch per slide)."""
    return f"campaign-{campaign}"


class Queue:
    """One connection to the lab's queue; every method is one transaction."""

    def __init__(self, url: str) -> None:
        self.url, self.where = url, mask(url)
        self.conn = connect(url)
        try:
            upgrade("queue", self.where, self._locked,
                    lambda run: int(run("SELECT COALESCE(MAX(version), 0) FROM schema_version",
                                        ())[0][0]),
                    lambda run, version: run("INSERT INTO schema_version VALUES (%s)",
                                             (version,)))
        except BaseException:
            self.conn.close()
            raise

    def close(self) -> None:
        self.conn.close()

    @contextmanager
    def _tx(self) -> Iterator[Execute]:
        with self.conn.transaction():
            def run(sql: str, params: Any) -> list[tuple[Any, ...]]:
                cur = self.conn.execute(sql, params or None)
                return cur.fetchall() if cur.description else []

            yield run

    @contextmanager
    def _locked(self) -> Iterator[Execute]:
        with self._tx() as run:
            run("SELECT pg_advisory_xact_lock(hashtext('labflow queue'))", ())
            run(f"CREATE SCHEMA IF NOT EXISTS {SCHEMA}", ())
            run(f"SET LOCAL search_path TO {SCHEMA}", ())
            run("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER)", ())
            yield run

    # --- submitting and watching ------------------------------------------------------------

    def submit(self, name: str, recipe_hash: str, recipe_text: str, slides: int) -> int:
        """Queue a campaign of ``slides`` slides (numbered from 1); returns its id."""
        if slides < 1:
            raise StoreError(f"a campaign needs at least one slide, not {slides}")
        with self._tx() as run:
            ((cid,),) = run(f"INSERT INTO {SCHEMA}.campaigns (name, recipe_hash, recipe_text,"
                            " submitted) VALUES (%s, %s, %s, now()) RETURNING id",
                            (name, recipe_hash, recipe_text))
            run(f"INSERT INTO {SCHEMA}.slides (campaign, slide) "
                "SELECT %s, n FROM generate_series(1, %s) AS n", (cid, slides))
        return int(cid)

    def campaign(self, campaign: int) -> dict[str, Any]:
        """A campaign's name and recipe; a one-line error naming an id that does not exist."""
        rows = self._tx_rows(f"SELECT name, recipe_hash, recipe_text FROM {SCHEMA}.campaigns "
                             "WHERE id = %s", (campaign,))
        if not rows:
            raise StoreError(f"campaign {campaign} does not exist in {self.where}")
        name, recipe_hash, recipe_text = rows[0]
        return {"id": campaign, "name": name, "recipe_hash": recipe_hash,
                "recipe_text": recipe_text}

    def latest(self) -> int:
        rows = self._tx_rows(f"SELECT MAX(id) FROM {SCHEMA}.campaigns", ())
        if rows[0][0] is None:
            raise StoreError(f"no campaign has been submitted to {self.where}")
        return int(rows[0][0])

    def latest_open(self) -> int:
        """The newest campaign with a slide not done yet, else the newest campaign."""
        rows = self._tx_rows(f"SELECT MAX(campaign) FROM {SCHEMA}.slides WHERE state != 'done'",
                             ())
        return int(rows[0][0]) if rows[0][0] is not None else self.latest()

    def status(self, campaign: int) -> dict[str, Any]:
        """Slides by state, measurements kept, and each station's slides and last heartbeat."""
        info = self.campaign(campaign)
        states = dict(self._tx_rows(
            f"SELECT state, COUNT(*) FROM {SCHEMA}.slides WHERE campaign = %s GROUP BY state",
            (campaign,)))
        sim_s = self._station_sim_s(campaign)
        stations = {
            name: {"slides_done": int(done), "last_heartbeat": beat.isoformat(),
                   "sim_s": round(sim_s.get(name, 0.0), 3)}
            for name, done, beat in self._tx_rows(
                f"SELECT name, slides_done, heartbeat FROM {SCHEMA}.stations "
                "WHERE campaign = %s ORDER BY name", (campaign,))
        }
        return {
            "campaign": campaign, "name": info["name"],
            "slides": {s: int(states.get(s, 0)) for s in ("pending", "claimed", "done")},
            "measurements": self._measurements(campaign),
            "stations": stations,
        }

    def _measurements(self, campaign: int) -> int:
        table = self._run_table(campaign, "measurements")
        if table is None:
            return 0  # no station has committed anything yet
        return int(self._tx_rows(f"SELECT COUNT(*) FROM {table}", ())[0][0])

    def _station_sim_s(self, campaign: int) -> dict[str, float]:
        """Each station's simulated time on the campaign: its store sessions' ``sim_s``
        summed (a robot runs its slides one after another, so this is its busy time)."""
        table = self._run_table(campaign, "sessions")
        if table is None:
            return {}
        return {station: float(total) for station, total in self._tx_rows(
            f"SELECT q.station, SUM(s.sim_s) FROM {SCHEMA}.sessions q JOIN {table} s "
            "ON s.id = q.session WHERE q.campaign = %s GROUP BY q.station", (campaign,))}

    def _run_table(self, campaign: int, name: str) -> str | None:
        """A table of the campaign's store run, or None before its first session."""
        from labflow.storage.postgresql import schema_name

        table = f'"{schema_name(run_name(campaign))}".{name}'
        return table if self._tx_rows("SELECT to_regclass(%s)", (table,))[0][0] else None

    # --- stations ---------------------------------------------------------------------------

    def claim(self, campaign: int, station: str, lease_s: float) -> int | None:
        """The next slide for ``station`` (pending, or claimed by a station whose lease ran
        out), now leased to it for ``lease_s``; None when there is none left."""
        with self._tx() as run:
            rows = run(
                f"UPDATE {SCHEMA}.slides SET state = 'claimed', station = %s, claims = claims + 1,"
                " lease_until = now() + make_interval(secs => %s) "
                f"WHERE (campaign, slide) = (SELECT campaign, slide FROM {SCHEMA}.slides"
                "   WHERE campaign = %s AND (state = 'pending'"
                "     OR (state = 'claimed' AND lease_until < now()))"
                "   ORDER BY slide LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING slide",
                (station, lease_s, campaign))
            self._heartbeat(run, campaign, station, done=0)
        return int(rows[0][0]) if rows else None

    def renew(self, campaign: int, slide: int, station: str, lease_s: float) -> bool:
        """Extend ``station``'s lease on ``slide``; False if the slide is no longer its own."""
        with self._tx() as run:
            rows = run(f"UPDATE {SCHEMA}.slides SET lease_until = now() + "
                       "make_interval(secs => %s) WHERE campaign = %s AND slide = %s "
                       "AND station = %s AND state = 'claimed' RETURNING slide",
                       (lease_s, campaign, slide, station))
            self._heartbeat(run, campaign, station, done=0)
        return bool(rows)

    def finish(self, campaign: int, slide: int, station: str) -> bool:
        """Mark ``slide`` done by ``station``; False if its lease had passed to another."""
        with self._tx() as run:
            rows = run(f"UPDATE {SCHEMA}.slides SET state = 'done', lease_until = NULL "
                       "WHERE campaign = %s AND slide = %s AND station = %s "
                       "AND state = 'claimed' RETURNING slide", (campaign, slide, station))
            self._heartbeat(run, campaign, station, done=len(rows))
        return bool(rows)

    def record_session(self, campaign: int, session: int, slide: int, station: str) -> None:
        """``station`` runs ``slide`` as ``session`` of the campaign's store run."""
        with self._tx() as run:
            run(f"INSERT INTO {SCHEMA}.sessions VALUES (%s, %s, %s, %s)",
                (campaign, session, slide, station))

    def session_stations(self, campaign: int) -> dict[int, str]:
        """Each session of the campaign's store run and the station that ran it."""
        return {int(session): station for session, station in self._tx_rows(
            f"SELECT session, station FROM {SCHEMA}.sessions WHERE campaign = %s",
            (campaign,))}

    def left(self, campaign: int) -> int:
        """Slides of the campaign not done yet (pending, or claimed by a station)."""
        return int(self._tx_rows(f"SELECT COUNT(*) FROM {SCHEMA}.slides WHERE campaign = %s "
                                 "AND state != 'done'", (campaign,))[0][0])

    def _heartbeat(self, run: Execute, campaign: int, station: str, done: int) -> None:
        run(f"INSERT INTO {SCHEMA}.stations (campaign, name, heartbeat, slides_done) "
            "VALUES (%s, %s, now(), %s) ON CONFLICT (campaign, name) DO UPDATE SET "
            "heartbeat = now(), slides_done = stations.slides_done + excluded.slides_done",
            (campaign, station, done))

    def _tx_rows(self, sql: str, params: Any) -> list[tuple[Any, ...]]:
        with self._tx() as run:
            return run(sql, params)
