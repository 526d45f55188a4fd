"""Films to the recipe's drop-cast layout: names and compositions, never guessed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import PolygonRegion
from labflow.protocols import Film
from labflow.recipe import GridSpec, LayoutSpec, LinspaceSpec
from labflow_vision.layout import assign

GRID = GridSpec(rows=5, cols=7, pitch_mm=10.0, origin_mm=(30.0, 25.0))
LAYOUT = LayoutSpec(grid=GRID, metadata={"composition": LinspaceSpec(linspace=(0.0, 1.0))})


def _film(i: int, x: float, y: float) -> Film:
    ring = np.column_stack([x + 3 * np.cos(np.linspace(0, 6.28, 24)),
                            y + 3 * np.sin(np.linspace(0, 6.28, 24))])
    return Film(f"seg{i}", PolygonRegion(ring), (x, y), {"label": i})


def _films_on(grid: GridSpec, skip=(), shift=(0.0, 0.0), turn_deg=0.0, scatter=0.3, seed=0):
    """Films where a slide put down with a shift and a turn would have them."""
    rng = np.random.default_rng(seed)
    c = math.radians(turn_deg)
    rot = np.array([[math.cos(c), -math.sin(c)], [math.sin(c), math.cos(c)]])
    centre = np.array(grid.origin_mm) + 0.5 * grid.pitch_mm * np.array([grid.cols - 1,
                                                                          grid.rows - 1])
    films, truth = [], []
    for r in range(grid.rows):
        for col in range(grid.cols):
            if (r, col) in skip:
                continue
            nominal = np.array(grid.origin_mm) + grid.pitch_mm * np.array([col, r])
            xy = centre + rot @ (nominal - centre) + shift + rng.normal(0, scatter, 2)
            films.append(_film(len(films) + 1, *xy))
            truth.append(f"{chr(65 + r)}{col + 1}")
    order = rng.permutation(len(films))  # segmenters find films in any order
    return [films[i] for i in order], [truth[i] for i in order]


@pytest.mark.parametrize("shift, turn", [((0, 0), 0), ((3.2, -2.5), 0), ((1.5, 2), 1.5)])
def test_every_film_gets_its_position_and_composition(shift, turn):
    films, truth = _films_on(GRID, shift=shift, turn_deg=turn)
    out = assign(films, LAYOUT.positions(), GRID)
    assert not out.unassigned and not out.missing
    named = {f.metadata["segment"]: f.id for f in out.films}
    assert [named[f.id] for f in films] == truth
    a1 = next(f for f in out.films if f.id == "A1")
    e7 = next(f for f in out.films if f.id == "E7")
    assert a1.metadata["composition"] == 0.0 and e7.metadata["composition"] == 1.0
    assert (a1.metadata["row"], a1.metadata["col"]) == (0, 0)
    assert [f.id for f in out.films] == [s.id for s in LAYOUT.positions()]  # layout order
    assert np.hypot(*np.subtract(out.shift_mm, shift)) < 1.0
    assert out.rotation_deg == pytest.approx(turn, abs=0.3)


def test_missing_drops_are_tolerated_and_listed():
    gaps = {(0, 0), (2, 3), (4, 6), (1, 1), (3, 5)}
    films, truth = _films_on(GRID, skip=gaps, shift=(2.0, 1.0))
    out = assign(films, LAYOUT.positions(), GRID)
    assert not out.unassigned
    assert sorted(out.missing) == sorted(f"{chr(65 + r)}{c + 1}" for r, c in gaps)
    named = {f.metadata["segment"]: f.id for f in out.films}
    assert [named[f.id] for f in films] == truth


def test_films_that_fit_no_position_unambiguously_are_reported_not_named():
    films, _ = _films_on(GRID, skip={(2, 2)})
    halfway = _film(90, 30 + 10 * 3.5, 25 + 10 * 1.0)  # halfway from B4 to B5
    stray = _film(91, 30 + 10 * 2, 25 + 10 * 2.45)  # far from C3 and from D3
    satellite = _film(92, 30 + 10 * 6 + 1.5, 25 + 10 * 4 + 1.0)  # on E7 with its film
    out = assign(films + [halfway, stray, satellite], LAYOUT.positions(), GRID)
    why = {f.id: reason for f, reason in out.unassigned}
    assert "no drop position within 3.00 mm (nearest B" in why["seg90"]
    assert "no drop position within 3.00 mm" in why["seg91"]
    assert "shares position E7" in why["seg92"]
    e7_film = next(f for f in films if np.hypot(f.centroid[0] - 90, f.centroid[1] - 65) < 2)
    assert e7_film.id in why  # both on E7 are set aside: neither is guessed
    assert "E7" in out.missing and "C3" in out.missing
    assert all("composition" not in f.metadata for f, _ in out.unassigned)


def test_a_layout_without_a_grid_assigns_nothing():
    films, _ = _films_on(GRID)
    out = assign(films, [], None)
    assert not out.films and len(out.unassigned) == len(films)


def test_with_a_wide_gate_a_film_between_two_drops_is_still_not_guessed():
    films, _ = _films_on(GRID, skip={(1, 3), (1, 4)})
    near_middle = _film(90, 30 + 10 * 3.45, 25 + 10 * 1.0)
    out = assign(films + [near_middle], LAYOUT.positions(), GRID, gate=0.48)
    why = {f.id: reason for f, reason in out.unassigned}
    assert "between B4 and B5" in why["seg90"]
