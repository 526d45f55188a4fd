"""The async runner: a recipe compiles to a stage graph; stages run joined by bounded queues.

* :func:`compile_recipe` builds the :class:`StageGraph` that dry-runs, limit checks, time
  estimates and the run itself all share. Building it touches no device.
* :class:`Engine` runs the graph: every stage is a task in one ``TaskGroup``; one stage's
  failure cancels the rest, and the make-safe sequence always runs.
* States: idle -> running <-> paused -> stopping -> finished | stopped | failed.
* Every device is wrapped so that each of its coroutine methods holds that device's lock:
  no device is ever commanded by two tasks at once.
* Sinks are fed from a queue by their own task; a sink that raises is logged and detached.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import functools
import inspect
import logging
import re
import time
from collections.abc import Awaitable, Callable, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from labflow import __version__
from labflow import clock as clocks
from labflow.analysis import AnalysisHub
from labflow.plugins import Registry, get_registry
from labflow.progress import Progress
from labflow.protocols import Event, Film, Measurement, MeasurementSchema, RunInfo, Target
from labflow.recipe import FilmSpec, LoadedRecipe, StageSpec
from labflow.store import Store

log = logging.getLogger("labflow.engine")

QUEUE_SIZE = 8
MAKE_SAFE_TIMEOUT_S = 30.0


class State(enum.Enum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPING = "stopping"
    FINISHED = "finished"
    STOPPED = "stopped"
    FAILED = "failed"


class StopRun(Exception):
    """Raised at a safe point once a stop was requested."""


class StageError(Exception):
    """A stage failed; names the stage."""


# --- instantiating plugins ------------------------------------------------------------------


def instantiate(factory: Callable[..., Any], params: dict[str, Any], *args: Any) -> Any:
    """Call a plugin factory, validating ``params`` with its ``Params`` model when it has one."""
    model = getattr(factory, "Params", None)
    if isinstance(model, type) and issubclass(model, BaseModel):
        params = dict(model.model_validate(params))
    return factory(*args, **params)


class DeviceGuard:
    """Wraps a device so each coroutine method runs under the device's owner lock.

    The lock is re-entrant for the task that holds it, so a method may call another one, and
    :meth:`hold` lets one task keep the device across several calls.

    A device made of independent parts names the methods that drive other parts in
    ``separately_guarded``; each of those runs under a lock of its own instead. (The simulated
    lab presents the next slide to the camera while the bed still holds the last one.)
    """

    def __init__(self, name: str, device: Any) -> None:
        self._name, self._device = name, device
        self._lock = asyncio.Lock()
        self._owner: asyncio.Task | None = None
        self._depth = 0
        self._part_locks: dict[str, asyncio.Lock] = {}

    @property
    def unwrapped(self) -> Any:
        return self._device

    def hold(self) -> _Hold:
        """``async with guard.hold():`` keeps the device for this task."""
        return _Hold(self)

    async def _acquire(self) -> None:
        task = asyncio.current_task()
        if self._owner is task:
            self._depth += 1
            return
        await self._lock.acquire()
        self._owner, self._depth = task, 1

    def _release(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._owner = None
            self._lock.release()

    def __getattr__(self, attr: str) -> Any:
        value = getattr(self._device, attr)
        if not inspect.iscoroutinefunction(value):
            return value
        if attr in getattr(self._device, "separately_guarded", ()):
            part = self._part_locks.setdefault(attr, asyncio.Lock())

            @functools.wraps(value)
            async def part_guarded(*args: Any, **kwargs: Any) -> Any:
                async with part:
                    return await value(*args, **kwargs)

            return part_guarded

        @functools.wraps(value)
        async def guarded(*args: Any, **kwargs: Any) -> Any:
            await self._acquire()
            try:
                return await value(*args, **kwargs)
            finally:
                self._release()

        return guarded

    def __repr__(self) -> str:
        return f"<device {self._name}: {self._device!r}>"


class _Hold:
    def __init__(self, guard: DeviceGuard) -> None:
        self.guard = guard

    async def __aenter__(self) -> DeviceGuard:
        await self.guard._acquire()
        return self.guard

    async def __aexit__(self, *_: Any) -> None:
        self.guard._release()


# --- the stage graph ------------------------------------------------------------------------


@dataclass
class StageNode:
    index: int
    spec: StageSpec
    stage: Any

    @property
    def label(self) -> str:
        return self.spec.label


@dataclass
class StageGraph:
    """What a recipe will do: stages in order, with their devices, ready to inspect or run."""

    loaded: LoadedRecipe
    registry: Registry
    nodes: list[StageNode]
    effector_factory: Callable[..., Any] | None
    layout: list[FilmSpec] = field(default_factory=list)

    @property
    def recipe(self) -> Any:
        return self.loaded.recipe

    def describe(self) -> str:
        """A printable graph with each stage's detail and a duration estimate."""
        lines = [f"recipe {self.recipe.name!r} ({self.loaded.source})"]
        for name, dev in self.recipe.devices.items():
            lines.append(f"  device {name}: {dev.plugin}")
        if self.recipe.effector:
            lines.append(f"  effector: {self.recipe.effector.plugin}")
        total = 0.0
        for node in self.nodes:
            arrow = "  ->" if node.index else "    "
            detail = getattr(node.stage, "describe", None)
            text = detail(self) if detail else ""
            est = getattr(node.stage, "estimate_s", None)
            seconds = est(self) if est else None
            if seconds:
                total += seconds
                text += f"  (~{_duration(seconds)})"
            devices = ", ".join(f"{r}={d}" for r, d in node.spec.devices.items())
            lines.append(
                f"{arrow} [{node.index}] {node.label}"
                + (f" <{devices}>" if devices else "")
                + (f": {text}" if text else "")
            )
        lines.append(f"estimated duration: {_duration(total) if total else 'unknown'}")
        return "\n".join(lines)

    def estimate_s(self) -> float:
        return sum((getattr(n.stage, "estimate_s", lambda g: 0.0)(self) or 0.0) for n in self.nodes)

    def effector_estimate_s(self) -> float | None:
        """Modelled seconds per contact, from the effector factory if it can tell."""
        fn = getattr(self.effector_factory, "estimate_contact_s", None)
        if fn is None or self.recipe.effector is None:
            return None
        return float(fn(self))


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return (
        f"{s // 3600}h{s // 60 % 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
    )


