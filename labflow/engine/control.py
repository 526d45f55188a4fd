"""Run control: the run's state, pause and stop requests, and the one pause gate.

The state machine follows Bluesky's RunEngine::

    idle -> running <-> paused
    running | paused -> stopping -> stopped | failed
    running -> finished

Only :class:`RunControl` changes the state, and it refuses any other transition.

A pause is one event for the whole run, however many stages reach a safe point while it is
pending: the first stage to arrive makes the lab safe once and asks once (``on_pause``); every
other stage waits at its checkpoint until the answer, then all go on, or all stop.
"""

from __future__ import annotations

import asyncio
import enum
from collections.abc import Awaitable, Callable
from typing import Any

from labflow.progress import Progress


class State(enum.Enum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPING = "stopping"
    FINISHED = "finished"
    STOPPED = "stopped"
    FAILED = "failed"


TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.RUNNING}),
    State.RUNNING: frozenset({State.PAUSED, State.STOPPING, State.FINISHED}),
    State.PAUSED: frozenset({State.RUNNING, State.STOPPING}),
    State.STOPPING: frozenset({State.STOPPED, State.FAILED}),
    State.FINISHED: frozenset(),
    State.STOPPED: frozenset(),
    State.FAILED: frozenset(),
}

# What a pause prompt answers.
PauseAnswer = Callable[[], Awaitable[str]]  # returns "resume" or "stop"


class StopRun(Exception):
    """Raised at a safe point once a stop was requested."""


class IllegalTransition(RuntimeError):
    """A state change the run's state machine does not allow (a bug, never user input)."""


class RunControl:
    """Owns the run's state and its pause and stop requests.

    ``make_safe(reason)`` is what a pause runs before it asks; ``on_pause`` asks (None: wait
    for :meth:`request_resume` or a stop). Requests are safe to make from signal handlers on
    the run's loop.
    """

    def __init__(
        self, make_safe: Callable[[str], Awaitable[Any]], progress: Progress | None = None
    ) -> None:
        self._make_safe = make_safe
        self._progress = progress or Progress(enabled=False)
        self._state = State.IDLE
        self.on_pause: PauseAnswer | None = None
        self._pause_requested = False
        self._stop_requested = False
        self._stop_event = asyncio.Event()
        self._resume_event = asyncio.Event()
        self._gate: asyncio.Event | None = None  # set while one stage holds the pause
        self._task: asyncio.Task[Any] | None = None

    # -- state --

    @property
    def state(self) -> State:
        return self._state

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def _to(self, state: State) -> None:
        if state is self._state:
            return
        if state not in TRANSITIONS[self._state]:
            raise IllegalTransition(f"run state {self._state.value} -> {state.value}")
        self._state = state

    def start(self) -> None:
        """The run is under way."""
        self._to(State.RUNNING)

    def attach(self, stages: asyncio.Task[Any]) -> None:
        """The task running every stage: :meth:`stop_now` cancels it."""
        self._task = stages

    def stopping(self) -> None:
        """The run is winding down short of a clean finish (stopped or failed)."""
        self._to(State.STOPPING)

    def end(self, outcome: State) -> None:
        """The run ended as ``outcome``; anything but a clean finish goes through stopping."""
        if outcome is not State.FINISHED:
            self.stopping()
        self._to(outcome)

    # -- requests --

    def request_pause(self) -> None:
        """Pause at the next safe point (ignored unless running)."""
        if self._state is State.RUNNING:
            self._pause_requested = True

    def request_resume(self) -> None:
        """Answer a pause that has no prompt: go on."""
        self._resume_event.set()

    def request_stop(self) -> None:
        """Stop at the next safe point."""
        self._stop_requested = True
        self._stop_event.set()
        self._resume_event.set()

    def stop_now(self) -> None:
        """Stop at once: cancel every stage; the make-safe sequence still runs."""
        self.request_stop()
        if self._state in (State.RUNNING, State.PAUSED):
            self._to(State.STOPPING)
        if self._task is not None and not self._task.done():
            self._task.cancel()

    async def wait_stop(self) -> None:
        """Return once a stop has been requested."""
        await self._stop_event.wait()

    # -- the safe point every stage passes --

    async def checkpoint(self) -> None:
        """Wait here while paused; raise :class:`StopRun` once stopping."""
        if self._stop_requested:
            raise StopRun()
        if not self._pause_requested:
            return
        if self._gate is not None:  # another stage holds the pause: wait for its answer
            await self._gate.wait()
        else:
            self._gate = asyncio.Event()
            try:
                await self._hold_pause()
            finally:
                gate, self._gate = self._gate, None
                self._pause_requested = False
                gate.set()
        if self._stop_requested:
            raise StopRun()

    async def _hold_pause(self) -> None:
        self._to(State.PAUSED)
        await self._make_safe("pause")
        if self.on_pause is not None:
            self._progress.suspend()
            try:
                choice = await self.on_pause()
            finally:
                self._progress.resume()
        else:
            self._resume_event.clear()
            await self._resume_event.wait()
            choice = "stop" if self._stop_requested else "resume"
        if choice == "stop" or self._stop_requested:
            self.request_stop()
            self._to(State.STOPPING)
        else:
            self._to(State.RUNNING)
