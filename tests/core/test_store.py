"""The run store keeps films with their regions and measurements with their arrays."""

from __future__ import annotations

import math

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame, PolygonRegion, Pose
from labflow.protocols import Film, Measurement
from labflow.store import Store


def _disc(n: int = 40, r: float = 15.0) -> np.ndarray:
    yy, xx = np.mgrid[:n, : n + 3]
    return (xx - 20) ** 2 + (yy - 19) ** 2 < r**2


def test_film_regions_survive_a_reopen(tmp_path):
    mask_region = MaskRegion(_disc(), PixelFrame((12.5, 30.25), 0.117))
    square = PolygonRegion(np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float))
    store = Store(tmp_path)
    store.record_films("slide-1", [
        Film("A1", mask_region, (14.8, 32.5), {"composition": 0.25}),
        Film("A2", square, (2.0, 2.0), {}),
    ])
    store.close()

    store = Store(tmp_path)
    films = dict((f.id, (b, f)) for b, f in store.film_objects())
    store.close()
    batch, a1 = films["A1"]
    assert batch == "slide-1" and a1.metadata == {"composition": 0.25}
    assert np.array_equal(a1.region.mask, mask_region.mask)
    assert a1.region.frame == mask_region.frame
    pts = np.array([[14.8, 32.5], [13.0, 31.0], [10.0, 30.0]])
    assert np.array_equal(a1.region.signed_distance(pts), mask_region.signed_distance(pts))
    assert np.array_equal(films["A2"][1].region.vertices, square.vertices)


def test_measurements_come_back_as_objects_with_their_arrays(tmp_path):
    store = Store(tmp_path)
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
