"""Extra contacts (a contact policy's) are drawn in their own colour, and the path with them."""

from __future__ import annotations

from labflow.geometry import Pose
from labflow.protocols import Event, FieldSpec, Measurement, MeasurementSchema, RunInfo, Target
from labflow_rerun.sink import COLOURS, RerunSink


def in_time(rows, entity, component):
    """The entity's values of ``component``, in simulated-time order (chunks need not be)."""
    columns = rows[entity]
    return [v for _, v in sorted(zip(columns["sim_time"], columns[component], strict=True),
                                 key=lambda tv: tv[0])]


def colours(rows, entity):
    """Every colour the entity was drawn in, in time order."""
    return [tuple(int(packed) >> s & 0xFF for s in (24, 16, 8, 0))
            for (packed,) in in_time(rows, entity, "LineStrips2D:colors")]


def test_extra_contacts_are_violet_planned_and_measured_and_the_path_is_redrawn(
        tmp_path, read_rrd):
    sink = RerunSink(RunInfo(tmp_path, "t", 0, MeasurementSchema(fields={"x": FieldSpec()})))
    planned = [Target("F1", 0, Pose(1, 2, 0)), Target("F2", 0, Pose(11, 2, 0))]
    sink.handle(Event("plan", {"batch": "0", "targets": planned, "start": Pose(0, 0, 0),
                               "stage": "measure"}, t_sim=1.0))
    first = Measurement("F1", 0, Pose(1, 2, 0), "measured", True, fields={"x": 1.0})
    sink.handle(Event("measurement", {"batch": "0", "measurement": first}, t_sim=2.0))
    extra = Target("F1", 1, Pose(1, 4, 0))
    sink.handle(Event("extra_targets", {"batch": "0", "film": "F1", "targets": [extra],
                                        "here": first.pose, "path": [extra, planned[1]]},
                      t_sim=3.0))
    m = Measurement("F1", 1, extra.pose, "measured", True, fields={"x": 2.0}, adaptive=True)
    sink.handle(Event("measurement", {"batch": "0", "measurement": m}, t_sim=4.0))
    sink.close()
    rows = read_rrd(tmp_path / "run.rrd")
    # Pale violet when added, full violet once measured; the planned ones as before.
    assert colours(rows, "/slide/0/contacts/F1/1") == [COLOURS["extra"],
                                                       COLOURS["extra_measured"]]
    assert colours(rows, "/slide/0/contacts/F1/0") == [COLOURS["planned"], COLOURS["measured"]]
    # The path redrawn from the contact just measured, through the extra, to what was left.
    path = in_time(rows, "/slide/0/path", "LineStrips2D:strips")[-1][0]
    assert [list(map(float, p)) for p in path] == [[1, 2], [1, 4], [11, 2]]
    assert COLOURS["extra_measured"] not in {COLOURS[s] for s in ("planned", "measured",
                                                                   "flagged", "skipped")}


def test_a_resumed_plan_draws_its_kept_extras_in_their_colour(tmp_path, read_rrd):
    sink = RerunSink(RunInfo(tmp_path, "t", 0, MeasurementSchema(fields={"x": FieldSpec()})))
    targets = [Target("F1", 0, Pose(1, 2, 0)), Target("F1", 3, Pose(1, 4, 0))]
    sink.handle(Event("plan", {"batch": "0", "targets": targets, "stage": "measure",
                               "extras": [["F1", 3]]}))
    sink.close()
    rows = read_rrd(tmp_path / "run.rrd")
    assert colours(rows, "/slide/0/contacts/F1/3") == [COLOURS["extra"]]
    assert colours(rows, "/slide/0/contacts/F1/0") == [COLOURS["planned"]]
