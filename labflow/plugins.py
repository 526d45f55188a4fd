"""The plugin manager: entry-point loading, the allow-list, and the registry of factories.

Plugins are found in the ``labflow`` entry-point group. ``LABFLOW_PLUGINS``, a comma-separated
list of entry-point names, limits which of them load (unset: all; empty: none).
"""

from __future__ import annotations

import difflib
import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Literal, overload

import pluggy
from pydantic import BaseModel

from labflow import hookspecs
from labflow.protocols import (
    AnalyserFactory,
    Command,
    Configurable,
    ContactPolicyFactory,
    DeviceFactory,
    EndEffectorFactory,
    PlannerFactory,
    PosePredictorFactory,
    SegmenterFactory,
    SinkFactory,
    StageFactory,
)

ENTRY_POINT_GROUP = "labflow"
ALLOW_ENV = "LABFLOW_PLUGINS"

log = logging.getLogger("labflow.plugins")

# kind -> registration hook name; the kind names are what `labflow plugins` prints.
KINDS: dict[str, str] = {
    "device": "labflow_register_devices",
    "end_effector": "labflow_register_end_effectors",
    "segmenter": "labflow_register_segmenters",
    "pose_predictor": "labflow_register_pose_predictors",
    "planner": "labflow_register_planners",
    "analyser": "labflow_register_analysers",
    "sink": "labflow_register_sinks",
    "stage": "labflow_register_stages",
    "contact_policy": "labflow_register_contact_policies",
    "command": "labflow_register_commands",
    "benchmark": "labflow_register_benchmarks",
}


class PluginError(Exception):
    """A plugin could not be loaded, or two plugins disagree."""


class UnknownPluginError(PluginError, LookupError):
    """A name that no loaded plugin registers for that kind."""

    def __init__(self, kind: str, name: str, known: Iterable[str]) -> None:
        known = sorted(known)
        self.kind, self.name, self.suggestion = kind, name, closest(name, known)
        hint = f" (did you mean '{self.suggestion}'?)" if self.suggestion else ""
        label = kind.replace("_", " ")
        super().__init__(f"unknown {label} '{name}'{hint}")


def closest(name: str, known: Iterable[str]) -> str | None:
    """The closest known name to ``name``, if any is close enough to suggest."""
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return match[0] if match else None


@dataclass(frozen=True)
class Entry:
    plugin: str
    kind: str
    name: str
    factory: Any  # a factory; for commands and benchmarks, the Command itself


class Registry:
    """Every factory from every loaded plugin, by kind and name."""

    def __init__(self, pm: pluggy.PluginManager) -> None:
        self.pm = pm
        self._entries: dict[str, dict[str, Entry]] = {kind: {} for kind in KINDS}
        for kind, hook_name in KINDS.items():
            hook = getattr(pm.hook, hook_name)
            for impl in hook.get_hookimpls():
                plugin = pm.get_name(impl.plugin) or repr(impl.plugin)
                result = impl.function() or {}
                for name, factory in result.items():
                    self._add(Entry(plugin, kind, name, factory))

    def _add(self, entry: Entry) -> None:
        table = self._entries[entry.kind]
        if entry.name in table:
            first = table[entry.name].plugin
            label = entry.kind.replace("_", " ")
            raise PluginError(
                f"{label} '{entry.name}' is registered by both '{first}' and '{entry.plugin}'"
            )
        table[entry.name] = entry

    def names(self, kind: str) -> list[str]:
        return sorted(self._entries[kind])

    @overload
    def get(self, kind: Literal["device"], name: str) -> DeviceFactory: ...
    @overload
    def get(self, kind: Literal["end_effector"], name: str) -> EndEffectorFactory: ...
    @overload
    def get(self, kind: Literal["segmenter"], name: str) -> SegmenterFactory: ...
    @overload
    def get(self, kind: Literal["pose_predictor"], name: str) -> PosePredictorFactory: ...
    @overload
    def get(self, kind: Literal["planner"], name: str) -> PlannerFactory: ...
    @overload
    def get(self, kind: Literal["analyser"], name: str) -> AnalyserFactory: ...
    @overload
    def get(self, kind: Literal["sink"], name: str) -> SinkFactory: ...
    @overload
    def get(self, kind: Literal["stage"], name: str) -> StageFactory: ...
    @overload
    def get(self, kind: Literal["contact_policy"], name: str) -> ContactPolicyFactory: ...
    @overload
    def get(self, kind: Literal["command", "benchmark"], name: str) -> Command: ...
    @overload
    def get(self, kind: str, name: str) -> Any: ...

    def get(self, kind: str, name: str) -> Any:
        """The factory (or, for commands and benchmarks, the command) ``name`` of ``kind``."""
        try:
            return self._entries[kind][name].factory
        except KeyError:
            raise UnknownPluginError(kind, name, self._entries[kind]) from None

    def entry(self, kind: str, name: str) -> Entry:
        self.get(kind, name)
        return self._entries[kind][name]

    def rows(self) -> list[Entry]:
        """Every registration, sorted by plugin, kind and name."""
        return sorted(
            (e for table in self._entries.values() for e in table.values()),
            key=lambda e: (e.plugin, e.kind, e.name),
        )

    @property
    def hook(self) -> Any:
        return self.pm.hook