def compile_recipe(loaded: LoadedRecipe, registry: Registry | None = None) -> StageGraph:
    """Build the stage graph; stage factories are called, devices are not."""
    registry = registry or get_registry()
    nodes = []
    for i, spec in enumerate(loaded.recipe.pipeline):
        factory = registry.get("stage", spec.stage)
        try:
            stage = instantiate(factory, spec.params)
        except Exception as exc:
            raise loaded.error(("pipeline", i), f"stage '{spec.label}': {exc}") from exc
        nodes.append(StageNode(i, spec, stage))
    eff = loaded.recipe.effector
    effector_factory = registry.get("end_effector", eff.plugin) if eff else None
    return StageGraph(loaded, registry, nodes, effector_factory, loaded.recipe.layout.positions())


# --- what a stage sees ----------------------------------------------------------------------


class StageContext:
    """Everything a running stage may use. Stages never touch the engine directly."""

    def __init__(self, engine: Engine, node: StageNode) -> None:
        self._engine = engine
        self.node = node
        self.graph = engine.graph
        self.recipe = engine.graph.recipe
        self.registry = engine.graph.registry
        self.layout = engine.graph.layout
        self.run = engine.info
        self.clock = engine.clock
        self.effector = engine.effector
        self.devices = {role: engine.devices[name] for role, name in node.spec.devices.items()}
        self.all_devices = engine.devices
        self.log = logging.getLogger(f"labflow.stage.{node.label}")
        self._outbox: asyncio.Queue | None = None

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
        """A safe point: waits here while paused; raises :class:`StopRun` once stopping."""
        await self._engine.checkpoint()

    async def publish(self, kind: str, **data: Any) -> None:
        self._engine.publish(Event(kind, data, self.clock.now()))

    def record_films(self, batch: str, films: Sequence[Film]) -> None:
        self._engine.store.record_films(batch, films)
        self._engine.analysis.films(batch, films)

    def record_targets(self, batch: str, targets: Sequence[Target]) -> list[Target]:
        recorded = self._engine.store.record_targets(batch, targets)
        self._engine.analysis.targets(batch, recorded)
        return recorded

    def done(self, batch: str) -> set[tuple[str, int]]:
        return self._engine.store.done(batch)

    def set_total(self, n: int) -> None:
        self._engine.progress.set_total(n)

    def add_total(self, n: int) -> None:
        self._engine.progress.set_total(self._engine.progress.total + n)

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


