"""Run control: one pause makes safe once and asks once; illegal state changes are refused."""

from __future__ import annotations

import asyncio

import pytest

from labflow import hookimpl
from labflow.engine import IllegalTransition, RunControl, State


class Ticker:
    """A source stage that only passes safe points, as a camera or slide loader would."""

    ticks: list[float] = []

    async def run(self, ctx, inbox, emit):
        for _ in range(400):
            await ctx.checkpoint()
            Ticker.ticks.append(ctx.clock.now())
            await ctx.clock.sleep(0.25)


class PauseAfter:
    """Requests a pause once ``n`` measurements are stored; notes every make-safe reason."""

    def __init__(self, n: int) -> None:
        self.n, self.engine = n, None
        self.reasons: list[str] = []

    @hookimpl
    def labflow_register_stages(self):
        return {"ticker": Ticker}

    @hookimpl
    def labflow_measurement_stored(self, run, measurement):
        if self.engine.recorded == self.n:
            self.engine.request_pause()

    @hookimpl
    def labflow_make_safe(self, run, reason):
        self.reasons.append(reason)


TICKER_STAGES = """  - {stage: ticker}
  - {stage: demo-targets, params: {k: 4}}
  - {stage: measure}"""


def test_one_pause_makes_safe_once_and_asks_once(run_recipe, small_demo):
    plugin = PauseAfter(3)
    prompts: list[float] = []
    Ticker.ticks.clear()

    async def answer():
        prompts.append(plugin.engine.clock.now())
        await plugin.engine.clock.sleep(5.0)  # the operator takes a while; the ticker ticks on
        return "resume"

    def setup(engine):
        plugin.engine = engine
        engine.on_pause = answer

    outcome, engine = run_recipe(small_demo(stages=TICKER_STAGES), extra=[plugin], setup=setup)
    assert outcome.state is State.FINISHED and outcome.summary["measurements"] == 24
    assert plugin.reasons == ["pause", "finished"]
    assert len(prompts) == 1
    # The ticker waited at its checkpoint for the answer, and went on after it.
    asked = prompts[0]
    assert not [t for t in Ticker.ticks if asked < t < asked + 5.0]
    assert [t for t in Ticker.ticks if t >= asked + 5.0]


def test_the_state_machine_refuses_illegal_transitions():
    async def make_safe(reason):
        return []

    control = RunControl(make_safe)
    with pytest.raises(IllegalTransition):
        control.end(State.FINISHED)  # never started
    control.start()
    assert control.state is State.RUNNING
    control.end(State.FINISHED)
    with pytest.raises(IllegalTransition):
        control.start()  # a finished run does not run again
    control = RunControl(make_safe)
    control.start()
    control.stop_now()
    assert control.state is State.STOPPING
    control.end(State.STOPPED)
    assert control.state is State.STOPPED
    with pytest.raises(IllegalTransition):
        control.end(State.FINISHED)


def test_a_pause_without_a_prompt_waits_for_resume():
    async def main():
        reasons = []

        async def make_safe(reason):
            reasons.append(reason)

        control = RunControl(make_safe)
        control.start()
        control.request_pause()
        waiters = [asyncio.ensure_future(control.checkpoint()) for _ in range(3)]
        await asyncio.sleep(0.01)
        assert control.state is State.PAUSED and not any(w.done() for w in waiters)
        control.request_resume()
        await asyncio.gather(*waiters)
        return reasons, control.state

    reasons, state = asyncio.run(main())
    assert reasons == ["pause"] and state is State.RUNNING
