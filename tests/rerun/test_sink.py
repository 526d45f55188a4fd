"""The Rerun sink writes a recording that reads back with the expected entities."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

from labflow.geometry import Pose
from labflow.protocols import ArraySpec, Event, FieldSpec, Measurement, MeasurementSchema, RunInfo
from labflow_rerun.sink import RerunSink

ROOT = Path(__file__).resolve().parents[2]


def rows_by_entity(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_a_demo_run_records_films_contacts_path_values_and_trend(tmp_path):
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    text = text.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 2, cols: 3,")
    text += "stream:\n  sinks:\n    - {plugin: rerun, params: {trend_key: composition}}\n"
    recipe = tmp_path / "demo.yaml"
    recipe.write_text(text)
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "labflow",
            "run",
            str(recipe),
            "--out",
            str(run_dir),
            "--time-scale",
            "1e6",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    rows = rows_by_entity(run_dir / "run.rrd")
    films = [f"{r}{c}" for r in "AB" for c in (1, 2, 3)]
    assert {f"/slide/0/films/{f}" for f in films} <= set(rows)
    contacts = [p for p in rows if p.startswith("/slide/0/contacts/")]
    assert len(contacts) == 36
    assert all(rows[p] == 2 for p in contacts)  # drawn planned, then redrawn measured
    assert rows["/slide/0/path"] == 1
    assert rows["/values/reading"] == 1 + 36  # its series name (static), then 36 values
    assert rows["/slide/0/probe"] == 36
    assert {f"/trend/0/medians/{f}" for f in films} <= set(rows)


def test_curves_are_logged_against_the_x_array_and_every_series_is_named(tmp_path, read_rrd):
    schema = MeasurementSchema(
        fields={"slope": FieldSpec("float", "S")},
        arrays={"voltage": ArraySpec("V"), "current": ArraySpec("A")},
    )
    sink = RerunSink(RunInfo(tmp_path, "t", 0, schema), x_array="voltage")
    v = np.linspace(-40, 40, 40)
    for i in range(3):
        m = Measurement(
            "F1",
            i,
            Pose(1.0, 2.0, 10.0),
            "measured",
            True,
            fields={"slope": 1e-7 * (i + 1)},
            arrays={"voltage": v, "current": 1e-7 * (i + 1) * v},
        )
        sink.handle(Event("measurement", {"batch": "0", "measurement": m}, t_sim=float(i)))
    sink.close()
    rows = read_rrd(tmp_path / "run.rrd")
    for i in range(3):
        curve = rows[f"/curves/current/0/F1/{i}"]
        assert len(curve["Scalars:scalars"]) == 40
        # the legend names the film, contact and slide (not just the path's last part, "0")
        assert curve["SeriesLines:names"] == [[f"F1/{i} slide 0"]]
    assert len(rows["/values/slope"]["Scalars:scalars"]) == 3
    assert rows["/values/slope"]["SeriesLines:names"] == [["slope (S)"]]
    assert "/curves/voltage/0/F1/0" not in rows  # the x array is the axis, not a curve


def test_a_resumed_run_writes_a_second_recording_beside_the_first(tmp_path):
    schema = MeasurementSchema(fields={"x": FieldSpec("float")})
    for _ in range(2):
        RerunSink(RunInfo(tmp_path, "t", 0, schema)).close()
    assert (tmp_path / "run.rrd").exists() and (tmp_path / "run-2.rrd").exists()


def _components(path: Path, entity: str) -> set[str]:
    return {
        name
        for chunk in RrdReader(path).stream()
        if chunk.entity_path == entity
        for name in chunk.to_record_batch().schema.names
    }


def _three_slides(run: RunInfo, **params) -> RerunSink:
    """Slides 0, 1, 2, one measurement each, the sink left open after the last."""
    sink = RerunSink(run, **params)
    for i, batch in enumerate("012"):
        m = Measurement("F1", 0, Pose(1, 2, 0), "measured", True, fields={"x": float(i)})
        sink.handle(Event("measurement", {"batch": batch, "measurement": m}, t_sim=float(i)))
    return sink


def test_each_slide_after_the_first_starts_a_new_part_and_the_last_one_is_closed(tmp_path):
    from rerun_bindings import check_for_rrd_footer

    schema = MeasurementSchema(fields={"x": FieldSpec("float")})
    sink = _three_slides(RunInfo(tmp_path, "t", 0, schema))
    parts = [tmp_path / name for name in ("run.rrd", "run-2.rrd", "run-3.rrd")]
    assert sink.paths == parts
    # A part is finished when the next slide comes on: closed with its footer, mid-run.
    assert [check_for_rrd_footer(str(p)) for p in parts] == [True, True, False]
    sink.close()
    assert check_for_rrd_footer(str(parts[2]))
    for i, part in enumerate(parts):
        rows = rows_by_entity(part)
        assert rows[f"/slide/{i}/probe"] == 1
        drawn = [e for e in rows if "Clear:is_recursive" not in _components(part, e)]
        assert not any(f"/slide/{j}/" in e for e in drawn for j in range(3) if j != i)
    # slide 0 cleared where slide 1 comes on
    assert "Clear:is_recursive" in _components(parts[1], "/slide/0/probe")
    # One recording id over the parts, so the viewer shows one recording; the layout (a
    # blueprint) goes with the first part only.
    ids = {(r.application_id, r.recording_id) for p in parts for r in RrdReader(p).recordings()}
    assert ids == {("labflow", str(tmp_path.resolve()))}
    assert [len(RrdReader(p).blueprints()) for p in parts] == [1, 0, 0]
    # A session resumed afterwards goes on numbering after the campaign's parts.
    RerunSink(RunInfo(tmp_path, "t", 0, schema)).close()
    assert (tmp_path / "run-4.rrd").exists()


def test_one_file_for_the_whole_run_when_parts_are_off(tmp_path):
    schema = MeasurementSchema(fields={"x": FieldSpec("float")})
    _three_slides(RunInfo(tmp_path, "t", 0, schema), part_per_slide=False).close()
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["run.rrd"]
    rows = rows_by_entity(tmp_path / "run.rrd")
    # drawn once each; slides 0 and 1 cleared as the next comes on
    assert [rows[f"/slide/{i}/probe"] for i in range(3)] == [2, 2, 1]


def _blueprint_rows(path: Path) -> dict[str, dict[str, list]]:
    """The layout sent with a recording: blueprint entity -> component -> values."""
    reader = RrdReader(path)
    out: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            out.setdefault(chunk.entity_path, {})[name] = batch.column(name).to_pylist()
    return out


def test_every_plot_shows_its_units_and_the_trend_is_drawn_y_up(tmp_path, read_rrd):
    schema = MeasurementSchema(
        fields={"g_ph_S": FieldSpec("float", "S")},
        arrays={"voltage": ArraySpec("V"), "i_dark": ArraySpec("A"), "i_light": ArraySpec("A")},
    )
    params = {"differences": {"i_photo": ("i_light", "i_dark")}, "trend_key": "composition"}
    RerunSink(RunInfo(tmp_path, "t", 0, schema), x_array="voltage", **params).close()
    views = _blueprint_rows(tmp_path / "run.rrd")
    plots = {
        v["ViewBlueprint:display_name"][0][0]
        for v in views.values()
        if v.get("ViewBlueprint:class_identifier") == [["TimeSeries"]]
    }
    assert plots == {
        "i_dark (A) vs voltage (mV)",
        "i_light (A) vs voltage (mV)",
        "i_photo (A) vs voltage (mV)",
        "g_ph_S (S) vs measurement",
    }
    rulers = {
        (v["Rulers:name_x"][0][0], v["Rulers:name_y"][0][0])
        for path, v in views.items()
        if path.endswith("/Rulers")
    }
    assert rulers == {("x (mm)", "y (mm)"), ("composition", "log10 g_ph_S (S)")}
    # the trend's space: +X right, +Y up (rerun's ViewDir: Up 1, Right 3), like a plot
    xyz = read_rrd(tmp_path / "run.rrd")["/trend"]["ViewCoordinates:xyz"]
    assert [row[0][:2] for row in xyz] == [[3, 1]]


def test_each_slides_registration_is_logged_as_a_line(tmp_path, read_rrd, probe_run):
    sink = RerunSink(probe_run)
    found = {"dx_mm": 0.1303, "dy_mm": -0.0622, "rotation_deg": -0.934, "residual_mm": 0.0035,
             "films_matched": 8, "films_imaged": 8, "films_seen": 8, "center_mm": [60.0, 45.0]}
    sink.handle(Event("registration", {"batch": "0", **found}, t_sim=1.0))
    sink.handle(Event("registration", {"batch": "1", "films_imaged": 8, "films_seen": 1,
                                       "refused": "only 1 of 8 imaged films matched"}, 2.0))
    sink.close()
    log = read_rrd(tmp_path / "run.rrd")["/registration"]
    texts = [t[0] for t in log["TextLog:text"] if t]
    assert texts == ["slide 0 on the bed: +0.130, -0.062 mm, -0.934 deg (8 films, 0.004 mm RMS)",
                     "slide 1 not registered on the bed: only 1 of 8 imaged films matched"]
    assert [lv[0] for lv in log["TextLog:level"] if lv] == ["INFO", "WARN"]
