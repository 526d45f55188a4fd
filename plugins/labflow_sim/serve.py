"""``labflow sim serve``: the simulated lab as a standalone process, for drivers run elsewhere.

It prints exactly one JSON line of addresses on stdout, then serves on its own loop under a
``SimClock`` (``time_scale`` simulated seconds per wall second) until SIGINT or SIGTERM. Every
socket binds to 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
from pathlib import Path

from labflow.clock import SimClock
from labflow_sim.config import SimConfig
from labflow_sim.lab import SimLab


def serve(config: SimConfig, time_scale: float, truth_dir: Path | None = None) -> int:
    """Run the lab until a signal; returns the exit status."""

    async def main() -> int:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with SimLab(config, truth_dir=truth_dir, in_process=False) as lab:
            sys.stdout.write(json.dumps(lab.addresses) + "\n")
            sys.stdout.flush()
            await stop.wait()
        return 0

    return SimClock(time_scale).run(main)
