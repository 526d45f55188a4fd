"""Runs the recipe's analysers as films and slides complete, off the event loop.

A film is complete once every one of its planned targets has a committed measurement; its
analysis then runs in a worker thread while the robot moves on, and the result goes to the
sinks as a ``film_analysis`` event. Once every target of a batch (a slide) is done, the whole
batch is analysed (``slide_analysis``). Results are written to ``analysis.json`` in the run
directory at the end, with map arrays left out (``labflow report`` recomputes them).

An analyser is any object with ``analyse(films, measurements) -> dict``; one that also has
``analyse_film(film, measurements) -> dict`` is called per film. An analyser that raises is
logged and detached: analysis never stops a measurement.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labflow.protocols import AnalysesFilms, Event, Film, Measurement, Target

log = logging.getLogger("labflow.analysis")

ANALYSIS_FILE = "analysis.json"


class AnalysisHub:
    """Tracks which films and batches are complete and analyses them in the background."""

    def __init__(
        self,
        analysers: dict[str, Any],
        publish: Callable[[Event], None],
        now: Callable[[], float],
        load: Callable[[str], list[Measurement]],
    ) -> None:
        self.analysers = analysers
        self.detached: dict[str, str] = {}
        self._publish = publish
        self._now = now
        self._load = load  # a batch's committed measurements (from earlier sessions too)
        self._films: dict[str, dict[str, Film]] = defaultdict(dict)
        self._planned: dict[str, dict[str, set[int]]] = {}
        self._measured: dict[str, dict[str, dict[int, Measurement]]] = defaultdict(
            lambda: defaultdict(dict)
        )
        self._done_films: set[tuple[str, str]] = set()
        self._tasks: set[asyncio.Task] = set()
        self._film_tasks: dict[str, list[asyncio.Task]] = defaultdict(list)
        self.results: dict[str, dict[str, Any]] = {}

    # -- what the engine tells it --

    def films(self, batch: str, films: Sequence[Film]) -> None:
        self._films[batch].update({f.id: f for f in films})

    def targets(self, batch: str, targets: Sequence[Target]) -> None:
        """The batch's plan; measurements already committed (a resumed run) count as done."""
        if not self.analysers:
            return
        planned: dict[str, set[int]] = defaultdict(set)
        for t in targets:
            planned[t.film].add(t.index)
        self._planned[batch] = planned
        for m in self._load(batch):
            self._measured[batch][m.film][m.pose_index] = m
        for film in planned:
            self._check_film(batch, film)

    def extend(self, batch: str, targets: Sequence[Target]) -> None:
        """Targets added to a batch's plan (a contact policy's extra contacts): their film is
        complete again only once they are measured too, and so is the slide."""
        if not self.analysers or batch not in self._planned:
            return
        for t in targets:
            self._planned[batch].setdefault(t.film, set()).add(t.index)
            self._done_films.discard((batch, t.film))

    def measured(self, batch: str, m: Measurement) -> None:
        if not self.analysers or batch not in self._planned:
            return
        self._measured[batch][m.film][m.pose_index] = m
        self._check_film(batch, m.film)

    async def drain(self) -> None:
        """Wait for every analysis under way."""
        while self._tasks:
            await asyncio.gather(*list(self._tasks), return_exceptions=True)

    def flagged_films(self) -> int:
        """Films that any analyser flagged (its result's ``films`` rows with ``flagged``)."""
        flagged = {
            (batch, row.get("film"))
            for batch, by_analyser in self.results.items()
            for result in by_analyser.values()
            for row in (result.get("films") or [] if isinstance(result, dict) else [])
            if isinstance(row, dict) and row.get("flagged")
        }
        return len(flagged)

    def write(self, run_dir: Path) -> None:
        if self.results:
            text = json.dumps(self.results, indent=1, allow_nan=False)
            (run_dir / ANALYSIS_FILE).write_text(text)

    # -- scheduling --

    def _check_film(self, batch: str, film: str) -> None:
        want = self._planned[batch].get(film)
        have = self._measured[batch].get(film, {})
        if not want or (batch, film) in self._done_films or not want <= have.keys():
            return
        self._done_films.add((batch, film))
        region_film = self._films[batch].get(film)
        if region_film is not None:
            ms = [have[i] for i in sorted(want)]
            task = self._spawn(self._film(batch, region_film, ms))
            self._film_tasks[batch].append(task)
        if all((batch, f) in self._done_films for f in self._planned[batch]):
            self._spawn(self._slide(batch, list(self._film_tasks.pop(batch, []))))

    def _spawn(self, coro: Any) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _film(self, batch: str, film: Film, ms: list[Measurement]) -> None:
        if len(ms) < len(self._planned[batch].get(film.id, ())):
            return  # targets were added before it started: it runs again once they are done
        for name, analyser in list(self.analysers.items()):
            if not isinstance(analyser, AnalysesFilms) or name in self.detached:
                continue
            result = await self._call(name, analyser.analyse_film, film, ms)
            if result is not None:
                data = {**result, "batch": batch, "film": film.id, "analyser": name}
                self._publish(Event("film_analysis", data, self._now()))

    async def _slide(self, batch: str, film_tasks: list[asyncio.Task]) -> None:
        await asyncio.gather(*film_tasks, return_exceptions=True)  # film events go first
        if not all((batch, f) in self._done_films for f in self._planned.get(batch, {})):
            return  # targets were added meanwhile: the slide completes again later
        films = [f for f in self._films[batch].values() if f.id in self._planned[batch]]
        ms = [m for per in self._measured[batch].values() for m in per.values()]
        for name, analyser in list(self.analysers.items()):
            if name in self.detached:
                continue
            result = await self._call(name, analyser.analyse, films, ms)
            if result is not None:
                self.results.setdefault(batch, {})[name] = _jsonable(result)  # maps dropped
                data = {**result, "batch": batch, "analyser": name}
                self._publish(Event("slide_analysis", data, self._now()))
        # The slide is analysed: drop what was kept for it, so a campaign stays flat.
        self._films.pop(batch, None)
        self._measured.pop(batch, None)

    async def _call(self, name: str, fn: Callable[..., dict], *args: Any) -> dict | None:
        try:
            return await asyncio.to_thread(fn, *args)
        except Exception as exc:
            log.warning("analyser %s failed and is detached: %s", name, exc)
            self.detached[name] = f"{type(exc).__name__}: {exc}"
            return None


def _jsonable(value: Any) -> Any:
    """Results for analysis.json: arrays dropped (maps are recomputed), NaN as null."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items() if not isinstance(v, np.ndarray)}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
