"""The engine on small demo recipes: hooks, failures, sinks, device ownership, pause, resume."""

from __future__ import annotations

import asyncio
import inspect
import json
import sqlite3

from labflow import hookimpl, hookspecs
from labflow.engine import DeviceGuard, State


class Recorder:
    """Implements every hook and records each call (a new hook must be added here, and so be
    exercised, or the test below fails)."""

    def __init__(self) -> None:
        self.calls: dict[str, list[dict]] = {}

    def _note(self, name: str, **kwargs) -> dict:
        self.calls.setdefault(name, []).append(kwargs)
        return {}

    @hookimpl
    def labflow_register_devices(self):
        return self._note("labflow_register_devices")

    @hookimpl
    def labflow_register_end_effectors(self):
        return self._note("labflow_register_end_effectors")

    @hookimpl
    def labflow_register_segmenters(self):
        return self._note("labflow_register_segmenters")

    @hookimpl
    def labflow_register_pose_predictors(self):
        return self._note("labflow_register_pose_predictors")

    @hookimpl
    def labflow_register_planners(self):
        return self._note("labflow_register_planners")

    @hookimpl
    def labflow_register_analysers(self):
        return self._note("labflow_register_analysers")

    @hookimpl
    def labflow_register_sinks(self):
        return self._note("labflow_register_sinks")

    @hookimpl
    def labflow_register_stages(self):
        return self._note("labflow_register_stages")

    @hookimpl
    def labflow_register_contact_policies(self):
        return self._note("labflow_register_contact_policies")

    @hookimpl
    def labflow_register_commands(self):
        return self._note("labflow_register_commands")

    @hookimpl
    def labflow_register_benchmarks(self):
        return self._note("labflow_register_benchmarks")

    @hookimpl
    def labflow_run_started(self, run):
        self._note("labflow_run_started", run=run)

    @hookimpl
    def labflow_measurement_stored(self, run, measurement):
        self._note("labflow_measurement_stored", run=run, measurement=measurement)

    @hookimpl
    def labflow_make_safe(self, run, reason):
        self._note("labflow_make_safe", run=run, reason=reason)

    @hookimpl
    def labflow_run_finished(self, run, summary):
        self._note("labflow_run_finished", run=run, summary=summary)


def test_every_hook_is_called_during_a_real_run(run_recipe, small_demo):
    names = [
        n for n, _ in inspect.getmembers(hookspecs, inspect.isfunction) if n.startswith("labflow_")
    ]
    recorder = Recorder()
    outcome, _ = run_recipe(small_demo(rows=1, cols=2), extra=[recorder])
    assert outcome.state is State.FINISHED
    assert set(names) <= set(recorder.calls), set(names) - set(recorder.calls)
    stored = recorder.calls["labflow_measurement_stored"]
    assert len(stored) == outcome.summary["measurements"] == 8
    assert {(c["measurement"].film, c["measurement"].pose_index) for c in stored} == {
        (f, i) for f in ("A1", "A2") for i in range(4)
    }
    assert recorder.calls["labflow_run_started"][0]["run"].recipe_name == "small-demo"
    finished = recorder.calls["labflow_run_finished"][0]["summary"]
    assert finished["measurements"] == 8 and finished["state"] == "finished"
    assert recorder.calls["labflow_make_safe"][-1]["reason"] == "finished"


class Boom:
    """A stage that fails once the run is under way."""

    async def run(self, ctx, inbox, emit):
        count = 0
        async for item in inbox:
            count += 1
            await emit(item)
            if count == 3:
                raise RuntimeError("detector on fire")


class BoomPlugin:
    @hookimpl
    def labflow_register_stages(self):
        return {"boom": Boom}


BOOM_STAGES = """  - {stage: demo-targets, params: {k: 4}}
  - {stage: measure}
  - {stage: boom}"""


def test_a_failing_stage_cancels_the_rest_and_makes_safe(run_recipe, small_demo):
    outcome, engine = run_recipe(small_demo(stages=BOOM_STAGES), extra=[BoomPlugin()])
    assert outcome.state is State.FAILED
    assert "stage 'boom' failed" in outcome.error and "detector on fire" in outcome.error
    assert engine.effector.safe_calls >= 1
    # The measure stage was cancelled: far fewer than the 24 planned contacts were made,
    # and every one that was made is in the store.
    assert 3 <= outcome.summary["measurements"] < 24
    assert json.dumps(outcome.summary)


