"""Run a recipe through the real engine, in-process, and read back what it stored."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class RunResult:
    """How a run ended, its summary, and every committed measurement (arrays included)."""

    state: str
    summary: dict[str, Any]
    error: str | None
    run_dir: Path
    measurements: list[dict[str, Any]] = field(default_factory=list)
    engine: Any = None

    @property
    def ok(self) -> bool:
        return self.state == "finished"


def run_recipe(recipe: str | Path, run_dir: str | Path, *, plugins: Iterable[object] = (),
               time_scale: float | None = None) -> RunResult:
    """Check, compile and run ``recipe`` (a file, or YAML text) into ``run_dir``.

    ``plugins`` are extra in-process plugin objects (modules or instances with hook
    implementations) registered beside the installed ones. A simulated clock runs flat out
    unless ``time_scale`` says otherwise.
    """
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow.plugins import Registry, make_manager
    from labflow.runner import write_summary
    from labflow.store import Store

    run_dir = Path(run_dir)
    text = str(recipe)
    is_text = "\n" in text  # YAML text, not a path
    loaded = recipes.parse(text, "<recipe>") if is_text else recipes.load(recipe)
    registry = Registry(make_manager(extra=list(plugins)))
    recipes.check(loaded, registry)
    graph = compile_recipe(loaded, registry)
    spec = loaded.recipe.clock
    clock = clocks.make(spec.simulated, time_scale or (math.inf if spec.simulated else 1.0))
    engine = Engine(graph, run_dir, clock)
    outcome = clock.run(engine.run)
    write_summary(run_dir, outcome.summary)
    store = Store(run_dir)
    try:
        rows = list(store.measurements(with_arrays=True))
    finally:
        store.close()
    return RunResult(outcome.state.value, outcome.summary, outcome.error, run_dir, rows, engine)
