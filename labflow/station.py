"""``labflow station``: one station of a lab, measuring a campaign's slides from the queue.

A station claims a slide, holds its lease with a renewal thread while it works, runs the
campaign's recipe for that one slide and marks it done, until the queue is empty. The run for
one slide is the campaign recipe limited in memory to that slide (the ``capture`` stage takes
one frame, numbered as the slide), resumed in the shared store run ``campaign-ID``: the slide's
batch is named after the slide, so a station that reclaims a slide continues it from the
store and skips the poses already measured, as any ``--resume`` does.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import socket
import sys
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from labflow import clock as clocks
from labflow import recipe as recipes
from labflow.campaigns import Queue, run_name
from labflow.engine import Engine, State, compile_recipe
from labflow.errors import UsageError
from labflow.runner import EXIT_STOPPED, apply_store, run_with_signals, write_summary

log = logging.getLogger("labflow.station")

LEASE_ENV = "LABFLOW_LEASE_S"  # the lease, in wall seconds (tests make it short)
DEFAULT_LEASE_S = 60.0


def station_seed(name: str) -> int:
    """A station's own random stream, the same for a name on every start."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def for_slide(loaded: recipes.LoadedRecipe, slide: int, station: str) -> None:
    """Limit the campaign recipe to ``slide``, in memory (the hash holds).

    The capture stage takes one frame, batch ``slide``; a simulated lab generates the slide
    that the campaign's slide number gives (seed + slide - 1, as a one-robot campaign's
    sim-lab presents them in turn) and is the station's own robot: its bench errors and its
    faults come from the station's seed, so N stations are N robots.
    """
    r = loaded.recipe
    if not any(s.stage == "capture" for s in r.pipeline):
        raise UsageError(f"{loaded.source}: a station measures a campaign slide by slide, "
                         "which needs a capture stage in the pipeline")
    pipeline = [s.model_copy(update={"params": {**s.params, "count": 1, "first": slide}})
                if s.stage == "capture" else s for s in r.pipeline]
    devices = {}
    for name, spec in r.devices.items():
        if spec.plugin == "sim-lab":
            params: dict[str, Any] = dict(spec.params)
            params["seed"] = int(params.get("seed") or 0) + slide - 1
            params["bench_seed"] = station_seed(station)
            params["faults"] = {**params.get("faults", {}), "seed": station_seed(station)}
            spec = spec.model_copy(update={"params": params})
        devices[name] = spec
    loaded.recipe = r.model_copy(update={"pipeline": pipeline, "devices": devices})


class Lease:
    """Renews a slide's lease from a thread of its own (its own connection) while it works;
    if the slide passes to another station, calls ``on_lost`` (from that thread)."""

    def __init__(self, url: str, campaign: int, slide: int, station: str, lease_s: float):
        self.args = (campaign, slide, station, lease_s)
        self.url, self.lost = url, False
        self.on_lost: Callable[[], object] = lambda: None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, daemon=True, name="lease")

    def __enter__(self) -> Lease:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _renew(self) -> None:
        queue = Queue(self.url)
        try:
            while not self._stop.wait(self.args[3] / 3):
                try:
                    mine = queue.renew(*self.args)
                except Exception as exc:  # the database away a moment: try again next time
                    log.warning("slide %s: cannot renew the lease: %s", self.args[1], exc)
                    continue
                if not mine:
                    self.lost = True
                    log.warning("slide %s: the lease passed to another station", self.args[1])
                    self.on_lost()
                    return
        finally:
            queue.close()


