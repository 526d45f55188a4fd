"""Real time, or simulated time that counts only what the devices model.

Simulated time is an event loop whose ``time()`` is virtual. Virtual time never moves while
the host computes: it jumps to the next timer only once the loop has been idle, with no I/O
arriving, for a short wall-clock grace. So a simulated run's duration is the sum of the modelled
device times (motion, integration, settling) on its critical path, the same at any
``time_scale``, and a day-long campaign runs in minutes.

Everything on the loop sees the same clock: ``asyncio.sleep``, ``asyncio.wait_for`` and
``loop.call_later`` are virtual under a :class:`SimClock`. Devices and simulators model a
duration with ``await clock.sleep(dt)`` (or plain ``asyncio.sleep``).

Work handed to a thread (``loop.run_in_executor``, ``asyncio.to_thread``: e.g. a blocking VISA
call) is host processing too: while such a job is in flight, virtual time waits for it, unless
a simulated device is mid-request (inside :meth:`Clock.busy`), which is what the thread may be
waiting on. A simulator wraps its handling of one request in ``busy()``.

Deadlines (command timeouts) go through :meth:`Clock.timeout`. Under simulation they are not
jump targets: virtual time reaches a deadline only after ``stall_s`` of wall time with nothing
else to do, so a loopback byte that is late under load can never fire a timeout early, while a
device that really stopped answering still times out.
"""

from __future__ import annotations

import asyncio
import contextvars
import selectors
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from concurrent.futures import Executor
from contextlib import asynccontextmanager, contextmanager
from typing import Any, TypeVar, TypeVarTuple, Unpack

T = TypeVar("T")
Ts = TypeVarTuple("Ts")

_current: contextvars.ContextVar[Clock] = contextvars.ContextVar("labflow_clock")


def get() -> Clock:
    """The clock of the running labflow loop (a real one if none was set)."""
    try:
        return _current.get()
    except LookupError:
        clock = RealClock()
        _current.set(clock)
        return clock


class Clock:
    """The interface both clocks share."""

    simulated = False
    time_scale = 1.0

    def now(self) -> float:
        """Seconds on this clock since the loop started (virtual under simulation)."""
        return asyncio.get_running_loop().time() - self._t0

    async def sleep(self, seconds: float) -> None:
        """Model a duration: real seconds, or simulated ones."""
        await asyncio.sleep(max(0.0, seconds))

    def timeout(self, seconds: float) -> Any:
        """An async context manager raising ``TimeoutError`` after ``seconds`` on this clock."""
        return asyncio.timeout(seconds)

    @contextmanager
    def busy(self) -> Iterator[None]:
        """Mark a simulated device as serving a request (a no-op on the real clock)."""
        loop = asyncio.get_running_loop()
        if not isinstance(loop, _SimLoop):
            yield
            return
        loop.busy += 1
        try:
            yield
        finally:
            loop.busy -= 1

    def new_loop(self) -> asyncio.AbstractEventLoop:
        return asyncio.new_event_loop()

    def run(self, main: Callable[[], Awaitable[T]]) -> T:
        """Run ``main()`` to completion on a fresh loop driven by this clock."""
        loop = self.new_loop()
        token = _current.set(self)
        try:
            asyncio.set_event_loop(loop)
            self._t0 = loop.time()
            return loop.run_until_complete(_as_task(main))
        finally:
            try:
                _cancel_all(loop)
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.run_until_complete(loop.shutdown_default_executor())
            finally:
                asyncio.set_event_loop(None)
                loop.close()
                _current.reset(token)

    _t0 = 0.0


async def _as_task(main: Callable[[], Awaitable[T]]) -> T:
    return await main()


def _cancel_all(loop: asyncio.AbstractEventLoop) -> None:
    tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
    for t in tasks:
        t.cancel()
    if tasks:
        loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))


class RealClock(Clock):
    """Wall-clock time: for real benches."""


