"""Analysers run as films and slides complete; their results reach the sinks and the run dir."""

from __future__ import annotations

import json
import statistics

from labflow import hookimpl
from labflow.engine import State


class MedianReading:
    """A real (tiny) analyser: the median demo reading per film and per slide."""

    def __init__(self, field: str = "reading") -> None:
        self.field = field

    def analyse_film(self, film, measurements):
        values = [m.fields[self.field] for m in measurements if m.valid]
        return {"n": len(values), "median": statistics.median(values),
                "poses": sorted(m.pose_index for m in measurements)}

    def analyse(self, films, measurements):
        return {"films": sorted(f.id for f in films),
                "median": statistics.median(m.fields[self.field] for m in measurements)}


class Broken:
    def analyse_film(self, film, measurements):
        raise RuntimeError("no fit")

    def analyse(self, films, measurements):
        raise RuntimeError("no fit")


class Recorder:
    events: list = []

    def __init__(self, run, **_):
        pass

    def handle(self, event):
        if event.kind in ("film_analysis", "slide_analysis", "measurement"):
            Recorder.events.append(event)

    def close(self):
        pass


class Plugin:
    @hookimpl
    def labflow_register_analysers(self):
        return {"median-reading": MedianReading, "broken": Broken}

    @hookimpl
    def labflow_register_sinks(self):
        return {"recorder": Recorder}


ANALYSIS = """
analysis:
  - {plugin: broken}
  - {plugin: median-reading, params: {field: reading}}
"""


def test_each_film_is_analysed_once_complete_then_the_slide(run_recipe, small_demo, tmp_path):
    Recorder.events.clear()
    text = small_demo(sinks="{plugin: recorder}") + ANALYSIS
    outcome, _ = run_recipe(text, extra=[Plugin()])
    assert outcome.state is State.FINISHED and outcome.summary["measurements"] == 24
    # A raising analyser is detached, named in the summary, and the run goes on.
    assert "no fit" in outcome.summary["detached_analysers"]["broken#0"]

    kinds = [e.kind for e in Recorder.events]
    films = [e for e in Recorder.events if e.kind == "film_analysis"]
    assert sorted(e.data["film"] for e in films) == sorted({e.data["film"] for e in films})
    assert len(films) == 6 and all(e.data["poses"] == [0, 1, 2, 3] for e in films)
    # A film's analysis follows its last measurement; the slide's follows every film's.
    for e in films:
        last = max(i for i, x in enumerate(Recorder.events)
                   if x.kind == "measurement" and x.data["measurement"].film == e.data["film"])
        assert Recorder.events.index(e) > last
    assert kinds.count("slide_analysis") == 1 and kinds.index("slide_analysis") > max(
        Recorder.events.index(e) for e in films)

    measured = [e.data["measurement"] for e in Recorder.events if e.kind == "measurement"]
    for e in films:
        values = [m.fields["reading"] for m in measured if m.film == e.data["film"]]
        assert e.data["median"] == statistics.median(values)
    saved = json.loads((tmp_path / "run" / "analysis.json").read_text())
    (batch,) = saved
    slide = saved[batch]["median-reading#1"]
    assert slide["median"] == statistics.median(m.fields["reading"] for m in measured)
    assert len(slide["films"]) == 6



def test_a_resumed_run_analyses_films_measured_across_sessions(
    run_recipe, small_demo, tmp_path, stop_after
):
    text = small_demo(sinks="{plugin: recorder}") + ANALYSIS
    stopper = stop_after(6)  # film 2 of 6 is half measured when the run stops
    outcome, _ = run_recipe(text, extra=[Plugin(), stopper], run_dir=tmp_path / "run",
                            setup=lambda e: setattr(stopper, "engine", e))
    assert outcome.state is State.STOPPED
    Recorder.events.clear()
    outcome, _ = run_recipe(text, extra=[Plugin()], run_dir=tmp_path / "run", resume=True)
    assert outcome.state is State.FINISHED
    films = [e for e in Recorder.events if e.kind == "film_analysis"]
    # Every film is analysed with all 4 poses, whichever session measured them (film one,
    # complete before the stop, is shown again to this session's viewers).
    assert len(films) == 6 and all(e.data["n"] == 4 for e in films)
    assert [e.kind for e in Recorder.events].count("slide_analysis") == 1