class StationEngine(Engine):
    """The engine, telling the queue which station runs its store session before it measures,
    and stopping (safely) from the lease's thread if the slide passes to another station."""

    def __init__(self, *args: Any, on_session: Callable[[int], None], lease: Lease,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.on_session, self.lease = on_session, lease

    def session_begun(self, session: int) -> None:
        self.on_session(session)
        loop = asyncio.get_running_loop()
        self.lease.on_lost = lambda: loop.call_soon_threadsafe(self.stop_now)
        if self.lease.lost:
            self.stop_now()


def lease_seconds() -> float:
    text = os.environ.get(LEASE_ENV, str(DEFAULT_LEASE_S))
    try:
        lease_s = float(text)
    except ValueError:
        lease_s = 0.0
    if not lease_s > 0:
        raise UsageError(f"{LEASE_ENV} must be a positive number of seconds, not {text!r}")
    return lease_s


def main(args: argparse.Namespace) -> int:
    loaded = recipes.load_checked(args.recipe)
    name = args.name or f"{socket.gethostname()}-{os.getpid()}"
    lease_s = lease_seconds()
    for_slide(loaded, 1, name)  # a recipe it cannot limit to a slide is refused before a claim
    queue = Queue(args.db)
    try:
        campaign = args.campaign if args.campaign is not None else queue.latest_open()
        info = queue.campaign(campaign)
        if info["recipe_hash"] != loaded.hash:
            raise UsageError(f"{args.recipe} is not the recipe of campaign {campaign} "
                             f"({info['name']}); start the station with that recipe")
        while True:
            slide = queue.claim(campaign, name, lease_s)
            if slide is None:
                if not queue.left(campaign):
                    break
                # Another station holds the last slides: wait, in case its lease runs out.
                time.sleep(min(lease_s / 3, 5.0))
                continue
            with Lease(args.db, campaign, slide, name, lease_s) as lease:
                state = run_slide(args, campaign, slide, name, queue, lease)
            # Still ours? (A stop or failure may come before the renewal thread noticed.)
            mine = not lease.lost and queue.renew(campaign, slide, name, lease_s)
            if not mine or (state is State.FINISHED and not queue.finish(campaign, slide, name)):
                print(f"station {name}: slide {slide} passed to another station")
                continue
            if state is not State.FINISHED:
                print(f"station {name}: slide {slide} {state.value}; it goes back to the queue "
                      "once its lease runs out")
                return EXIT_STOPPED if state is State.STOPPED else 1
            print(f"station {name}: slide {slide} done")
    finally:
        queue.close()
    print(f"station {name}: campaign {campaign} has no slide left")
    return 0


def run_slide(args: argparse.Namespace, campaign: int, slide: int, station: str,
              queue: Queue, lease: Lease) -> State:
    """Run the campaign recipe for one slide into the shared store run; its final state."""
    loaded = recipes.load_checked(args.recipe)
    apply_store(loaded, args.db)
    for_slide(loaded, slide, station)
    spec = loaded.recipe.clock
    scale = (args.time_scale or spec.time_scale) if spec.simulated else None
    clock = clocks.make(spec.simulated, scale)
    run_dir = Path(args.out or loaded.recipe.output.dir) / station / run_name(campaign)
    run_dir.mkdir(parents=True, exist_ok=True)
    engine = StationEngine(compile_recipe(loaded), run_dir, clock, resume=True, shared=True,
                           on_session=lambda n: queue.record_session(campaign, n, slide, station),
                           lease=lease)
    # SIGINT and SIGTERM stop at once, safely, as for `labflow run` without a terminal.
    outcome = clock.run(lambda: run_with_signals(engine, False))
    write_summary(run_dir, outcome.summary)
    if outcome.error:
        print(f"labflow: slide {slide}: {outcome.error}", file=sys.stderr)
    return outcome.state


def export_campaign(url: str, campaign: int, out: str) -> int:
    """The campaign's measurements as CSV, as ``labflow export`` writes a run, with the
    ``station`` that measured each one and its ``slide`` first; returns how many."""
    import csv
    import tempfile

    from labflow.store import open_existing

    queue = Queue(url)
    try:
        queue.campaign(campaign)  # one line if there is no such campaign
        stations = queue.session_stations(campaign)
    finally:
        queue.close()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / run_name(campaign)
        run_dir.mkdir()
        store = open_existing(run_dir, url)
        try:
            plain = Path(tmp) / "run.csv"
            store.export_csv(plain)
        finally:
            store.close()
        with open(plain, newline="") as src, open(out, "w", newline="") as dst:
            rows = csv.reader(src)
            header = next(rows)
            batch, session = header.index("batch"), header.index("session")
            w = csv.writer(dst)
            w.writerow(["station", "slide", *header])
            n = 0
            for row in rows:
                w.writerow([stations.get(int(row[session]), ""), row[batch], *row])
                n += 1
    return n
