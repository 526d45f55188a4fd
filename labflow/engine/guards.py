"""Device guards: no device is ever commanded by two tasks at once.

Every device the engine opens is wrapped in a :class:`DeviceGuard`, so that each of its
coroutine methods holds that device's lock.
"""

from __future__ import annotations

import asyncio
import functools
import inspect
from typing import Any

from labflow.protocols import SeparatelyGuarded


class DeviceGuard:
    """Wraps a device so each coroutine method runs under the device's owner lock.

    The lock is re-entrant for the task that holds it, so a method may call another one, and
    :meth:`hold` lets one task keep the device across several calls.

    A device made of independent parts (:class:`~labflow.protocols.SeparatelyGuarded`) names
    the methods that drive other parts; each of those runs under a lock of its own instead.
    (The simulated lab presents the next slide to the camera while the bed still holds the
    last one.)
    """

    def __init__(self, name: str, device: Any) -> None:
        self._name, self._device = name, device
        self._lock = asyncio.Lock()
        self._owner: asyncio.Task[Any] | None = None
        self._depth = 0
        self._part_locks: dict[str, asyncio.Lock] = {}
        self._parts = set(device.separately_guarded) if isinstance(
            device, SeparatelyGuarded
        ) else set()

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
        if attr in self._parts:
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
