"""`labflow bench engine`: the engine's own cost per measurement, and the store's commit cost.

Both sides of each comparison run in the same process, one after the other, so the ratio is
meaningful on a noisy machine:

* the demo recipe with zero-latency devices through the full engine (stage queues, device
  locks, contact check, commit, hooks, events), against a bare loop that calls the same end
  effector and commits to the same store with nothing else around it;
* a store commit at ``synchronous=NORMAL`` against ``FULL``.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

from labflow import clock as clocks
from labflow import recipe as recipes
from labflow.engine import DeviceGuard, Engine, compile_recipe
from labflow.geometry import Pose
from labflow.protocols import Measurement
from labflow.store import Store
from labflow.tables import format_table
from labflow_demo.devices import DemoMeter, DemoStage
from labflow_demo.effector import DemoProbe

ZERO_LATENCY = """
name: bench-engine
clock: {{simulated: false}}
devices:
  meter: {{plugin: demo-meter, params: {{latency_s: 0}}}}
  stage:
    plugin: demo-stage
    params: {{speed_mm_s: 1.0e9, accel_mm_s2: 1.0e15, yaw_speed_deg_s: 1.0e9,
              yaw_accel_deg_s2: 1.0e15}}
effector: {{plugin: demo-probe, devices: {{meter: meter, stage: stage}}, params: {{samples: 1}}}}
layout: {{grid: {{rows: {rows}, cols: 10, pitch_mm: 10}}}}
pipeline:
  - {{stage: demo-targets, params: {{k: 10}}}}
  - {{stage: measure}}
output: {{synchronous: {sync}}}
"""


def run(args: argparse.Namespace) -> int:
    """``labflow bench engine``: print the table."""
    n = max(100, args.measurements // 100 * 100)
    with tempfile.TemporaryDirectory() as tmp:
        engine_s = engine_run(Path(tmp) / "engine", n // 100, "normal")
        bare_s = bare_run(Path(tmp) / "bare", n)
        normal_s = _commits(Path(tmp) / "normal", "normal", min(n, 1000))
        full_s = _commits(Path(tmp) / "full", "full", min(n, 1000))
    rows = [
        ("engine, per measurement (commit included)", engine_s * 1e3, 1.0),
        ("bare effector + commit loop", bare_s * 1e3, bare_s / engine_s),
        ("engine overhead (difference)", (engine_s - bare_s) * 1e3, ""),
        ("store commit, synchronous=NORMAL", normal_s * 1e3, 1.0),
        ("store commit, synchronous=FULL", full_s * 1e3, full_s / normal_s),
    ]
    print(f"{n} measurements, zero-latency demo devices, real clock")
    print(format_table(("what", "ms", "ratio"), rows))
    return 0


def engine_run(run_dir: Path, rows: int, sync: str) -> float:
    """Seconds per measurement of the zero-latency demo recipe through the full engine:
    ``rows`` x 10 films, 10 poses each, the store at ``synchronous=sync``, in ``run_dir``."""
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as fh:
        fh.write(ZERO_LATENCY.format(rows=rows, sync=sync))
    loaded = recipes.load_checked(fh.name)
    Path(fh.name).unlink()
    engine = Engine(compile_recipe(loaded), run_dir, clocks.RealClock())
    start = time.perf_counter()
    outcome = clocks.RealClock().run(engine.run)
    elapsed = time.perf_counter() - start
    return elapsed / outcome.summary["measurements"]


def bare_run(run_dir: Path, n: int) -> float:
    """Seconds per measurement of ``n`` bare effector calls, each committed to a store in
    ``run_dir``: the same work as :func:`engine_run` with no engine around it."""
    store = Store(run_dir)
    devices = {
        "meter": DeviceGuard("meter", DemoMeter(latency_s=0)),
        "stage": DeviceGuard("stage", DemoStage(1e9, 1e15)),
    }
    probe = DemoProbe(devices, samples=1)

    class _Film:
        id = "F"

    async def loop() -> float:
        start = time.perf_counter()
        for i in range(n):
            m = await probe.measure(_Film(), Pose(i % 100, i // 100, 0.0), i)
            store.record("0", m)
        return time.perf_counter() - start

    elapsed = asyncio.run(loop())
    store.close()
    return elapsed / n


def _commits(run_dir: Path, sync: str, n: int) -> float:
    store = Store(run_dir, sync)
    m = Measurement("F", 0, Pose(0, 0, 0), "measured", True, fields={"reading": 1.0})
    start = time.perf_counter()
    for i in range(n):
        m.pose_index = i
        store.record("0", m)
    elapsed = time.perf_counter() - start
    store.close()
    return elapsed / n
