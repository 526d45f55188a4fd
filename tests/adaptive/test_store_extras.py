"""The store keeps a contact policy's extra targets and decisions, on both backends."""

from __future__ import annotations

import pytest

from labflow.geometry import Pose
from labflow.protocols import Measurement, Target, Unplaced
from labflow.store import Store


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, tmp_path):
    url = None
    if request.param == "postgresql":
        pytest.importorskip("psycopg")
        url = request.getfixturevalue("postgresql").new_database()
    s = Store(tmp_path / "run", url=url)
    yield s
    s.close()


def test_extras_take_the_films_next_indices_and_a_decision_is_kept_once(store):
    planned = [Target("A1", 0, Pose(1, 1, 0)), Target("A2", 0, Pose(11, 1, 0)),
               Target("A1", 1, Pose(1, 3, 0))]
    store.record_targets("0", planned, [Unplaced("A1", (2,), "no room on film")])
    added = store.append_targets("0", "A1", [Pose(1, 5, 0), Pose(1, 7, 0)])
    # After every index the film has, the unplaced one included.
    assert added == [Target("A1", 3, Pose(1, 5, 0)), Target("A1", 4, Pose(1, 7, 0))]
    assert store.append_targets("0", "A2", []) == []
    assert store.extra_targets("0") == {"A1": [3, 4], "A2": []}
    assert store.extra_targets("1") == {}
    # A second decision on a decided film keeps the first (a resumed run asks no more).
    assert store.append_targets("0", "A1", [Pose(9, 9, 0)]) == added
    assert store.targets("0") == planned + added  # planned first, extras after
    c = store.counts()
    assert (c["planned"], c["extra_contacts"], c["unplaced"], c["pending"]) == (6, 2, 1, 5)
    store.record("0", Measurement("A1", 3, Pose(1, 5, 0), "measured", True))
    store.record("0", Measurement("A1", 0, Pose(1, 1, 0), "measured", True))
    marked = {(r["film"], r["pose"]): r["adaptive"] for r in store.measurements()}
    assert marked == {("A1", 3): True, ("A1", 0): False}
    assert [m.adaptive for m in store.measurement_objects("0")] == [True, False]
