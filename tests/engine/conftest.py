"""Helpers for running small recipes through the real engine, in-process."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import pytest

from labflow import clock as clocks
from labflow import hookimpl
from labflow import recipe as recipes
from labflow.engine import Engine, Outcome, compile_recipe
from labflow.plugins import Registry, make_manager

SMALL_DEMO = """
name: small-demo
seed: 3
clock: {{simulated: true, time_scale: {scale}}}
devices:
  meter: {{plugin: demo-meter, params: {{latency_s: 0.2}}}}
  stage: {{plugin: demo-stage}}
effector:
  plugin: demo-probe
  devices: {{meter: meter, stage: stage}}
  params: {{samples: 3}}
layout:
  grid: {{rows: {rows}, cols: {cols}, pitch_mm: 10, origin_mm: [10, 10]}}
  metadata: {{composition: {{linspace: [0, 1]}}}}
pipeline:
{stages}
stream:
  sinks: [{sinks}]
"""

DEFAULT_STAGES = """  - {stage: demo-targets, params: {k: 4}}
  - {stage: measure}"""


def _small_demo(
    rows: int = 2, cols: int = 3, scale: float = 1e6, stages: str = DEFAULT_STAGES, sinks: str = ""
) -> str:
    return SMALL_DEMO.format(rows=rows, cols=cols, scale=scale, stages=stages, sinks=sinks)


@pytest.fixture
def small_demo() -> Callable[..., str]:
    """Recipe text for a small demo lab (rows x cols films, 4 contacts each)."""
    return _small_demo


@pytest.fixture
def run_recipe(tmp_path: Path) -> Callable[..., tuple[Outcome, Engine]]:
    """Run recipe text with extra in-process plugins; returns the outcome and the engine."""

    def run(
        text: str,
        extra: Iterable[object] = (),
        run_dir: Path | None = None,
        resume: bool = False,
        setup: Callable[[Engine], None] | None = None,
    ):
        path = tmp_path / "recipe.yaml"
        path.write_text(text)
        registry = Registry(make_manager(extra=list(extra)))
        loaded = recipes.check(recipes.load(path), registry)
        graph = compile_recipe(loaded, registry)
        spec = loaded.recipe.clock
        clock = clocks.make(spec.simulated, spec.time_scale)
        engine = Engine(graph, run_dir or tmp_path / "run", clock, resume=resume)
        if setup:
            setup(engine)
        outcome = clock.run(engine.run)
        return outcome, engine

    return run


class _StopAfter:
    """A plugin that stops the run (as a second Ctrl-C would) once ``n`` are recorded."""

    def __init__(self, n: int) -> None:
        self.n, self.engine = n, None

    @hookimpl
    def labflow_measurement_stored(self, run, measurement):
        if self.engine.recorded == self.n:
            self.engine.stop_now()


@pytest.fixture
def stop_after() -> type:
    """The stopper plugin class: ``stop_after(n)``; set its ``engine`` in the run's setup."""
    return _StopAfter
