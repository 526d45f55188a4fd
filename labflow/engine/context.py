"""What a running stage sees: its context, and the inbox it reads its items from."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from labflow.errors import StageError
from labflow.geometry import Pose
from labflow.protocols import Event, Film, Measurement, Target, Unplaced

if TYPE_CHECKING:
    from labflow.engine.graph import StageNode
    from labflow.engine.run import Engine

# Put on a queue after a stage's last item (and after a sink hub's last event).
END = object()


class EngineContext:
    """The engine's :class:`~labflow.protocols.StageContext`: everything a running stage may
    use. Stages never touch the engine directly."""

    def __init__(
        self, engine: Engine, node: StageNode, outbox: asyncio.Queue[Any] | None = None
    ) -> None:
        self._engine = engine
        self._outbox = outbox
        self.node = node
        self.graph = engine.graph
        self.recipe = engine.graph.recipe
        self.registry = engine.graph.registry
        self.layout = engine.graph.layout
        self.run = engine.info
        self.clock = engine.clock
        self.effector = engine.effector
        self.devices = {role: engine.devices[name] for role, name in node.spec.devices.items()}
        self.all_devices: dict[str, Any] = engine.devices
        self.log = logging.getLogger(f"labflow.stage.{node.label}")

    def rng(self, salt: str = "") -> np.random.Generator:
        """A generator seeded by the recipe's seed, the stage and ``salt``: reproducible."""
        key = f"{self.recipe.seed}:{self.node.label}:{salt}".encode()
        return np.random.default_rng(list(key))

    def device(self, role: str) -> Any:
        try:
            return self.devices[role]
        except KeyError:
            raise StageError(
                f"stage '{self.node.label}' needs a device for role '{role}'"
            ) from None

    async def checkpoint(self) -> None:
        """A safe point: waits here while paused; raises ``StopRun`` once stopping."""
        await self._engine.control.checkpoint()

    async def publish(self, kind: str, **data: Any) -> None:
        self._engine.publish(Event(kind, data, self.clock.now()))

    def record_films(self, batch: str, films: Sequence[Film]) -> None:
        self._engine.store.record_films(batch, films)
        self._engine.analysis.films(batch, films)

    def record_targets(self, batch: str, targets: Sequence[Target],
                       unplaced: Sequence[Unplaced] = ()) -> list[Target]:
        recorded = self._engine.store.record_targets(batch, targets, unplaced)
        self._engine.analysis.targets(batch, recorded)
        return recorded

    def append_targets(self, batch: str, film: str, poses: Sequence[Pose]) -> list[Target]:
        """Keep a contact policy's extra poses for one film as targets (none: it wanted no
        more), in the store before any of them is measured; returns them, indexed."""
        recorded = self._engine.store.append_targets(batch, film, poses)
        self._engine.analysis.extend(batch, recorded)
        return recorded

    def extra_targets(self, batch: str) -> dict[str, list[int]]:
        """The films already decided by a contact policy, with their extra pose indices."""
        return self._engine.store.extra_targets(batch)

    def committed(self, batch: str) -> list[Measurement]:
        """The batch's committed measurements, from earlier sessions too (arrays included)."""
        return self._engine.store.measurement_objects(batch)

    def done(self, batch: str) -> set[tuple[str, int]]:
        return self._engine.store.done(batch)

    def set_total(self, n: int) -> None:
        self._engine.progress.set_total(n)

    def add_total(self, n: int) -> None:
        self._engine.progress.set_total(self._engine.progress.total + n)

    def record_slide(self, key: str, batch: str, data: dict[str, Any]) -> None:
        """Keep a per-slide result in the store; ``summary.json`` lists it under ``key``."""
        self._engine.store.record_slide(key, batch, data)

    async def record(self, batch: str, m: Measurement) -> None:
        """Commit a measurement durably, then tell hooks and sinks."""
        await self._engine.record(batch, m)

    async def wait_downstream(self) -> None:
        """Wait until the next stage has finished with every item this stage emitted.

        (An item is finished when that stage asks for the next one.) A ``load_slide`` stage
        uses this to exchange a slide only once the last one is fully measured.
        """
        if self._outbox is not None:
            await self._outbox.join()


class Inbox:
    """Iterates a queue up to the end marker, remembering whether it got there.

    An item counts as done (``task_done``) when the stage asks for the next one, so an
    upstream stage can wait until everything it emitted has been fully handled.
    """

    def __init__(self, queue: asyncio.Queue[Any]) -> None:
        self.queue = queue
        self.ended = False
        self._holding = False

    def __aiter__(self) -> Inbox:
        return self

    async def __anext__(self) -> Any:
        if self._holding:
            self._holding = False
            self.queue.task_done()
        if self.ended:
            raise StopAsyncIteration
        item = await self.queue.get()
        if item is END:
            self.queue.task_done()
            self.ended = True
            raise StopAsyncIteration
        self._holding = True
        return item
