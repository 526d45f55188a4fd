"""The engine's public hook for a subclass (a lab's station): ``session_begun``."""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

from labflow import clock as clocks
from labflow import recipe as recipes
from labflow.engine import Engine, State, compile_recipe

DEMO = Path(__file__).resolve().parents[2] / "recipes" / "demo.yaml"


class Recording(Engine):
    def __init__(self, *args, stop: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.stop, self.seen = stop, []

    def session_begun(self, session: int) -> None:
        self.seen.append((session, self.store.session, getattr(self, "info", None)))
        if self.stop:
            self.stop_now()


def _run(run_dir: Path, **kwargs) -> tuple:
    clock = clocks.SimClock(math.inf)
    engine = Recording(compile_recipe(recipes.load_checked(DEMO)), run_dir, clock, **kwargs)
    return clock.run(engine.run), engine


def test_the_hook_gets_the_stores_session_before_anything_opens(tmp_path):
    outcome, engine = _run(tmp_path / "run")
    assert outcome.state is State.FINISHED
    ((session, current, info),) = engine.seen
    assert session == current and info is None  # before _start made the run's info
    db = sqlite3.connect(tmp_path / "run" / "store.sqlite")
    try:  # every measurement is the session the hook was told of
        assert db.execute("SELECT DISTINCT session FROM measurements").fetchall() == [(session,)]
    finally:
        db.close()


def test_a_stop_from_the_hook_stops_the_run_before_it_measures(tmp_path):
    outcome, engine = _run(tmp_path / "run", stop=True)
    assert outcome.state is State.STOPPED and outcome.summary["measurements"] == 0
