"""Every labflow hook, grouped by phase.

A plugin is a module (or object) that implements some of these hooks, marked with
``labflow.hookimpl``, and is advertised through the ``labflow`` entry-point group.

Registration hooks return a mapping of *name -> factory*. The factory signature for each kind
is given in the hook's doc and in ``docs/plugins.md``; names must be unique per kind across all
loaded plugins.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from collections.abc import Awaitable, Callable, Mapping

    from labflow.protocols import Measurement, RunInfo

PROJECT = "labflow"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


# --- Registration: each returns {name: factory} for one plugin kind -------------------------


@hookspec
def labflow_register_devices() -> Mapping[str, Callable[..., Any]]:
    """Device factories: ``factory(**params) -> device`` (async context manager)."""


@hookspec
def labflow_register_end_effectors() -> Mapping[str, Callable[..., Any]]:
    """End-effector factories: ``factory(devices: dict, **params) -> EndEffector``."""


@hookspec
def labflow_register_segmenters() -> Mapping[str, Callable[..., Any]]:
    """Segmenter factories: ``factory(**params) -> Segmenter``."""


@hookspec
def labflow_register_pose_predictors() -> Mapping[str, Callable[..., Any]]:
    """Pose-predictor factories: ``factory(**params) -> PosePredictor``."""


@hookspec
def labflow_register_planners() -> Mapping[str, Callable[..., Any]]:
    """Path-planner factories: ``factory(**params) -> Planner``."""


@hookspec
def labflow_register_analysers() -> Mapping[str, Callable[..., Any]]:
    """Analyser factories: ``factory(**params) -> Analyser``."""


@hookspec
def labflow_register_sinks() -> Mapping[str, Callable[..., Any]]:
    """Sink factories: ``factory(run: RunInfo, **params) -> Sink``."""


@hookspec
def labflow_register_stages() -> Mapping[str, Callable[..., Any]]:
    """Pipeline-stage factories: ``factory(**params) -> Stage``."""


# --- Command line: plugins may add subcommands and benchmarks ------------------------------


@hookspec
def labflow_register_commands() -> Mapping[str, Any]:
    """Subcommands of ``labflow``: ``{name: Command}`` (see ``labflow.protocols.Command``)."""


@hookspec
def labflow_register_benchmarks() -> Mapping[str, Any]:
    """Benchmarks run by ``labflow bench NAME``: ``{name: Command}`` printing a table."""


# --- Run lifecycle --------------------------------------------------------------------------


@hookspec
def labflow_run_started(run: RunInfo) -> None:
    """Called once the run directory exists and before any device is commanded."""


@hookspec
def labflow_measurement_stored(run: RunInfo, measurement: Measurement) -> None:
    """Called after a measurement has been committed durably to the store."""


@hookspec
def labflow_make_safe(run: RunInfo, reason: str) -> Awaitable[None] | None:
    """Called on stop, pause or failure; a returned awaitable is awaited before the next one."""


@hookspec
def labflow_run_finished(run: RunInfo, summary: Mapping[str, Any]) -> None:
    """Called once after the run ends, whatever the outcome, with the run summary."""
