"""The run itself: open the store, the devices and the sinks, run every stage, make safe.

Every stage is a task in one ``TaskGroup``, joined to the next by a bounded queue; one stage's
failure cancels the rest, and the make-safe sequence always runs, after a clean finish too.
"""

from __future__ import annotations

import asyncio
import difflib
import inspect
import logging
import time
from collections.abc import Awaitable, Callable, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labflow import __version__
from labflow import clock as clocks
from labflow.analysis import AnalysisHub
from labflow.engine.context import END, EngineContext, Inbox
from labflow.engine.control import PauseAnswer, RunControl, State, StopRun
from labflow.engine.graph import StageGraph, StageNode
from labflow.engine.guards import DeviceGuard
from labflow.engine.sinks import SinkHub
from labflow.errors import RunAlreadyFinished, StageError, StopRunSetup
from labflow.plugins import instantiate
from labflow.progress import Progress
from labflow.protocols import (
    Closable,
    EndEffector,
    Event,
    MakesSafe,
    Measurement,
    MeasurementSchema,
    Openable,
    RunInfo,
    Sink,
    StageContext,
)
from labflow.recipe import resolve_addresses
from labflow.store import Store

log = logging.getLogger("labflow.engine")

QUEUE_SIZE = 8
MAKE_SAFE_TIMEOUT_S = 30.0
DIFF_LINES = 6  # changed recipe lines shown when a resume is refused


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
        shared: bool = False,
    ) -> None:
        self.graph = graph
        self.run_dir = Path(run_dir)
        self.clock = clock
        self.resume = resume
        self.force = force
        self.shared = shared  # a run that stations share: one finished session is not the end
        self.progress = progress or Progress(enabled=False)
        self.control = RunControl(self.make_safe, self.progress)
        self.devices: dict[str, DeviceGuard] = {}
        self.effector: EndEffector | None = None
        self.store: Store = None  # type: ignore[assignment]  # opened by run()
        self.info: RunInfo = None  # type: ignore[assignment]  # made by run()
        self.hub = SinkHub({})
        self.analysis = AnalysisHub({}, self.publish, clock.now, self._committed)
        self.recorded = 0

    # -- control: the run's state is the controller's (safe to call from signal handlers) --

    @property
    def state(self) -> State:
        return self.control.state

    @property
    def on_pause(self) -> PauseAnswer | None:
        """Asks resume-or-stop once the lab is safe at a pause; returns "resume" or "stop"."""
        return self.control.on_pause

    @on_pause.setter
    def on_pause(self, answer: PauseAnswer | None) -> None:
        self.control.on_pause = answer

    def request_pause(self) -> None:
        self.control.request_pause()

    def request_stop(self) -> None:
        """Stop at the next safe point."""
        self.control.request_stop()

    def stop_now(self) -> None:
        """Stop at once: cancel every stage; the make-safe sequence still runs."""
        self.control.stop_now()

    async def wait_stop(self) -> None:
        """Return once a stop has been requested."""
        await self.control.wait_stop()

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
        if isinstance(self.effector, MakesSafe):
            steps.append(("effector", self.effector.make_safe))
        steps.append(("hooks", lambda: self._hook_make_safe(reason)))
        for name, step in steps:
            try:
                async with self.clock.timeout(MAKE_SAFE_TIMEOUT_S):
                    await _maybe_await(step)
            except Exception as exc:
                log.error("make-safe (%s) failed: %s", name, exc)
                problems.append(f"{name}: {exc}")
        return problems

    async def _hook_make_safe(self, reason: str) -> None:
        for result in self.graph.registry.hook.labflow_make_safe(run=self.info, reason=reason):
            if inspect.isawaitable(result):
                await result

    # -- setting up --

    def _open_store(self) -> None:
        recipe = self.graph.loaded
        output = recipe.recipe.output
        self.store = Store(self.run_dir, output.synchronous, output.store)
        try:
            self._check_store()
        except BaseException:
            self.store.close()
            raise

    def _check_store(self) -> None:
        recipe = self.graph.loaded
        old = self.store.meta("recipe_hash")
        if self.resume and old is not None:
            if old != recipe.hash and not self.force:
                diff = recipe_diff(self.store.meta("recipe_text") or "", recipe.text)
                raise StopRunSetup(
                    f"{self.run_dir}: the recipe changed since this run started:\n{diff}\n"
                    "resume anyway with --force (what was measured stays), "
                    "or start a new run without --resume"
                )
            # The same recipe has nothing left to do; a changed one, forced, may have.
            if (old == recipe.hash and not self.shared
                    and self.store.last_outcome() == State.FINISHED.value):
                n = self.store.counts()["measurements"]
                raise RunAlreadyFinished(
                    f"{self.run_dir}: this run already finished ({n} measurements); "
                    "nothing to resume"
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
            if isinstance(device, Openable):
                await device.open()
            if isinstance(device, Closable):
                stack.push_async_callback(_maybe_await, device.close)
            self.devices[name] = DeviceGuard(name, device)
        if recipe.effector and self.graph.effector_factory is not None:
            roles = {role: self.devices[dev] for role, dev in recipe.effector.devices.items()}
            self.effector = instantiate(self.graph.effector_factory, recipe.effector.params, roles)

    def _open_sinks(self) -> None:
        sinks: dict[str, Sink] = {}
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

    def session_begun(self, session: int) -> None:
        """A subclass's hook: the store session ``session`` has begun, on the running loop,
        and nothing is open yet (a lab's station records which session it runs). A raise
        fails the run before any device opens; ``stop_now`` stops it there."""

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

    # -- running --

    async def run(self) -> Outcome:
        """Run the graph to the end, a stop or a failure; always make safe; write the summary."""
        wall0 = time.monotonic()
        sim0 = self.clock.now()
        self._open_store()
        session = self.store.begin_session()
        self.control.start()
        outcome: State = State.FINISHED
        error: str | None = None
        async with AsyncExitStack() as stack:
            try:
                self.session_begun(session)
                await self._start(stack)
                sink_task = asyncio.create_task(self.hub.serve())
                self.progress.start()
                stages = asyncio.create_task(self._run_stages())
                self.control.attach(stages)
                try:
                    await stages
                except asyncio.CancelledError:
                    task = asyncio.current_task()
                    if not self.control.stop_requested or (task and task.cancelling()):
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
                    self.control.stopping()
                problems = await asyncio.shield(self.make_safe(outcome.value))
                if problems and outcome is State.FAILED and error is None:
                    error = "; ".join(problems)
                self.hub.close()
        self.control.end(outcome)
        self.analysis.write(self.run_dir)
        self.store.end_session(time.monotonic() - wall0, self.clock.now() - sim0, outcome.value)
        summary = self.summary(outcome, error)
        self.graph.registry.hook.labflow_run_finished(run=self.info, summary=summary)
        self.store.close()
        return Outcome(outcome, summary, error)

    async def _run_stages(self) -> None:
        nodes = self.graph.nodes
        queues: list[asyncio.Queue[Any]] = [asyncio.Queue(QUEUE_SIZE) for _ in nodes[1:]]
        async with asyncio.TaskGroup() as tg:
            for i, node in enumerate(nodes):
                inbox = queues[i - 1] if i > 0 else None
                outbox = queues[i] if i < len(queues) else None
                tg.create_task(self._run_stage(node, inbox, outbox), name=node.label)

    async def _run_stage(
        self, node: StageNode, inbox: asyncio.Queue[Any] | None, outbox: asyncio.Queue[Any] | None
    ) -> None:
        ctx: StageContext = EngineContext(self, node, outbox)  # (mypy checks it conforms)

        async def emit(item: Any) -> None:
            if outbox is not None:
                await outbox.put(item)

        reader = Inbox(inbox) if inbox is not None else None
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
                    outbox.put_nowait(END)
                except asyncio.QueueFull:
                    await outbox.put(END)

    def summary(self, outcome: State, error: str | None) -> dict[str, Any]:
        counts = self.store.counts()
        wall, sim = self.store.totals()
        hours = (sim if self.clock.simulated else wall) / 3600
        summary: dict[str, Any] = {
            **counts,
            "flagged_films": self.analysis.flagged_films(),
            "flagged": counts["flagged_contacts"],  # the old name: an alias for one release
            "wall_s": round(wall, 3),
            "sim_s": round(sim, 3),
            "per_hour": round(counts["measurements"] / hours, 2) if hours > 0 else 0.0,
            "state": outcome.value,
            "simulated": self.clock.simulated,
            "time_scale": self.clock.time_scale,
            "reasons": self.store.reasons(),
            **self.store.slide_records(),  # e.g. each slide's registration on the bed
        }
        summarize = getattr(self.effector, "summarize", None)
        if summarize is not None:  # the effector's own counts, from every stored measurement
            extra = summarize(self.store.measurements())
            summary.update({k: v for k, v in extra.items() if k not in summary})
        if error:
            summary["error"] = error
        if self.hub.detached:
            summary["detached_sinks"] = self.hub.detached
        if self.analysis.detached:
            summary["detached_analysers"] = self.analysis.detached
        return summary


def recipe_diff(old: str, new: str, limit: int = DIFF_LINES) -> str:
    """The changed lines between two recipe texts, indented, at most ``limit`` of them."""
    changed = [
        line
        for line in difflib.unified_diff(old.splitlines(), new.splitlines(), lineterm="", n=0)
        if not line.startswith(("---", "+++", "@@"))
    ]
    if not changed:
        return "  (only whitespace or line endings differ)"
    shown = [f"  {line}" for line in changed[:limit]]
    if len(changed) > limit:
        shown.append(f"  ... and {len(changed) - limit} more changed lines")
    return "\n".join(shown)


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


async def _maybe_await(fn: Callable[[], Awaitable[Any] | Any]) -> None:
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
