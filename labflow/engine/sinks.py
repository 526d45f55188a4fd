"""The sink hub: feeds events to sinks from its own task; a failing sink is detached."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

from labflow.engine.context import END
from labflow.protocols import Event, Sink

log = logging.getLogger("labflow.engine")


class SinkHub:
    """Feeds events to sinks from its own task; a failing sink is detached, never fatal."""

    def __init__(self, sinks: dict[str, Sink], maxsize: int = 10_000) -> None:
        self.sinks = dict(sinks)
        self.queue: asyncio.Queue[Any] = asyncio.Queue(maxsize)
        self.detached: dict[str, str] = {}
        self.dropped = 0

    def put(self, event: Event) -> None:
        if not self.sinks:
            return
        try:
            self.queue.put_nowait(event)
        except asyncio.QueueFull:  # the store has it; a slow viewer must not stall the run
            self.dropped += 1

    def finish(self) -> None:
        """Ask :meth:`serve` to return once it has delivered what is queued."""
        while True:
            try:
                self.queue.put_nowait(END)
                return
            except asyncio.QueueFull:
                self.queue.get_nowait()
                self.dropped += 1

    async def serve(self) -> None:
        while True:
            event = await self.queue.get()
            if event is END:
                return
            self.deliver(event)

    def deliver(self, event: Event) -> None:
        for name, sink in list(self.sinks.items()):
            try:
                sink.handle(event)
            except Exception as exc:
                self._detach(name, exc)

    def _detach(self, name: str, exc: BaseException) -> None:
        log.warning("sink %s failed and was detached: %s", name, exc)
        self.detached[name] = f"{type(exc).__name__}: {exc}"
        sink = self.sinks.pop(name)
        with contextlib.suppress(Exception):  # already broken; nothing more to save
            sink.close()

    def close(self) -> None:
        while not self.queue.empty():
            event = self.queue.get_nowait()
            if event is not END:
                self.deliver(event)
        for name, sink in list(self.sinks.items()):
            try:
                sink.close()
            except Exception as exc:
                self._detach(name, exc)
