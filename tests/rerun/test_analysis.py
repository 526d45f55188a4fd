"""Analysis events become maps under the slide, medians on the trend and the slide's trend line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import PixelFrame, PolygonRegion, Pose
from labflow.protocols import Event, Film, Image, Measurement, Target
from labflow_rerun.colour import colourise
from labflow_rerun.sink import RerunSink

SQUARE = PolygonRegion(np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float))


def film_map(low_corner: bool = False) -> dict:
    """A 6x8 map on a 0.5 mm grid, NaN outside a disc; optionally one low quarter (a defect)."""
    yy, xx = np.mgrid[0:6, 0:8]
    values = np.full((6, 8), 2e-6, np.float32)
    values[(yy - 2.5) ** 2 + (xx - 3.5) ** 2 > 9] = np.nan
    if low_corner:
        values[:3, :4] = np.where(np.isnan(values[:3, :4]), np.nan, 0.4e-6)
    return {"values": values, "origin_mm": (10.0, 20.0), "mm_per_px": 0.5}


def analysis(film: str, median: float, comp: float, flagged: bool = False, **extra) -> Event:
    data = {
        "batch": "0",
        "film": film,
        "analyser": "gaussian",
        "median": median,
        "spread": 0.1 * median,
        "flagged": flagged,
        "flag_reason": "low region" if flagged else None,
        "n": 3,
        "values": [median] * 3,
        "metadata": {"composition": comp},
        **extra,
    }
    return Event("film_analysis", data, t_sim=100.0)


def sink_for(run, **params) -> RerunSink:
    return RerunSink(run, x_array="voltage", trend_key="composition", **params)


def test_a_film_map_is_an_image_placed_in_the_robot_frame_with_nan_transparent(probe_run, read_rrd):
    sink = sink_for(probe_run)
    grid = film_map(low_corner=True)
    sink.handle(analysis("A1", 2e-6, 0.3, flagged=True, map=grid))
    sink.close()
    entity = read_rrd(probe_run.run_dir / "run.rrd")["/slide/0/maps/A1"]

    fmt = entity["Image:format"][0][0]
    assert (fmt["width"], fmt["height"]) == (8, 6)
    rgba = np.array(entity["Image:buffer"][0][0], np.uint8).reshape(6, 8, 4)
    outside = np.isnan(grid["values"])
    assert (rgba[outside, 3] == 0).all() and (rgba[~outside, 3] == 255).all()
    # the low quarter is drawn darker than the rest of the film
    brightness = rgba[..., :3].astype(float).sum(axis=-1)
    low = np.zeros_like(outside)
    low[:3, :4] = True
    assert brightness[low & ~outside].max() < brightness[~low & ~outside].min()
    # pixel (0, 0)'s centre lands on origin_mm: its corner is half a pixel before it
    assert entity["Transform3D:translation"][0][0] == pytest.approx([9.75, 19.75, 0.0])
    assert entity["Transform3D:scale"][0][0] == pytest.approx([0.5, 0.5, 0.5])


def test_analysed_medians_go_on_the_trend_and_flagged_films_are_marked(probe_run, read_rrd):
    sink = sink_for(probe_run)
    sink.handle(analysis("A1", 1e-6, 0.2))
    sink.handle(analysis("A2", 4e-6, 0.8, flagged=True))
    sink.handle(analysis("A3", -1e-9, 0.5))  # no log of a negative value: not plotted
    sink.close()
    rows = read_rrd(probe_run.run_dir / "run.rrd")
    a1 = rows["/trend/0/medians/A1"]
    a2 = rows["/trend/0/medians/A2"]
    assert a1["Points2D:positions"][-1] == [pytest.approx([0.2, -6.0])]
    assert a2["Points2D:positions"][-1] == [pytest.approx([0.8, math.log10(4e-6)])]
    assert a2["Points2D:labels"][-1] == ["A2: low region"]
    assert a1["Points2D:colors"][-1] != a2["Points2D:colors"][-1]
    assert "/trend/0/medians/A3" not in rows
    assert [t.total_seconds() for t in a1["sim_time"]] == [100.0]


def test_an_analysis_median_replaces_the_running_median_of_the_measurements(probe_run, read_rrd):
    sink = sink_for(probe_run)
    sink.handle(
        Event("films", {"batch": "0", "films": [Film("A1", SQUARE, (2, 2), {"composition": 0.4})]})
    )
    for i, g in enumerate((1e-6, 2e-6, 8e-6)):
        m = Measurement("A1", i, Pose(2, 2, 10), "measured", True, fields={"g_ph_S": g})
        sink.handle(Event("measurement", {"batch": "0", "measurement": m}, t_sim=float(i)))
    sink.handle(analysis("A1", 3e-6, 0.4))
    sink.close()
    medians = read_rrd(probe_run.run_dir / "run.rrd")["/trend/0/medians/A1"]
    columns = (medians["sim_time"], medians["Points2D:positions"], medians["measurement"])
    rows = sorted(zip(*columns, strict=True))
    ys = [pos[0][1] for _, pos, _ in rows]
    # the running median is taken over the plotted (log10) values
    running = [-6.0, np.median(np.log10([1e-6, 2e-6])), math.log10(2e-6)]
    assert ys == pytest.approx([*running, math.log10(3e-6)])
    assert [m for *_, m in rows][:3] == [0, 1, 2]  # the measurement index timeline


def test_the_slide_trend_is_a_line_through_the_medians_in_composition_order(probe_run, read_rrd):
    sink = sink_for(probe_run)
    points = [[0.9, 1e-5, "C3"], [0.1, 1e-7, "A1"], [0.5, 1e-6, "B2"]]
    trend = {"key": "composition", "points": points, "spearman": 1.0}
    sink.handle(Event("slide_analysis", {"batch": "0", "trend": trend}, t_sim=5.0))
    sink.close()
    line = read_rrd(probe_run.run_dir / "run.rrd")["/trend/0/line"]
    strip = line["LineStrips2D:strips"][0][0]
    assert strip == [pytest.approx(p) for p in ([0.1, -7], [0.5, -6], [0.9, -5])]
    assert line["LineStrips2D:labels"][0] == ["slide 0: Spearman 1.00"]


def test_photocurrent_is_drawn_as_the_difference_of_lit_and_dark(probe_run, read_rrd):
    sink = sink_for(probe_run, differences={"i_photo": ("i_light", "i_dark")})
    v = np.linspace(-40, 40, 40)
    arrays = {"voltage": v, "i_dark": 1e-9 * v, "i_light": 5e-9 * v}
    m = Measurement(
        "A1", 0, Pose(2, 2, 10), "measured", True, fields={"g_ph_S": 1e-7}, arrays=arrays
    )
    sink.handle(Event("measurement", {"batch": "0", "measurement": m}))
    sink.close()
    rows = read_rrd(probe_run.run_dir / "run.rrd")
    photo = rows["/curves/i_photo/0/A1/0"]
    assert np.concatenate(photo["Scalars:scalars"]) == pytest.approx(4e-9 * v)
    assert photo["voltage (mV)"] == np.round(v * 1000).astype(int).tolist()
    assert {"/curves/i_dark/0/A1/0", "/curves/i_light/0/A1/0"} <= set(rows)


def test_the_colour_map_runs_dark_to_bright_and_clips():
    rgba = colourise(np.array([0.0, 0.5, 1.0, 2.0, np.nan]), 0.0, 1.0)
    brightness = rgba[:, :3].astype(int).sum(axis=1)
    assert brightness[0] < brightness[1] < brightness[2] == brightness[3]
    assert rgba[:4, 3].tolist() == [255] * 4 and rgba[4, 3] == 0
    with pytest.raises(ValueError):
        colourise(np.zeros(2), 1.0, 1.0)


# rerun-sdk deprecates recursive clears (with a DeprecationWarning): a slide is cleared entity
# by entity, and no warning is an error here
@pytest.mark.filterwarnings("error::DeprecationWarning")
def test_the_slide_view_shows_the_slide_being_measured_and_clears_the_last_one(
    probe_run, read_rrd, read_clears
):
    sink = sink_for(probe_run)

    def measure(batch: str, film: str, i: int) -> None:
        m = Measurement(film, i, Pose(2, 2, 10), "measured", True, fields={"g_ph_S": 1e-7})
        sink.handle(Event("measurement", {"batch": batch, "measurement": m}, t_sim=float(i)))

    def films(batch: str, film: str) -> None:
        sink.handle(Event("films", {"batch": batch, "films": [Film(film, SQUARE, (2, 2))]}))

    def plan(batch: str, film: str) -> None:
        targets = [Target(film, 0, Pose(2, 2, 10)), Target(film, 1, Pose(2, 3, 10))]
        sink.handle(Event("plan", {"batch": batch, "targets": targets}))

    films("0", "A1")
    plan("0", "A1")
    measure("0", "A1", 0)
    films("1", "A1")  # the next slide, segmented while this one is measured: held
    measure("0", "A1", 1)
    sink.handle(analysis("A1", 1e-7, 0.3, map=film_map()))  # slide 0's map, still on the stage
    plan("1", "A1")  # slide 1 on the stage: slide 0 is cleared
    sink.handle(analysis("A1", 2e-7, 0.3, map=film_map()))  # late: not drawn over slide 1
    sink.close()
    rows = read_rrd(probe_run.run_dir)  # both parts: slide 1 went to run-2.rrd
    # every entity of slide 0, once, flat, after measurement 1 of slide 0
    drawn = ("films/A1", "contacts/A1/0", "contacts/A1/1", "path", "probe", "maps/A1")
    assert read_clears(probe_run.run_dir) == {f"/slide/0/{e}": [(1, False)] for e in drawn}
    assert rows["/slide/1/films/A1"]["measurement"] == [1]  # drawn only once slide 1 is on
    assert len(rows["/slide/0/maps/A1"]["Image:buffer"]) == 1
    medians = rows["/trend/0/medians/A1"]["Points2D:positions"]
    assert [pytest.approx([0.3, math.log10(2e-7)])] in medians  # the trend still has it


def test_a_planners_early_plan_for_the_next_slide_does_not_take_the_stage(
    probe_run, read_rrd, read_clears
):
    """In a campaign the plan stage plans slide 1 while slide 0 is still measured; only the
    measure stage's plan (or, with no measure stage, the planner's) brings a slide on."""
    sink = sink_for(probe_run)
    targets = [Target("A1", 0, Pose(2, 2, 10)), Target("A1", 1, Pose(2, 3, 10))]

    def plan(batch: str, stage: str) -> None:
        sink.handle(Event("plan", {"batch": batch, "targets": targets, "stage": stage}))

    def measure(batch: str, i: int) -> None:
        m = Measurement("A1", i, targets[i].pose, "measured", True, fields={"g_ph_S": 1e-7})
        sink.handle(Event("measurement", {"batch": batch, "measurement": m}))

    plan("0", "plan")
    plan("0", "measure")
    measure("0", 0)
    plan("1", "plan")  # early: slide 0 is still on
    measure("0", 1)
    plan("1", "measure")
    measure("1", 0)
    sink.close()
    assert [p.name for p in sink.paths] == ["run.rrd", "run-2.rrd"]
    rows = read_rrd(probe_run.run_dir)
    clears = read_clears(probe_run.run_dir)
    drawn = ("contacts/A1/0", "contacts/A1/1", "path", "probe")
    # cleared once, after its second contact; slide 1 never: it came on once and stayed
    assert clears == {f"/slide/0/{e}": [(1, False)] for e in drawn}
    assert set(rows["/slide/1/path"]["measurement"]) == {1}  # drawn when it came on


def test_with_no_measure_stage_each_planned_slide_takes_the_stage(
    probe_run, read_rrd, read_clears
):
    sink = sink_for(probe_run)
    for batch in "01":
        targets = [Target("A1", 0, Pose(2, 2, 10))]
        sink.handle(Event("plan", {"batch": batch, "targets": targets, "stage": "plan"}))
    sink.close()
    rows = read_rrd(probe_run.run_dir)
    assert "/slide/0/path" in read_clears(probe_run.run_dir) and "/slide/1/path" in rows


def test_the_rectified_image_is_the_slide_placed_by_its_frame_and_the_raw_one_is_not(
    probe_run, read_rrd
):
    sink = sink_for(probe_run)
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 0] = 200  # blue, in the camera's BGR order
    sink.handle(Event("image", {"batch": "0", "image": Image(bgr), "stage": "capture"}))
    rectified = Image(bgr, PixelFrame((5.0, 7.0), 0.5))
    sink.handle(Event("image", {"batch": "0", "image": rectified, "stage": "rectify"}))
    sink.close()
    entity = read_rrd(probe_run.run_dir / "run.rrd")["/slide/0/image"]
    assert len(entity["Image:buffer"]) == 1  # the raw capture has no frame: not the slide
    rgb = np.array(entity["Image:buffer"][0][0], np.uint8).reshape(4, 6, 3)
    assert (rgb[..., 2] == 200).all() and (rgb[..., :2] == 0).all()
    assert entity["Transform3D:translation"][0][0] == pytest.approx([4.75, 6.75, 0.0])
