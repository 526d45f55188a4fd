"""A simulated lab served from a background thread, so a test's drivers reach it over the wire.

The lab is whatever device plugin the name gives (``sim-lab`` by default): it runs on its own
event loop under a simulated clock, exactly like ``labflow sim serve`` but in-process, and its
``addresses`` are the ports and VISA resources a driver opens.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")


class LabServer:
    """``start()`` opens the lab on its own thread; ``stop()`` closes it."""

    def __init__(self, params: dict[str, Any] | None = None, plugin: str = "sim-lab",
                 time_scale: float = 50.0) -> None:
        self.params = {"truth_maps": False, **(params or {})}
        self.plugin, self.time_scale = plugin, time_scale
        self.lab: Any = None
        self.addresses: dict[str, str] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopped: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    def start(self, timeout_s: float = 60.0) -> LabServer:
        from labflow.engine import instantiate
        from labflow.plugins import get_registry

        self.lab = instantiate(get_registry().get("device", self.plugin), dict(self.params))
        if hasattr(self.lab, "in_process"):
            self.lab.in_process = False  # its clients live on another thread
        ready: Future[None] = Future()
        self._thread = threading.Thread(target=self._serve, args=(ready,), daemon=True,
                                        name=f"{self.plugin}-server")
        self._thread.start()
        ready.result(timeout_s)  # re-raises whatever stopped the lab from opening
        self.addresses = dict(self.lab.addresses)
        return self

    def _serve(self, ready: Future[None]) -> None:
        from labflow import clock as clocks

        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stopped = asyncio.Event()
            try:
                await self.lab.open()
            except BaseException as exc:
                ready.set_exception(exc)
                return
            ready.set_result(None)
            try:
                await self._stopped.wait()
            finally:
                await self.lab.close()

        try:
            clocks.SimClock(self.time_scale).run(main)
        except BaseException as exc:  # pragma: no cover - reported through ready
            if not ready.done():
                ready.set_exception(exc)

    def call(self, fn: Callable[[], Coroutine[Any, Any, T]], timeout_s: float = 30.0) -> T:
        """Run ``await fn()`` on the lab's own loop (to read its state safely)."""
        assert self._loop is not None, "the lab is not running"
        return asyncio.run_coroutine_threadsafe(fn(), self._loop).result(timeout_s)

    def stop(self) -> None:
        if self._loop is not None and self._stopped is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(30.0)

    def __enter__(self) -> LabServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
