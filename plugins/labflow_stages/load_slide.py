"""The `load_slide` stage: put each planned slide on the bed once the last one is measured.

It sits between planning and measuring. Films and plans of the next slide arrive while the
current one is still being measured (vision, prediction and planning overlap measurement);
the stage holds the next plan until the measure stage has finished with everything before it,
then has the ``handler`` device (a ``SlideHandler``: an operator, a slide robot, the simulated
lab) exchange the slide, and lets the plan through.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

from pydantic import BaseModel, ConfigDict

from labflow.protocols import Plan


class LoadSlideParams(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LoadSlideStage:
    """Passes items through; before a new batch's first plan, waits and exchanges the slide."""

    Params = LoadSlideParams

    def describe(self, graph: Any) -> str:
        return "exchange the slide before each new batch is measured"

    async def run(
        self,
        ctx: Any,
        inbox: AsyncIterator[Any] | None,
        emit: Callable[[Any], Awaitable[None]],
    ) -> None:
        if inbox is None:
            raise ValueError("the load_slide stage needs an upstream stage that plans targets")
        handler = ctx.device("handler")
        loaded: set[str] = set()
        async for item in inbox:
            if isinstance(item, Plan) and item.batch not in loaded:
                await ctx.wait_downstream()  # the previous slide is fully measured
                await ctx.checkpoint()
                await handler.load(item.batch)
                loaded.add(item.batch)
                await ctx.publish("slide_loaded", batch=item.batch)
            await emit(item)
