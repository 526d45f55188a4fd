"""A progress display: done/total, rate and ETA in simulated and wall time.

It draws only when stdout is a terminal; otherwise it stays quiet.
"""

from __future__ import annotations

import sys
import time
from typing import Any


class Progress:
    """Tracks measurements and, on a terminal, shows a live bar."""

    def __init__(self, enabled: bool | None = None) -> None:
        self.enabled = sys.stdout.isatty() if enabled is None else enabled
        self.total = 0
        self.done = 0
        self._wall0 = time.monotonic()
        self._sim0: float | None = None
        self._bar: Any = None
        self._task: Any = None

    def start(self) -> None:
        if not self.enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
        from rich.progress import Progress as RichProgress

        self._bar = RichProgress(
            TextColumn("[bold]measuring"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            transient=False,
        )
        self._bar.start()
        self._task = self._bar.add_task("measure", total=None, info="")

    def set_total(self, total: int) -> None:
        self.total = total
        if self._bar:
            self._bar.update(self._task, total=total)

    def advance(self, sim_now: float, n: int = 1) -> None:
        if self._sim0 is None:
            self._sim0 = sim_now
        self.done += n
        if self._bar:
            self._bar.update(self._task, completed=self.done, info=self.status(sim_now))

    def status(self, sim_now: float) -> str:
        """'rate /h sim, ETA sim .. wall ..' for the measurements counted so far."""
        sim = max(sim_now - (self._sim0 or 0.0), 1e-9)
        wall = max(time.monotonic() - self._wall0, 1e-9)
        left = max(self.total - self.done, 0)
        rate = self.done / sim * 3600
        eta_sim = left * sim / max(self.done, 1)
        eta_wall = left * wall / max(self.done, 1)
        return f"{rate:6.0f}/h  ETA {_hms(eta_sim)} sim, {_hms(eta_wall)} wall"

    def suspend(self) -> None:
        """Stop drawing (e.g. while a prompt waits for the user); :meth:`resume` draws again."""
        if self._bar:
            self._bar.stop()

    def resume(self) -> None:
        if self._bar:
            self._bar.start()

    def stop(self) -> None:
        if self._bar:
            self._bar.stop()
            self._bar = None


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"
