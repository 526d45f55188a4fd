"""The truth log: with a file, the file is the log (a day-long campaign's events stay on disk)."""

from __future__ import annotations

from labflow_sim.truth import TruthLog


def test_a_log_with_a_file_reads_its_events_back_from_the_file(tmp_path):
    path = tmp_path / "events.jsonl"
    log = TruthLog(path)
    for i in range(3):
        log.record("lift", float(i), film="A1", lit=(True, False))
    assert [e["t_sim"] for e in log.events] == [0.0, 1.0, 2.0]
    assert log.events[0] == {"kind": "lift", "t_sim": 0.0, "film": "A1", "lit": [True, False]}
    path.write_text(path.read_text().splitlines(keepends=True)[0])  # the file is the log
    assert len(log.events) == 1


def test_keep_in_memory_survives_the_file_and_goes_on_recording(tmp_path):
    path = tmp_path / "events.jsonl"
    log = TruthLog(path)
    log.record("slide_presented", 0.0, seed=4)
    log.keep_in_memory()
    path.unlink()
    log.record("lab_close", 5.0)
    assert [e["kind"] for e in log.events] == ["slide_presented", "lab_close"]
    assert not path.exists()


def test_a_log_without_a_file_keeps_its_events_in_memory():
    log = TruthLog()
    log.record("fault", 1.5, fault="timeout")
    assert log.events == [{"kind": "fault", "t_sim": 1.5, "fault": "timeout"}]