_END = object()


class _Inbox:
    """Iterates a queue up to the end marker, remembering whether it got there.

    An item counts as done (``task_done``) when the stage asks for the next one, so an
    upstream stage can wait until everything it emitted has been fully handled.
    """

    def __init__(self, queue: asyncio.Queue) -> None:
        self.queue = queue
        self.ended = False
        self._holding = False

    def __aiter__(self) -> _Inbox:
        return self

    async def __anext__(self) -> Any:
        if self._holding:
            self._holding = False
            self.queue.task_done()
        if self.ended:
            raise StopAsyncIteration
        item = await self.queue.get()
        if item is _END:
            self.queue.task_done()
            self.ended = True
            raise StopAsyncIteration
        self._holding = True
        return item


# --- sinks ----------------------------------------------------------------------------------


class SinkHub:
    """Feeds events to sinks from its own task; a failing sink is detached, never fatal."""

    def __init__(self, sinks: dict[str, Any], maxsize: int = 10_000) -> None:
        self.sinks = dict(sinks)
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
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
                self.queue.put_nowait(_END)
                return
            except asyncio.QueueFull:
                self.queue.get_nowait()
                self.dropped += 1

    async def serve(self) -> None:
        while True:
            event = await self.queue.get()
            if event is _END:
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
            if event is not _END:
                self.deliver(event)
        for name, sink in list(self.sinks.items()):
            try:
                sink.close()
            except Exception as exc:
                self._detach(name, exc)


# --- the engine -----------------------------------------------------------------------------


@dataclass
class Outcome:
    state: State
    summary: dict[str, Any]
    error: str | None = None


