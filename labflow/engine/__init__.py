"""The async runner: a recipe compiles to a stage graph; stages run joined by bounded queues.

One job per module:

* :mod:`~labflow.engine.guards`: :class:`DeviceGuard`, so no device is ever commanded by two
  tasks at once.
* :mod:`~labflow.engine.graph`: :func:`compile_recipe` builds the :class:`StageGraph` that
  dry runs, time estimates and the run share; building it touches no device.
* :mod:`~labflow.engine.context`: what a running stage sees (:class:`EngineContext`, the
  inbox it reads).
* :mod:`~labflow.engine.sinks`: :class:`SinkHub`, which feeds sinks from its own task.
* :mod:`~labflow.engine.control`: :class:`RunControl`, the run's state machine, its pause
  and stop requests and the one pause gate.
* :mod:`~labflow.engine.run`: :class:`Engine`, the run itself, which always makes safe.
"""

from labflow.engine.context import EngineContext, Inbox
from labflow.engine.control import IllegalTransition, RunControl, State, StopRun
from labflow.engine.graph import StageGraph, StageNode, compile_recipe
from labflow.engine.guards import DeviceGuard
from labflow.engine.run import MAKE_SAFE_TIMEOUT_S, QUEUE_SIZE, Engine, Outcome
from labflow.engine.sinks import SinkHub
from labflow.errors import StageError, StopRunSetup
from labflow.plugins import instantiate
from labflow.recipe import ADDRESS_REF, resolve_addresses

__all__ = [
    "ADDRESS_REF",
    "MAKE_SAFE_TIMEOUT_S",
    "QUEUE_SIZE",
    "DeviceGuard",
    "Engine",
    "EngineContext",
    "IllegalTransition",
    "Inbox",
    "Outcome",
    "RunControl",
    "SinkHub",
    "StageError",
    "StageGraph",
    "StageNode",
    "State",
    "StopRun",
    "StopRunSetup",
    "compile_recipe",
    "instantiate",
    "resolve_addresses",
]