def params_model(factory: Any) -> type[BaseModel] | None:
    """The pydantic model that validates a factory's params (:class:`Configurable`), if any."""
    if isinstance(factory, Configurable):
        model = factory.Params
        if isinstance(model, type) and issubclass(model, BaseModel):
            return model
    return None


def instantiate(factory: Callable[..., Any], params: dict[str, Any], *args: Any) -> Any:
    """Call a plugin factory, validating ``params`` with its ``Params`` model when it has one."""
    model = params_model(factory)
    if model is not None:
        params = dict(model.model_validate(params))
    return factory(*args, **params)


def allowed_plugins() -> set[str] | None:
    """The allow-list from ``LABFLOW_PLUGINS``, or None when unset."""
    raw = os.environ.get(ALLOW_ENV)
    if raw is None:
        return None
    return {name.strip() for name in raw.split(",") if name.strip()}


def make_manager(
    extra: Iterable[object] = (), load_entry_points: bool = True
) -> pluggy.PluginManager:
    """A plugin manager with the hookspecs, the allowed entry points and any ``extra`` plugins."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    if load_entry_points:
        allow = allowed_plugins()
        for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
            if allow is not None and ep.name not in allow:
                continue
            if pm.has_plugin(ep.name):
                continue  # the same distribution seen twice on sys.path
            try:
                plugin = ep.load()
            except Exception as exc:  # a broken plugin must name itself, not crash labflow
                raise PluginError(f"plugin '{ep.name}' failed to load: {exc}") from exc
            pm.register(plugin, name=ep.name)
            problem = _silent_plugin(pm, plugin)
            if problem:
                log.warning("labflow: plugin '%s' (entry point %s = %r) %s", ep.name, ep.name,
                            ep.value, problem)
    for plugin in extra:
        pm.register(plugin)
    return pm


def _silent_plugin(pm: pluggy.PluginManager, plugin: object) -> str:
    """Why a loaded entry point will register nothing ('' when it implements a hook).

    The usual cause: pytest or python run from the folder that holds the plugin's project, so
    that folder (named like the package) is imported instead, as an empty namespace package.
    """
    name = getattr(plugin, "__name__", repr(plugin))
    if getattr(plugin, "__file__", None) is None and hasattr(plugin, "__path__"):
        where = ", ".join(str(p) for p in plugin.__path__)
        return (f"loaded '{name}' as a namespace package ({where}), which registers nothing: "
                "a folder of that name on sys.path (the current directory?) shadows the "
                "installed package; run from elsewhere, or give the project a src/ layout")
    if not pm.get_hookcallers(plugin):
        return f"loaded module '{name}', which implements no labflow hook: it registers nothing"
    return ""


_registry: Registry | None = None


def get_registry() -> Registry:
    """The process-wide registry, built on first use."""
    global _registry
    if _registry is None:
        _registry = Registry(make_manager())
    return _registry


def reset_registry(registry: Registry | None = None) -> None:
    """Drop (or replace) the cached registry, e.g. after ``LABFLOW_PLUGINS`` changed."""
    global _registry
    _registry = registry