class Engine:
    """Runs one stage graph into one run directory."""

    def __init__(
        self,
        graph: StageGraph,
        run_dir: str | Path,
        clock: clocks.Clock,
        *,
        resume: bool = False,
        force: bool = False,
        progress: Progress | None = None,
    ) -> None:
        self.graph = graph
        self.run_dir = Path(run_dir)
        self.clock = clock
        self.resume = resume
        self.force = force
        self.progress = progress or Progress(enabled=False)
        self.state = State.IDLE
        self.devices: dict[str, DeviceGuard] = {}
        self.effector: Any = None
        self.store: Store = None  # type: ignore[assignment]
        self.info: RunInfo = None  # type: ignore[assignment]
        self.hub = SinkHub({})
        self.analysis = AnalysisHub({}, self.publish, clock.now, self._committed)
        self._pause = asyncio.Event()
        self._resume = asyncio.Event()
        self._stop_requested = False
        self._stopped = asyncio.Event()
        self._stages_task: asyncio.Task | None = None
        self.on_pause: Callable[[], Awaitable[str]] | None = None  # returns "resume" or "stop"
        self.recorded = 0

    # -- control (safe to call from signal handlers on the loop) --

    def request_pause(self) -> None:
        if self.state is State.RUNNING:
            self._pause.set()

    def request_stop(self) -> None:
        """Stop at the next safe point."""
        self._stop_requested = True
        self._stopped.set()
        self._resume.set()

    async def wait_stop(self) -> None:
        """Return once a stop has been requested."""
        await self._stopped.wait()

    def stop_now(self) -> None:
        """Stop at once: cancel every stage; the make-safe sequence still runs."""
        self._stop_requested = True
        self._stopped.set()
        self.state = State.STOPPING
        self._resume.set()
        if self._stages_task and not self._stages_task.done():
            self._stages_task.cancel()

    async def checkpoint(self) -> None:
        if self._stop_requested:
            raise StopRun()
        if not self._pause.is_set():
            return
        self.state = State.PAUSED
        await self.make_safe("pause")
        if self.on_pause is not None:
            self.progress.suspend()
            try:
                choice = await self.on_pause()
            finally:
                self.progress.resume()
        else:
            self._resume.clear()
            await self._resume.wait()
            choice = "stop" if self._stop_requested else "resume"
        self._pause.clear()
        if choice == "stop" or self._stop_requested:
            self._stop_requested = True
            raise StopRun()
        self.state = State.RUNNING

    # -- data --

    def publish(self, event: Event) -> None:
        self.hub.put(event)

    async def record(self, batch: str, m: Measurement) -> None:
        if self.effector is not None:
            self.effector.schema.check(m)
        m.t_sim = m.t_sim or self.clock.now()
        m.t_wall = m.t_wall or time.time()
        self.store.record(batch, m)  # committed before anything else happens
        self.recorded += 1
        self.graph.registry.hook.labflow_measurement_stored(run=self.info, measurement=m)
        self.progress.advance(self.clock.now())
        self.publish(Event("measurement", {"batch": batch, "measurement": m}, self.clock.now()))
        self.analysis.measured(batch, m)

    def _committed(self, batch: str) -> list[Measurement]:
        return self.store.measurement_objects(batch)

    # -- make safe --

    async def make_safe(self, reason: str) -> list[str]:
        """Effector first (it knows its order), then every make-safe hook; errors are kept."""
        problems: list[str] = []
        steps: list[tuple[str, Callable[[], Any]]] = []
        if self.effector is not None and hasattr(self.effector, "make_safe"):
            steps.append(("effector", self.effector.make_safe))
        steps.append(("hooks", lambda: self._hook_make_safe(reason)))
        for name, step in steps:
            try:
                async with self.clock.timeout(MAKE_SAFE_TIMEOUT_S):
                    result = step()
                    if inspect.isawaitable(result):
                        await result
            except Exception as exc:
                log.error("make-safe (%s) failed: %s", name, exc)
                problems.append(f"{name}: {exc}")
        return problems

    async def _hook_make_safe(self, reason: str) -> None:
        for result in self.graph.registry.hook.labflow_make_safe(run=self.info, reason=reason):
            if inspect.isawaitable(result):
                await result

    # -- running --

    def _open_store(self) -> None:
        recipe = self.graph.loaded
        sync = recipe.recipe.output.synchronous
        self.store = Store(self.run_dir, sync)
        old = self.store.meta("recipe_hash")
        if self.resume and old is not None:
            if old != recipe.hash and not self.force:
                raise StopRunSetup(
                    f"{self.run_dir}: the recipe changed since this run started "
                    "(use --force to resume anyway)"
                )
            return
        if old is not None:
            raise StopRunSetup(f"{self.run_dir} already holds a run; use --resume")
        # A new run, or one killed before its metadata was written: record what it is.
        plugins = sorted({e.plugin for e in self.graph.registry.rows()})
        self.store.set_meta(
            recipe_text=recipe.text,
            recipe_hash=recipe.hash,
            recipe_source=recipe.source,
            labflow_version=__version__,
            plugins=_plugin_versions(plugins),
            started=time.time(),
            seed=recipe.recipe.seed,
            name=recipe.recipe.name,
        )

    async def _open_devices(self, stack: AsyncExitStack) -> None:
        recipe = self.graph.recipe
        for name, spec in recipe.devices.items():
            factory = self.graph.registry.get("device", spec.plugin)
            params = resolve_addresses(spec.params, self.devices)
            device = instantiate(factory, params)
            if hasattr(device, "open"):
                await device.open()
            if hasattr(device, "close"):
                stack.push_async_callback(_maybe_await, device.close)
            self.devices[name] = DeviceGuard(name, device)
        if recipe.effector:
            roles = {role: self.devices[dev] for role, dev in recipe.effector.devices.items()}
            self.effector = instantiate(self.graph.effector_factory, recipe.effector.params, roles)

    def _open_sinks(self) -> None:
        sinks = {}
        for i, spec in enumerate(self.graph.recipe.stream.sinks):
            factory = self.graph.registry.get("sink", spec.plugin)
            try:
                sinks[f"{spec.plugin}#{i}"] = instantiate(factory, spec.params, self.info)
            except Exception as exc:  # a viewer that cannot start never stops the run
                log.warning("sink %s could not start: %s", spec.plugin, exc)
                self.hub.detached[spec.plugin] = str(exc)
        self.hub.sinks.update(sinks)

    def _open_analysers(self) -> None:
        for i, spec in enumerate(self.graph.recipe.analysis):
            factory = self.graph.registry.get("analyser", spec.plugin)
            self.analysis.analysers[f"{spec.plugin}#{i}"] = instantiate(factory, spec.params)

    async def run(self) -> Outcome:
        """Run the graph to the end, a stop or a failure; always make safe; write the summary."""
        wall0 = time.monotonic()
        sim0 = self.clock.now()
        self._open_store()
        self.store.begin_session()
        self.state = State.RUNNING
        outcome, error = State.FINISHED, None
        async with AsyncExitStack() as stack:
            try:
                await self._start(stack)
                sink_task = asyncio.create_task(self.hub.serve())
                self.progress.start()
                self._stages_task = asyncio.create_task(self._run_stages())
                try:
                    await self._stages_task
                except asyncio.CancelledError:
                    task = asyncio.current_task()
                    if not self._stop_requested or (task and task.cancelling()):
                        raise
                    outcome = State.STOPPED
                finally:
                    await self.analysis.drain()
                    self.hub.finish()
                    await sink_task
            except Exception as exc:
                outcome, error = _classify(exc)
            finally:
                self.progress.stop()
                if outcome is not State.FINISHED:
                    self.state = State.STOPPING
                problems = await asyncio.shield(self.make_safe(outcome.value))
                if problems and outcome is State.FAILED and error is None:
                    error = "; ".join(problems)
                self.hub.close()
        self.state = outcome
        self.analysis.write(self.run_dir)
        self.store.end_session(time.monotonic() - wall0, self.clock.now() - sim0, outcome.value)
        summary = self.summary(outcome, error)
        self.graph.registry.hook.labflow_run_finished(run=self.info, summary=summary)
        self.store.close()
        return Outcome(outcome, summary, error)

    async def _start(self, stack: AsyncExitStack) -> None:
        self.info = RunInfo(
            self.run_dir,
            self.graph.recipe.name,
            self.graph.recipe.seed,
            MeasurementSchema(),
            {"resumed": self.resume},
        )
        await self._open_devices(stack)
        if self.effector is not None:
            self.info.schema = self.effector.schema
        self.store.save_schema(self.info.schema)
        self._open_sinks()
        self._open_analysers()
        self.graph.registry.hook.labflow_run_started(run=self.info)
        self.publish(Event("run_started", {"run_dir": str(self.run_dir)}, self.clock.now()))

    async def _run_stages(self) -> None:
        nodes = self.graph.nodes
        queues = [asyncio.Queue(QUEUE_SIZE) for _ in range(len(nodes) - 1)]
        async with asyncio.TaskGroup() as tg:
            for i, node in enumerate(nodes):
                inbox = queues[i - 1] if i > 0 else None
                outbox = queues[i] if i < len(queues) else None
                tg.create_task(self._run_stage(node, inbox, outbox), name=node.label)

    async def _run_stage(
        self, node: StageNode, inbox: asyncio.Queue | None, outbox: asyncio.Queue | None
    ) -> None:
        ctx = StageContext(self, node)
        ctx._outbox = outbox

        async def emit(item: Any) -> None:
            if outbox is not None:
                await outbox.put(item)

        reader = _Inbox(inbox) if inbox is not None else None
        try:
            await node.stage.run(ctx, reader, emit)
            if reader is not None:  # let an upstream stage finish even if we stopped reading
                async for _ in reader:
                    pass
        except (StopRun, asyncio.CancelledError):
            raise
        except Exception as exc:
            raise StageError(f"stage '{node.label}' failed: {_one_line(exc)}") from exc
        finally:
            if outbox is not None:
                try:
                    outbox.put_nowait(_END)
                except asyncio.QueueFull:
                    await outbox.put(_END)

    def summary(self, outcome: State, error: str | None) -> dict[str, Any]:
        counts = self.store.counts()
        wall, sim = self.store.totals()
        hours = (sim if self.clock.simulated else wall) / 3600
        summary: dict[str, Any] = {
            **counts,
            "wall_s": round(wall, 3),
            "sim_s": round(sim, 3),
            "per_hour": round(counts["measurements"] / hours, 2) if hours > 0 else 0.0,
            "state": outcome.value,
            "simulated": self.clock.simulated,
            "time_scale": self.clock.time_scale,
        }
        # Why each pose that was not simply measured is not: a tally by reason, with the
        # numbers in a reason (distances, heights) blanked so that like reasons count together.
        reasons: dict[str, int] = {}
        rows = self.store.db.execute(
            "SELECT status, COALESCE(reason, ''), COUNT(*) FROM measurements "
            "WHERE status != 'measured' GROUP BY status, reason"
        )
        for status, reason, n in rows:
            text = re.sub(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", "#", reason)
            text = text or "no reason given"
            key = text if text.startswith(status) else f"{status}: {text}"
            reasons[key] = reasons.get(key, 0) + int(n)
        summary["reasons"] = dict(sorted(reasons.items()))
        if error:
            summary["error"] = error
        if self.hub.detached:
            summary["detached_sinks"] = self.hub.detached
        if self.analysis.detached:
            summary["detached_analysers"] = self.analysis.detached
        return summary


ADDRESS_REF = re.compile(r"\$\{([A-Za-z_][\w-]*)\.([\w-]+)\}")


def resolve_addresses(params: Any, devices: dict[str, DeviceGuard]) -> Any:
    """Replace ``${device.key}`` in string params with ``devices[device].addresses[key]``.

    This is how a recipe points real drivers at simulators it started in-process: the
    simulated lab is a device declared first, and its ``addresses`` (ports, VISA resources)
    are only known once it is open.
    """
    if isinstance(params, dict):
        return {k: resolve_addresses(v, devices) for k, v in params.items()}
    if isinstance(params, list):
        return [resolve_addresses(v, devices) for v in params]
    if not isinstance(params, str):
        return params

    def lookup(match: re.Match) -> str:
        device, key = match.groups()
        if device not in devices:
            raise StageError(f"'{match.group(0)}': device '{device}' is not open yet")
        addresses = getattr(devices[device].unwrapped, "addresses", None) or {}
        if key not in addresses:
            raise StageError(f"'{match.group(0)}': device '{device}' has no address '{key}'")
        return str(addresses[key])

    return ADDRESS_REF.sub(lookup, params)


class StopRunSetup(Exception):
    """The run cannot start as asked (e.g. resuming a run whose recipe changed)."""


def _leaves(exc: BaseException) -> list[BaseException]:
    if isinstance(exc, BaseExceptionGroup):
        return [leaf for e in exc.exceptions for leaf in _leaves(e)]
    return [exc]


def _classify(exc: BaseException) -> tuple[State, str | None]:
    """Stopped when every failure is a requested stop; otherwise failed, with the first cause."""
    leaves = _leaves(exc)
    real = [e for e in leaves if not isinstance(e, StopRun)]
    if not real:
        return State.STOPPED, None
    return State.FAILED, _one_line(real[0])


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


async def _maybe_await(fn: Callable[[], Any]) -> None:
    result = fn()
    if inspect.isawaitable(result):
        await result


def _plugin_versions(names: Sequence[str]) -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, packages_distributions, version

    dists = packages_distributions()
    out = {}
    for name in names:
        dist = (dists.get(name) or [name])[0]
        try:
            out[name] = version(dist)
        except PackageNotFoundError:
            out[name] = "unknown"
    return out