class BadSink:
    def __init__(self, run, **_):
        self.seen = 0

    def handle(self, event):
        self.seen += 1
        if event.kind == "measurement" and self.seen > 3:
            raise ConnectionError("viewer went away")

    def close(self):
        pass


class GoodSink:
    instances: list = []

    def __init__(self, run, **_):
        self.kinds: list[str] = []
        GoodSink.instances.append(self)

    def handle(self, event):
        self.kinds.append(event.kind)

    def close(self):
        self.kinds.append("closed")


class SinkPlugin:
    @hookimpl
    def labflow_register_sinks(self):
        return {"bad": BadSink, "good": GoodSink}


def test_a_raising_sink_is_detached_and_the_run_completes(run_recipe, small_demo):
    GoodSink.instances.clear()
    text = small_demo(sinks="{plugin: bad}, {plugin: good}")
    outcome, _ = run_recipe(text, extra=[SinkPlugin()])
    assert outcome.state is State.FINISHED
    assert outcome.summary["measurements"] == 24
    assert "viewer went away" in outcome.summary["detached_sinks"]["bad#0"]
    good = GoodSink.instances[0]
    assert good.kinds.count("measurement") == 24 and good.kinds[-1] == "closed"


def test_device_guard_never_lets_two_tasks_command_a_device_at_once():
    class Instrument:
        def __init__(self):
            self.busy = False
            self.overlaps = 0

        async def command(self):
            if self.busy:
                self.overlaps += 1
            self.busy = True
            await asyncio.sleep(0.001)
            self.busy = False

        async def sequence(self):
            await self.command()  # re-entrant for the task that holds the lock
            await self.command()

    async def main():
        raw = Instrument()
        guarded = DeviceGuard("x", raw)
        await asyncio.gather(
            *(guarded.command() for _ in range(10)), *(guarded.sequence() for _ in range(5))
        )
        unguarded = Instrument()
        await asyncio.gather(*(unguarded.command() for _ in range(10)))
        return raw.overlaps, unguarded.overlaps

    guarded_overlaps, raw_overlaps = asyncio.run(main())
    assert guarded_overlaps == 0
    assert raw_overlaps > 0  # the instrument does detect overlap when nothing guards it


class PauseThenResume:
    """Pauses after the 5th measurement and answers 'resume' at the prompt."""

    def __init__(self):
        self.engine = None
        self.reasons: list[str] = []

    @hookimpl
    def labflow_measurement_stored(self, run, measurement):
        if self.engine.recorded == 5:
            self.engine.request_pause()

    @hookimpl
    def labflow_make_safe(self, run, reason):
        self.reasons.append(reason)


def test_pause_makes_safe_then_resumes(run_recipe, small_demo):
    plugin = PauseThenResume()

    async def answer():
        return "resume"

    def setup(engine):
        plugin.engine = engine
        engine.on_pause = answer

    outcome, engine = run_recipe(small_demo(), extra=[plugin], setup=setup)
    assert outcome.state is State.FINISHED and outcome.summary["measurements"] == 24
    assert plugin.reasons == ["pause", "finished"]



def test_a_stopped_run_resumes_without_duplicates(run_recipe, small_demo, tmp_path, stop_after):
    run_dir = tmp_path / "run"
    stopper = stop_after(7)
    outcome, _ = run_recipe(
        small_demo(),
        extra=[stopper],
        run_dir=run_dir,
        setup=lambda e: setattr(stopper, "engine", e),
    )
    assert outcome.state is State.STOPPED and outcome.summary["measurements"] == 7
    outcome, engine = run_recipe(small_demo(), run_dir=run_dir, resume=True)
    assert outcome.state is State.FINISHED
    assert outcome.summary["measurements"] == 24 and engine.recorded == 17
    db = sqlite3.connect(run_dir / "store.sqlite")
    pairs = db.execute("SELECT film, idx FROM measurements").fetchall()
    assert len(pairs) == len(set(pairs)) == 24
    sessions = db.execute("SELECT outcome FROM sessions ORDER BY id").fetchall()
    assert [s for (s,) in sessions] == ["stopped", "finished"]
