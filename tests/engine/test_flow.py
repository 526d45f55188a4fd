"""Upstream stages can wait for downstream ones; devices with independent parts."""

from __future__ import annotations

import asyncio

from labflow import hookimpl
from labflow.engine import DeviceGuard, State

TRACE: list[str] = []


class Source:
    async def run(self, ctx, inbox, emit):
        for i in range(3):
            await emit(i)
            await ctx.wait_downstream()  # the sink stage has finished with item i
            TRACE.append(f"after {i}")


class SlowSink:
    async def run(self, ctx, inbox, emit):
        async for item in inbox:
            await ctx.clock.sleep(5.0)
            TRACE.append(f"done {item}")


class Stages:
    @hookimpl
    def labflow_register_stages(self):
        return {"numbers": Source, "slow": SlowSink}


RECIPE = """
name: flow
clock: {simulated: true, time_scale: 1.0e6}
pipeline:
  - {stage: numbers}
  - {stage: slow}
"""


def test_wait_downstream_returns_once_the_next_stage_is_done_with_the_item(run_recipe):
    TRACE.clear()
    outcome, _ = run_recipe(RECIPE, extra=[Stages()])
    assert outcome.state is State.FINISHED
    assert TRACE == ["done 0", "after 0", "done 1", "after 1", "done 2", "after 2"]


def test_separately_guarded_parts_do_not_wait_for_the_device_lock():
    class TwoStations:
        separately_guarded = ("present",)

        def __init__(self):
            self.free = asyncio.Event()

        async def present(self):
            await self.free.wait()  # waits for load(), which must still get through
            return "presented"

        async def load(self):
            self.free.set()

        async def move(self):
            await asyncio.sleep(0)

    async def main():
        guard = DeviceGuard("lab", TwoStations())
        presenting = asyncio.create_task(guard.present())
        await asyncio.sleep(0)
        await asyncio.wait_for(guard.load(), 1.0)
        assert await asyncio.wait_for(presenting, 1.0) == "presented"
        # The device's own methods still exclude each other.
        async with guard.hold():
            other = asyncio.create_task(guard.move())
            await asyncio.sleep(0.01)
            assert not other.done()
        await asyncio.wait_for(other, 1.0)

    asyncio.run(main())
