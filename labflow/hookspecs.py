"""Every labflow hook, grouped by phase.

A plugin is a module (or object) that implements some of these hooks, marked with
``labflow.hookimpl``, and is advertised through the ``labflow`` entry-point group.

Registration hooks return a mapping of *name -> factory*; the factory types, one per kind, are
in :mod:`labflow.protocols`. Names must be unique per kind across all loaded plugins. Each
registration hook is called once when a registry is built (for ``labflow`` itself: once per
process, by :func:`labflow.plugins.get_registry`, before any recipe is read).

A run calls the lifecycle hooks in this order::

    labflow_run_started                 once, devices open, before the first stage runs
    labflow_measurement_stored          once per committed measurement
    labflow_make_safe(reason="pause")   at each pause, once, before the prompt
    labflow_make_safe(reason=outcome)   once at the end: "finished", "stopped" or "failed"
    labflow_run_finished                once, with the summary
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from collections.abc import Awaitable, Mapping

    from labflow.protocols import (
        AnalyserFactory,
        Command,
        ContactPolicyFactory,
        DeviceFactory,
        EndEffectorFactory,
        Measurement,
        PlannerFactory,
        PosePredictorFactory,
        RunInfo,
        SegmenterFactory,
        SinkFactory,
        StageFactory,
    )

PROJECT = "labflow"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


# --- Registration: each returns {name: factory} for one plugin kind -------------------------


@hookspec
def labflow_register_devices() -> Mapping[str, DeviceFactory]:
    """Device factories: ``factory(**params) -> device``.

    A device may declare :class:`~labflow.protocols.Openable` (``open`` is awaited when the
    run starts, in recipe order) and :class:`~labflow.protocols.Closable` (``close`` runs at
    the end, in reverse order); :class:`~labflow.protocols.HasAddresses` lets later devices
    use ``${name.key}``; :class:`~labflow.protocols.SeparatelyGuarded` names methods that
    drive independent parts.
    """


@hookspec
def labflow_register_end_effectors() -> Mapping[str, EndEffectorFactory]:
    """End-effector factories: ``factory(devices: dict, **params) -> EndEffector``.

    ``devices`` maps each role in the recipe's ``effector.devices`` to its guarded device.
    The factory may declare :class:`~labflow.protocols.EstimatesContacts` for dry-run times.
    """


@hookspec
def labflow_register_segmenters() -> Mapping[str, SegmenterFactory]:
    """Segmenter factories: ``factory(**params) -> Segmenter``."""


@hookspec
def labflow_register_pose_predictors() -> Mapping[str, PosePredictorFactory]:
    """Pose-predictor factories: ``factory(**params) -> PosePredictor``."""


@hookspec
def labflow_register_planners() -> Mapping[str, PlannerFactory]:
    """Path-planner factories: ``factory(**params) -> Planner``."""


@hookspec
def labflow_register_analysers() -> Mapping[str, AnalyserFactory]:
    """Analyser factories: ``factory(**params) -> Analyser``."""


@hookspec
def labflow_register_sinks() -> Mapping[str, SinkFactory]:
    """Sink factories: ``factory(run: RunInfo, **params) -> Sink``.

    The factory is called once devices are open; one that raises leaves its sink out of the
    run and the run goes on (it is listed under ``detached_sinks`` in the summary).
    """


@hookspec
def labflow_register_stages() -> Mapping[str, StageFactory]:
    """Pipeline-stage factories: ``factory(**params) -> Stage``.

    The factory is called when the recipe is compiled, before any device is touched (a dry
    run calls it too). A stage may declare :class:`~labflow.protocols.Describable`,
    :class:`~labflow.protocols.Estimable` and :class:`~labflow.protocols.PlansContacts`.
    """


@hookspec
def labflow_register_contact_policies() -> Mapping[str, ContactPolicyFactory]:
    """Contact-policy factories: ``factory(**options) -> ContactPolicy``.

    The ``measure`` stage's ``adaptive: {policy: NAME, options: {...}}`` asks the policy,
    once a film's planned contacts are measured, for the extra contacts it wants there
    (:class:`~labflow.protocols.ContactPolicy`).
    """


# --- Command line: plugins may add subcommands and benchmarks ------------------------------


@hookspec
def labflow_register_commands() -> Mapping[str, Command]:
    """Subcommands of ``labflow``: ``{name: Command}`` (see ``labflow.protocols.Command``).

    Each command's ``configure`` runs whenever ``labflow`` builds its parser (every
    invocation, ``--help`` included), so it must be cheap.
    """


@hookspec
def labflow_register_benchmarks() -> Mapping[str, Command]:
    """Benchmarks run by ``labflow bench NAME``: ``{name: Command}`` printing a table."""


# --- Run lifecycle --------------------------------------------------------------------------


@hookspec
def labflow_run_started(run: RunInfo) -> None:
    """Called once per run (and per resume), after every device is opened and before the
    first stage runs; opening a device may already have sent it commands.

    :param run: the run: its directory, recipe name, seed and measurement schema;
        ``run.extra["resumed"]`` says whether this session resumes an earlier one.

    By then the store, the sinks and the analysers are open too. Not called when the run
    cannot start (a refused resume, a device that fails to open).
    """


@hookspec
def labflow_measurement_stored(run: RunInfo, measurement: Measurement) -> None:
    """Called after each measurement has been committed durably to the store, before sinks
    and analysers see it.

    :param run: the run (as for :func:`labflow_run_started`).
    :param measurement: what was committed, skipped and flagged contacts included.

    Called on the run's event loop: keep it short, or the next contact waits. It may ask the
    run to pause or stop.
    """


@hookspec
def labflow_make_safe(run: RunInfo, reason: str) -> Awaitable[None] | None:
    """Called on every pause and once at every end of a run, a clean finish included, after
    the end effector's own ``make_safe``; a returned awaitable is awaited before the next
    hook.

    :param run: the run (as for :func:`labflow_run_started`).
    :param reason: ``"pause"`` (once per pause, however many stages were at a safe point),
        or how the run ended: ``"finished"``, ``"stopped"`` or ``"failed"``.

    The hooks together have 30 s on the run's clock; an error or a timeout is logged (and
    reported, for a failed run) and the run still ends. At a pause the prompt comes only once
    every hook has returned.
    """


@hookspec
def labflow_run_finished(run: RunInfo, summary: Mapping[str, Any]) -> None:
    """Called once after the run ends, whatever the outcome, with the run summary.

    :param run: the run (as for :func:`labflow_run_started`).
    :param summary: what ``summary.json`` will hold: counts, times, ``state``, ``reasons``.

    Called after the final make-safe and after every device is closed. Not called for a run
    refused before it starts (a resume of a changed recipe or of a finished run).
    """
