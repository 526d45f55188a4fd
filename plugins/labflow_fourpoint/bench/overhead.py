"""Where a recipe's modelled time goes: ``labflow bench measure --recipe FILE``.

The recipe runs whole (its lab, every stage, every check the effector has on) through the
engine on simulated time. The fourpoint effector times each phase of every contact; this
bench also times its work between contacts (each slide's height map, the LED reference
re-measures) by wrapping those two methods. What is left is the time before the first slide is
measured (opening, homing, capture, calibration, planning, registration) and the gaps.

Overhead is everything but the physics: per stored contact, 2 x points x (source delay +
integration) plus the LED on-settle (:func:`labflow_fourpoint.bench.throughput.physics_s`).

The module imports only what every labflow checkout has, so the same file can time an older
checkout side by side: ``PYTHONPATH=<checkout>:<checkout>/plugins python overhead.py RECIPE``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BETWEEN = (("height_map", "prepare_plan"), ("reference", "_remeasure_reference"))


@dataclass
class Breakdown:
    """One run: modelled seconds, by contact phase and by work between contacts."""

    contacts: int
    sim_s: float
    physics_s: float  # per contact
    phases: dict[str, float] = field(default_factory=dict)  # summed over every contact
    between: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def overhead_s(self) -> float:
        return self.sim_s / self.contacts - self.physics_s

    @property
    def per_hour(self) -> float:
        return 3600.0 * self.contacts / self.sim_s

    def rows(self) -> list[tuple[str, float]]:
        """(what, seconds per contact) of the overhead, adding up to :attr:`overhead_s`."""
        n = self.contacts
        physics = self.physics_s * n
        in_contacts = sum(self.phases.values())
        rows = [(f"contact: {k}", v / n) for k, v in self.phases.items()]
        # The phases hold the physics too (the sweeps and the LED settle): take it out once.
        rows.append(("contact: less the physics", -physics / n))
        rows += [(f"between contacts: {k} ({self.counts.get(k, 0)}x)", v / n)
                 for k, v in self.between.items()]
        rest = self.sim_s - in_contacts - sum(self.between.values())
        rows.append(("before the first contact, and gaps", rest / n))
        return rows


def _timed(cls: type, name: str, key: str, into: Breakdown) -> Callable[[], None]:
    """Wrap ``cls.name`` to add its modelled seconds to ``into.between[key]``; returns undo."""
    from labflow import clock as clocks

    original = getattr(cls, name, None)
    if original is None:
        return lambda: None

    async def timed(self: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = clocks.get().now()
        try:
            result: Awaitable[Any] = await original(self, *args, **kwargs)
            return result
        finally:
            into.between[key] = into.between.get(key, 0.0) + clocks.get().now() - t0
            into.counts[key] = into.counts.get(key, 0) + 1

    setattr(cls, name, timed)
    return lambda: setattr(cls, name, original)


def with_bench(recipe: Path, bench: str | None, out: Path) -> Path:
    """The recipe, its simulated lab on ``bench`` (None: as written)."""
    if bench is None:
        return recipe
    import yaml

    doc = yaml.safe_load(recipe.read_text())
    doc["devices"]["lab"].setdefault("params", {})["bench"] = bench
    path = out / recipe.name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run_recipe(recipe: Path, out: Path, bench: str | None = None) -> Breakdown:
    """Run ``recipe`` on simulated time and break its modelled seconds down."""
    from labflow import clock as clocks
    from labflow import recipe as recipes
    from labflow.engine import Engine, compile_recipe
    from labflow_fourpoint.bench.throughput import physics_s
    from labflow_fourpoint.effector import FourPointProbe

    out.mkdir(parents=True, exist_ok=True)
    graph = compile_recipe(recipes.load_checked(with_bench(recipe, bench, out)))
    spec = graph.recipe.effector
    points = int((spec.params if spec else {}).get("points", 40))
    result = Breakdown(0, 0.0, physics_s(points))
    undo = [_timed(FourPointProbe, name, key, result) for key, name in BETWEEN]
    try:
        clock = clocks.SimClock(math.inf)
        engine = Engine(graph, out / "run", clock)
        outcome = clock.run(engine.run)
    finally:
        for u in undo:
            u()
    if outcome.error:
        raise RuntimeError(f"{recipe}: {outcome.error}")
    history: list[dict[str, float]] = list(getattr(engine.effector, "history", []))
    result.contacts = outcome.summary["measurements"]
    result.sim_s = outcome.summary["sim_s"]
    for h in history:
        for k, v in h.items():
            result.phases[k] = result.phases.get(k, 0.0) + v
    return result


def report(name: str, b: Breakdown) -> str:
    from labflow.tables import format_table

    rows = [(what, s) for what, s in b.rows()]
    rows += [("overhead per contact", b.overhead_s),
             ("physics per contact", b.physics_s),
             ("measurements per hour", b.per_hour)]
    head = (f"{name}: {b.contacts} contacts, {b.sim_s:.1f} s simulated, "
            f"{b.per_hour:.1f} an hour, overhead {b.overhead_s:.3f} s a contact")
    return head + "\n" + format_table(("what", "s per contact"), rows)


def run(args: argparse.Namespace) -> int:
    """``labflow bench measure --recipe FILE``: print the breakdown."""
    from labflow.errors import UsageError

    recipe = Path(args.recipe)
    if not recipe.is_file():
        raise UsageError(f"no recipe at {recipe}")
    with tempfile.TemporaryDirectory() as tmp:
        try:
            b = run_recipe(recipe, Path(tmp), args.bench)
        except RuntimeError as exc:
            raise UsageError(f"bench measure: {exc}") from None
    print(report(str(recipe), b))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run as a script (``python overhead.py RECIPE [--bench B]``), e.g. on another checkout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recipe")
    parser.add_argument("--bench", choices=("ideal", "realistic"))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
