"""The run store keeps films with their regions and measurements with their arrays."""

from __future__ import annotations

import math
import sqlite3
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from labflow.geometry import MaskRegion, PixelFrame, PolygonRegion, Pose
from labflow.migrations import migrations
from labflow.protocols import Film, Measurement, Target
from labflow.store import Store, StoreError


@pytest.fixture(params=["sqlite", "postgresql"])
def open_store(request) -> Callable[[Path], Store]:
    """``open_store(run_dir)``: the run's store, on SQLite or on one fresh PostgreSQL database."""
    if request.param == "sqlite":
        return Store
    url = request.getfixturevalue("postgresql").new_database()
    return lambda run_dir: Store(run_dir, url=url)


def _disc(n: int = 40, r: float = 15.0) -> np.ndarray:
    yy, xx = np.mgrid[:n, : n + 3]
    return (xx - 20) ** 2 + (yy - 19) ** 2 < r**2


def test_film_regions_survive_a_reopen(tmp_path, open_store):
    mask_region = MaskRegion(_disc(), PixelFrame((12.5, 30.25), 0.117))
    square = PolygonRegion(np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float))
    store = open_store(tmp_path)
    store.record_films("slide-1", [
        Film("A1", mask_region, (14.8, 32.5), {"composition": 0.25}),
        Film("A2", square, (2.0, 2.0), {}),
    ])
    store.close()

    store = open_store(tmp_path)
    films = dict((f.id, (b, f)) for b, f in store.film_objects())
    store.close()
    batch, a1 = films["A1"]
    assert batch == "slide-1" and a1.metadata == {"composition": 0.25}
    assert np.array_equal(a1.region.mask, mask_region.mask)
    assert a1.region.frame == mask_region.frame
    pts = np.array([[14.8, 32.5], [13.0, 31.0], [10.0, 30.0]])
    assert np.array_equal(a1.region.signed_distance(pts), mask_region.signed_distance(pts))
    assert np.array_equal(films["A2"][1].region.vertices, square.vertices)


def test_measurements_come_back_as_objects_with_their_arrays(tmp_path, open_store):
    store = open_store(tmp_path)
    v = np.linspace(-40, 40, 40)
    store.record("slide-1", Measurement(
        "A1", 0, Pose(10.0, 20.0, 12.5), "measured", True, fields={"g_ph_S": 2.5e-9},
        arrays={"voltage": v}, t_sim=3.0,
    ))
    store.record("slide-1", Measurement(
        "A1", 1, Pose(11.0, 20.0, 0.0), "flagged", True, "open circuit",
        fields={"g_ph_S": float("nan")},
    ))
    store.record("slide-2", Measurement("B1", 0, Pose(0.0, 0.0, 0.0), "skipped", False, "no fit"))
    got = store.measurement_objects("slide-1")
    store.close()
    assert [(m.film, m.pose_index, m.status) for m in got] == [("A1", 0, "measured"),
                                                               ("A1", 1, "flagged")]
    assert got[0].pose == Pose(10.0, 20.0, 12.5) and got[0].fields["g_ph_S"] == 2.5e-9
    assert np.array_equal(got[0].arrays["voltage"], v) and got[0].t_sim == 3.0
    # NaN is not JSON: a missing value comes back as None, never as a number.
    value = got[1].fields["g_ph_S"]
    assert value is None or math.isnan(value)
    assert got[1].reason == "open circuit"


def _pose(film: str, i: int, status: str = "measured") -> Measurement:
    return Measurement(film, i, Pose(1.0 + i, 2.0, 0.0), status, status == "measured",
                       fields={"g": 0.5 * i}, arrays={"v": np.arange(3.0) + i})


def test_a_pose_is_kept_once_and_a_refused_one_leaves_nothing_behind(tmp_path, open_store):
    store = open_store(tmp_path)
    store.record("s", _pose("A1", 0))
    # The database itself refuses a second row for one pose: a rerun can never double it.
    with pytest.raises(Exception, match="(?i)unique"):
        store.record("s", _pose("A1", 0))
    rows = list(store.measurements(with_arrays=True))
    assert len(rows) == 1 and np.array_equal(rows[0]["arrays"]["v"], np.arange(3.0))
    assert store.counts()["measurements"] == 1
    store.close()


def test_a_reopened_store_resumes_where_it_stopped(tmp_path, open_store):
    store = open_store(tmp_path)
    store.set_meta(recipe_hash="abc", seed=4)
    first = store.begin_session()
    planned = [_pose(f, i) for f in ("A1", "A2") for i in range(2)]
    from labflow.protocols import Target
    targets = [Target(m.film, m.pose_index, m.pose) for m in planned]
    assert store.record_targets("s", targets) == targets
    store.record("s", planned[0])
    store.record("s", _pose("A1", 1, "skipped"))
    store.end_session(2.0, 30.0, "stopped")
    store.close()

    store = open_store(tmp_path)  # as --resume opens it: same plan, same done set
    assert store.meta("recipe_hash") == "abc" and store.meta("seed") == 4
    assert store.last_outcome() == "stopped"
    assert store.record_targets("s", list(reversed(targets))) == targets  # never a re-plan
    assert store.done("s") == {("A1", 0), ("A1", 1)}
    assert store.begin_session() == first + 1
    store.end_session(1.0, 10.0, "finished")
    assert store.totals() == (3.0, 40.0)
    assert store.reasons() == {"skipped: no reason given": 1}
    # Four asked for: one measured, one skipped before touchdown, two not reached yet.
    assert store.counts() == {"planned": 4, "measurements": 1, "valid": 1, "films": 0,
                              "skipped": 1, "unplaced": 0, "pending": 2,
                              "flagged_contacts": 0, "failed": 0, "extra_contacts": 0}
    store.close()


def test_a_store_newer_than_this_labflow_is_refused_in_one_line(tmp_path):
    Store(tmp_path).close()
    db = sqlite3.connect(tmp_path / "store.sqlite")
    applied = len(migrations("sqlite"))
    assert db.execute("PRAGMA user_version").fetchone() == (applied,)  # migrations applied
    db.execute("PRAGMA user_version = 99")
    db.close()
    with pytest.raises(StoreError, match="schema is version 99, newer than this labflow") as e:
        Store(tmp_path)
    assert "\n" not in str(e.value)


def test_an_existing_store_from_before_migrations_opens_and_is_upgraded(tmp_path):
    """A store made before versioned migrations (user_version 0, the tables of 0001) keeps
    what it holds, and its targets, which had no status then, read back as planned."""
    db = sqlite3.connect(tmp_path / "store.sqlite")
    db.executescript(migrations("sqlite")[0].sql)
    db.execute("INSERT INTO meta VALUES ('name', '\"old\"')")
    db.execute("INSERT INTO targets VALUES ('b', 0, 'A1', 0, 1.0, 2.0, 3.0)")
    db.commit()
    db.close()
    store = Store(tmp_path)
    assert store.meta("name") == "old"
    assert store.targets("b") == [Target("A1", 0, Pose(1.0, 2.0, 3.0))]
    assert store.counts()["planned"] == 1
    store.close()
