"""The stage graph: what a recipe will do, built without touching a device.

Dry runs, limit checks, time estimates and the run itself all share one :class:`StageGraph`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from labflow.plugins import Registry, get_registry, instantiate
from labflow.protocols import (
    Describable,
    EndEffectorFactory,
    Estimable,
    EstimatesContacts,
    PlansContacts,
    Stage,
)
from labflow.recipe import FilmSpec, LoadedRecipe, Recipe, StageSpec


@dataclass
class StageNode:
    index: int
    spec: StageSpec
    stage: Stage

    @property
    def label(self) -> str:
        return self.spec.label


@dataclass
class StageGraph:
    """What a recipe will do: stages in order, with their devices, ready to inspect or run."""

    loaded: LoadedRecipe
    registry: Registry
    nodes: list[StageNode]
    effector_factory: EndEffectorFactory | None
    layout: list[FilmSpec] = field(default_factory=list)
    # Contacts the stages will plan, as far as they can tell before the run (None: unknown).
    planned_contacts: int | None = None

    def __post_init__(self) -> None:
        counts = [n.stage.planned_contacts(self) for n in self.nodes
                  if isinstance(n.stage, PlansContacts)]
        if counts and self.planned_contacts is None:
            self.planned_contacts = counts[-1]  # the stage nearest the effector knows best

    @property
    def recipe(self) -> Recipe:
        return self.loaded.recipe

    def describe(self) -> str:
        """A printable graph with each stage's detail and a duration estimate."""
        lines = [f"recipe {self.recipe.name!r} ({self.loaded.source})"]
        for name, dev in self.recipe.devices.items():
            lines.append(f"  device {name}: {dev.plugin}")
        if self.recipe.effector:
            lines.append(f"  effector: {self.recipe.effector.plugin}")
        total = 0.0
        for node in self.nodes:
            arrow = "  ->" if node.index else "    "
            text = node.stage.describe(self) if isinstance(node.stage, Describable) else ""
            seconds = self._stage_estimate(node)
            if seconds:
                total += seconds
                text += f"  (~{_duration(seconds)})"
            devices = ", ".join(f"{r}={d}" for r, d in node.spec.devices.items())
            lines.append(
                f"{arrow} [{node.index}] {node.label}"
                + (f" <{devices}>" if devices else "")
                + (f": {text}" if text else "")
            )
        if self.planned_contacts is not None:  # the run's summary.json counts the same
            lines.append(f"planned contacts: {self.planned_contacts}")
        lines.append(f"estimated duration: {_duration(total) if total else 'unknown'}")
        return "\n".join(lines)

    def estimate_s(self) -> float:
        return sum(self._stage_estimate(n) or 0.0 for n in self.nodes)

    def _stage_estimate(self, node: StageNode) -> float | None:
        return node.stage.estimate_s(self) if isinstance(node.stage, Estimable) else None

    def effector_estimate_s(self) -> float | None:
        """Modelled seconds per contact, from the effector factory if it can tell."""
        factory = self.effector_factory
        if not isinstance(factory, EstimatesContacts) or self.recipe.effector is None:
            return None
        seconds = factory.estimate_contact_s(self)  # None: a bound device cannot tell
        return None if seconds is None else float(seconds)


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return (
        f"{s // 3600}h{s // 60 % 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
    )


def compile_recipe(loaded: LoadedRecipe, registry: Registry | None = None) -> StageGraph:
    """Build the stage graph; stage factories are called, devices are not."""
    registry = registry or get_registry()
    nodes = []
    for i, spec in enumerate(loaded.recipe.pipeline):
        factory = registry.get("stage", spec.stage)
        try:
            stage = instantiate(factory, spec.params)
        except Exception as exc:
            raise loaded.error(("pipeline", i), f"stage '{spec.label}': {exc}") from exc
        nodes.append(StageNode(i, spec, stage))
    eff = loaded.recipe.effector
    effector_factory = registry.get("end_effector", eff.plugin) if eff else None
    return StageGraph(loaded, registry, nodes, effector_factory, loaded.recipe.layout.positions())