class SimClock(Clock):
    """Virtual time advanced by an idle event loop; ``time_scale`` sim seconds per wall second.

    ``time_scale=math.inf`` runs as fast as the host allows.
    """

    simulated = True

    def __init__(self, time_scale: float = 1000.0, grace_s: float = 0.002, stall_s: float = 0.5):
        if not time_scale > 0:
            raise ValueError("time scale must be positive")
        self.time_scale = float(time_scale)
        self.grace_s = grace_s
        self.stall_s = stall_s
        self.loop: _SimLoop | None = None

    def new_loop(self) -> asyncio.AbstractEventLoop:
        self.loop = _SimLoop(self)
        return self.loop

    def timeout(self, seconds: float) -> Any:
        return self._deadline(seconds)

    @asynccontextmanager
    async def _deadline(self, seconds: float) -> AsyncIterator[None]:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        fired = False

        def fire() -> None:
            nonlocal fired
            fired = True
            task.cancel()

        handle = loop.call_at(loop.time() + max(0.0, seconds), fire)
        deadlines: set[asyncio.TimerHandle] = getattr(loop, "deadlines", set())
        deadlines.add(handle)
        try:
            yield
        except asyncio.CancelledError:
            if fired and task.uncancel() == 0:
                raise TimeoutError(f"no answer within {seconds:.3g} s") from None
            raise
        finally:
            handle.cancel()
            deadlines.discard(handle)


class _VirtualSelector(selectors.BaseSelector):
    """Wraps the real selector: waits for I/O briefly, then advances virtual time."""

    def __init__(self, clock: SimClock) -> None:
        self._real = selectors.DefaultSelector()
        self._clock = clock
        self.loop: _SimLoop | None = None

    # -- delegation --
    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._real.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.modify(fileobj, events, data)

    def get_map(self) -> Any:
        return self._real.get_map()

    def close(self) -> None:
        self._real.close()

    # -- the clock --
    def select(self, timeout: float | None = None) -> list:
        loop = self.loop
        if timeout is not None and timeout <= 0 or loop is None:
            return self._real.select(timeout)
        target, is_deadline = loop.next_jump()
        if target is None:
            return self._real.select(None)  # nothing scheduled: only I/O can wake us
        clock = self._clock
        events = self._real.select(clock.grace_s)
        if events:
            return events
        if loop.threads and not loop.busy:
            # A thread is working outside the loop and no device is serving it: its work takes
            # no virtual time. (After stall_s, go on anyway: nothing must wait forever.)
            events = self._real.select(clock.stall_s)
            if events:
                return events
        gap = max(0.0, target - loop.virtual)
        wall = clock.stall_s if is_deadline else gap / clock.time_scale - clock.grace_s
        if wall > 0 or is_deadline:
            events = self._real.select(max(0.0, wall))
            if events:
                return events
        loop.virtual = max(loop.virtual, target)
        return []


class _SimLoop(asyncio.SelectorEventLoop):
    """An event loop on virtual time (see :class:`SimClock`)."""

    def __init__(self, clock: SimClock) -> None:
        selector = _VirtualSelector(clock)
        self.virtual = 0.0
        self.deadlines: set[asyncio.TimerHandle] = set()
        self.threads = 0  # executor jobs in flight
        self.busy = 0  # simulated devices serving a request
        super().__init__(selector)
        selector.loop = self
        self.wall_start = time.monotonic()

    def time(self) -> float:
        return self.virtual

    def run_in_executor(
        self, executor: Executor | None, func: Callable[[Unpack[Ts]], T], *args: *Ts
    ) -> asyncio.Future[T]:
        future = super().run_in_executor(executor, func, *args)
        self.threads += 1

        def done(_: Any) -> None:
            self.threads -= 1

        future.add_done_callback(done)
        return future

    def next_jump(self) -> tuple[float | None, bool]:
        """The earliest timer to jump to, preferring any that is not a deadline."""
        earliest_deadline = None
        scheduled = self._scheduled  # type: ignore[attr-defined]  # asyncio's timer heap
        for handle in sorted(scheduled, key=lambda h: h.when()):
            if handle.cancelled():
                continue
            if handle in self.deadlines:
                if earliest_deadline is None:
                    earliest_deadline = handle.when()
                continue
            return handle.when(), False
        return earliest_deadline, earliest_deadline is not None


def make(simulated: bool, time_scale: float | None = None) -> Clock:
    """The clock a run asks for."""
    if simulated:
        return SimClock(time_scale if time_scale is not None else 1000.0)
    if time_scale not in (None, 1.0):
        raise ValueError("--time-scale applies only to simulated runs")
    return RealClock()
