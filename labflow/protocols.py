"""Small capability protocols and the data types every plugin shares.

A device or plugin is any object with the right methods: nothing here is a base class to
inherit from. The core never names a material, a probe or a firmware; an end effector declares
what its measurements hold through a :class:`MeasurementSchema`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np

from labflow.geometry import ContactRules, PixelFrame, Pose, Region
from labflow.segmentation import Segmentation

if TYPE_CHECKING:
    from labflow.clock import Clock
    from labflow.engine.graph import StageGraph, StageNode
    from labflow.plugins import Registry
    from labflow.recipe import FilmSpec, Recipe

Status = Literal["measured", "flagged", "skipped", "failed"]
FieldType = Literal["float", "int", "bool", "str"]


# --- Shared data types ----------------------------------------------------------------------


@dataclass
class Film:
    """One sample region on the substrate, in the robot frame (mm)."""

    id: str
    region: Region
    centroid: tuple[float, float]
    metadata: dict[str, Any] = field(default_factory=dict)
    # Optional fixed-scale binary crop for pose predictors, and the frame it lives in.
    crop: np.ndarray | None = None
    crop_frame: Any = None


@dataclass
class Image:
    """A camera frame. ``frame`` maps its pixels to the robot frame once rectified (else None)."""

    pixels: np.ndarray
    frame: PixelFrame | None = None
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass
class FilmSet:
    """The films found on one substrate and, once predicted, their contact poses (robot frame)."""

    films: list[Film]
    image: Image | None = None
    poses: dict[str, list[Pose]] = field(default_factory=dict)
    batch: str = "0"  # which substrate (slide) in a multi-slide campaign


@dataclass(frozen=True)
class Target:
    """One contact to make: pose ``index`` of film ``film``, in the robot frame."""

    film: str
    index: int
    pose: Pose


@dataclass(frozen=True)
class Unplaced:
    """Contacts ``indices`` of film ``film`` were asked for, but no valid pose fitted there.

    A pose-predicting stage emits one, ahead of its :class:`FilmSet`, for each film that got
    fewer poses than asked; stages that do not know it pass it on, and the measure stage
    records it with the batch's targets, so the run's counts add up.
    """

    film: str
    indices: tuple[int, ...]
    reason: str
    batch: str = "0"


@dataclass
class Plan:
    """Targets in the order to visit them, from ``start``."""

    targets: list[Target]
    start: Pose
    length_mm: float = 0.0
    travel_s: float = 0.0
    compute_s: float = 0.0
    films: list[Film] = field(default_factory=list)
    batch: str = "0"
    # When set, no target may be touched (e.g. the slide could not be registered on the bed):
    # the measure stage stores each as skipped with this reason.
    refusal: str = ""
    # The planner that made the plan, for targets added on the way (adaptive contacts):
    # ``replan(here, targets)`` returns them in the order to visit them from ``here``.
    replan: Callable[[Pose, Sequence[Target]], list[Target]] | None = None


@dataclass(frozen=True)
class FieldSpec:
    """A scalar an end effector records per measurement."""

    type: FieldType = "float"
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class ArraySpec:
    """An array an end effector records per measurement."""

    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class MeasurementSchema:
    """What an end effector's measurements hold, so the store can keep and export them."""

    fields: Mapping[str, FieldSpec] = field(default_factory=dict)
    arrays: Mapping[str, ArraySpec] = field(default_factory=dict)

    def check(self, measurement: Measurement) -> None:
        """Raise ``ValueError`` if a measurement carries anything undeclared."""
        extra = set(measurement.fields) - set(self.fields)
        extra |= set(measurement.arrays) - set(self.arrays)
        if extra:
            raise ValueError(f"measurement carries undeclared data: {', '.join(sorted(extra))}")


@dataclass
class Measurement:
    """The outcome of one contact: measured, flagged (measured but suspect), skipped or failed."""

    film: str
    pose_index: int
    pose: Pose
    status: Status
    valid: bool
    reason: str = ""
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    t_sim: float = 0.0
    t_wall: float = 0.0
    # An extra contact that a contact policy asked for (after the film's planned ones).
    adaptive: bool = False


@dataclass(frozen=True)
class Event:
    """Something a sink may want to show or keep: ``kind`` names it, ``data`` carries it."""

    kind: str
    data: Mapping[str, Any]
    t_sim: float = 0.0


@dataclass
class RunInfo:
    """What lifecycle hooks and sinks learn about the run."""

    run_dir: Path
    recipe_name: str
    seed: int
    schema: MeasurementSchema
    extra: dict[str, Any] = field(default_factory=dict)


# --- Capability protocols -------------------------------------------------------------------


@runtime_checkable
class Motion(Protocol):
    """A positioner that moves a contact point to robot-frame poses."""

    async def home(self) -> None: ...
    async def move_to(self, pose: Pose) -> None: ...
    async def position(self) -> Pose: ...
    async def stop(self) -> None: ...


@dataclass(frozen=True)
class Contact:
    """How a touchdown ended: made (resting at ``z_mm``), or failed with a reason."""

    ok: bool
    z_mm: float | None = None  # where the probe rests; None once it was lifted
    surface_mm: float | None = None  # surface height: sensed, or a surface map's estimate
    attempts: int = 1
    sensed: bool = False  # whether the surface was sensed (e.g. current onset) or assumed
    reason: str = ""


@runtime_checkable
class ContactMotion(Motion, Protocol):
    """A positioner that can also put its end effector on the surface and lift it again.

    ``touchdown()`` is only called after ``move_to`` to a validated pose has completed.
    """

    async def touchdown(self) -> Contact: ...
    async def lift(self) -> None: ...


@runtime_checkable
class SourceMeter(Protocol):
    """Sources a voltage and measures a current."""

    async def sweep(self, voltages: Sequence[float]) -> np.ndarray: ...
    async def make_safe(self) -> None: ...


@runtime_checkable
class Light(Protocol):
    """A switchable light source with channels and levels in [0, 1]."""

    async def set(self, channel: int, level: float) -> None: ...
    async def off(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """Returns frames like an OpenCV capture: HxWx3 uint8, BGR."""

    async def capture(self) -> np.ndarray: ...


@runtime_checkable
class SlideHandler(Protocol):
    """Exchanges substrates: an operator at a prompt, a slide-handling robot, a simulator.

    ``present`` brings batch's slide under the camera (returns metadata kept with its image);
    ``load`` puts that slide on the measuring bed, once the previous one is done with.
    """

    async def present(self, batch: str) -> dict[str, Any]: ...
    async def load(self, batch: str) -> None: ...


@runtime_checkable
class Segmenter(Protocol):
    """Finds films in a camera frame: a BGR uint8 array whose scale is about ``px_per_mm``.

    The result is in the frame's own pixels (see :mod:`labflow.segmentation`); turning it into
    films in mm, with regions, crops and layout names, is the same for every segmenter.
    """

    def find(self, image: np.ndarray, px_per_mm: float) -> Segmentation: ...


@runtime_checkable
class PosePredictor(Protocol):
    """Predicts up to k contact poses per binary mask, in the mask's pixels.

    ``fixed`` (optional to support): per mask, contacts already on that film, in its pixels.
    Then the k poses are new ones, each valid on the film and clear of every fixed one and of
    each other under :func:`labflow.geometry.check_contacts`; fixed poses are never returned.
    A predictor without the argument serves normal prediction only (``labflow.placing`` says
    so in one line when asked to place beside fixed contacts).
    """

    def predict(
        self, masks: Sequence[np.ndarray], k: int,
        fixed: Sequence[Sequence[Pose]] | None = None,
    ) -> list[list[Pose]]: ...


@runtime_checkable
class Planner(Protocol):
    """Orders nodes into an open path from a start.

    ``cost`` is (n+1) x (n+1) with the start at row/column 0; the result lists node indices
    0..n-1 (cost index minus one), each once.
    """

    def plan(self, cost: np.ndarray) -> list[int]: ...


@runtime_checkable
class EndEffector(Protocol):
    """Measures at one contact pose; declares what its measurements hold."""

    schema: MeasurementSchema

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement: ...
    async def make_safe(self) -> None: ...


@runtime_checkable
class Analyser(Protocol):
    """Derives results from stored measurements."""

    def analyse(self, films: Sequence[Film], measurements: Sequence[Measurement]) -> dict: ...


@runtime_checkable
class Sink(Protocol):
    """Receives run events; a sink that raises is detached and the run goes on."""

    def handle(self, event: Event) -> None: ...
    def close(self) -> None: ...


Emit = Callable[[Any], Awaitable[None]]


@runtime_checkable
class Stage(Protocol):
    """A pipeline stage: reads items from ``inbox`` (None for a source) and emits items."""

    async def run(
        self, ctx: StageContext, inbox: AsyncIterator[Any] | None, emit: Emit
    ) -> None: ...


@runtime_checkable
class Command(Protocol):
    """A ``labflow`` subcommand or benchmark contributed by a plugin."""

    help: str

    def configure(self, parser: argparse.ArgumentParser) -> None: ...
    def run(self, args: argparse.Namespace) -> int: ...


Placer = Callable[[int], list[Pose]]  # place(n): up to n valid extra poses (robot mm)


@dataclass(frozen=True)
class FilmEvidence:
    """What a contact policy sees of one film once its planned contacts are measured.

    ``slide`` holds the other films of the same slide measured so far, each with its
    committed contacts: the raw material of the slide's trend.
    """

    film: Film
    measurements: Sequence[Measurement]
    slide: Sequence[tuple[Film, Sequence[Measurement]]] = ()
    batch: str = "0"


@runtime_checkable
class ContactPolicy(Protocol):
    """Decides whether a film deserves contacts beyond its planned ones, and where.

    ``place(n)`` returns up to ``n`` poses (robot mm) that are valid on the film's region and
    against every contact already on it, and against each other; a policy picks from them (or
    returns any poses of its own: the measure stage re-checks each before it is touched).
    Return at most ``max_extra`` poses, or none.
    """

    def extra_contacts(self, evidence: FilmEvidence, place: Placer,
                       max_extra: int) -> list[Pose]: ...


# --- What a running stage sees --------------------------------------------------------------


class StageContext(Protocol):
    """Everything a running stage may use; the engine hands each stage one of these.

    Stages never touch the engine: they pass safe points with :meth:`checkpoint`, commit
    through :meth:`record` and friends, and talk to devices through :meth:`device`.
    """

    node: StageNode
    graph: StageGraph
    recipe: Recipe
    registry: Registry
    layout: list[FilmSpec]
    run: RunInfo
    clock: Clock
    effector: EndEffector | None
    devices: dict[str, Any]
    all_devices: dict[str, Any]
    log: logging.Logger

    def rng(self, salt: str = "") -> np.random.Generator: ...
    def device(self, role: str) -> Any: ...
    async def checkpoint(self) -> None: ...
    async def publish(self, kind: str, **data: Any) -> None: ...
    def record_films(self, batch: str, films: Sequence[Film]) -> None: ...
    def record_targets(self, batch: str, targets: Sequence[Target],
                       unplaced: Sequence[Unplaced] = ()) -> list[Target]: ...
    def append_targets(self, batch: str, film: str, poses: Sequence[Pose]) -> list[Target]: ...
    def extra_targets(self, batch: str) -> dict[str, list[int]]: ...
    def committed(self, batch: str) -> list[Measurement]: ...
    def done(self, batch: str) -> set[tuple[str, int]]: ...
    def set_total(self, n: int) -> None: ...
    def add_total(self, n: int) -> None: ...
    def record_slide(self, key: str, batch: str, data: dict[str, Any]) -> None: ...
    async def record(self, batch: str, m: Measurement) -> None: ...
    async def wait_downstream(self) -> None: ...


# --- Optional capabilities: what the core looks for, declared instead of guessed ------------
#
# The core checks these with ``isinstance``; an object has a capability when it has the
# members, whatever it inherits from.


@runtime_checkable
class Openable(Protocol):
    """A device that connects before use; ``open`` may already send commands."""

    async def open(self) -> None: ...


@runtime_checkable
class Closable(Protocol):
    """A device (or sink) to release at the end of the run; ``close`` may be async."""

    def close(self) -> Awaitable[None] | None: ...


@runtime_checkable
class HasAddresses(Protocol):
    """A device that serves others (a simulated lab): ``${device.key}`` in a recipe is
    replaced by ``addresses[key]`` once it is open."""

    addresses: Mapping[str, str]


@runtime_checkable
class DeclaresAddresses(Protocol):
    """A device factory that names, before anything opens, the keys its devices will have in
    ``addresses`` (so ``labflow check`` can resolve ``${device.key}``)."""

    address_keys: Collection[str]


@runtime_checkable
class SeparatelyGuarded(Protocol):
    """A device made of independent parts: the coroutine methods named here each run under
    a lock of their own, not the device's lock."""

    separately_guarded: Collection[str]


@runtime_checkable
class MakesSafe(Protocol):
    """Something that can put the lab in a safe state (an end effector, a source meter)."""

    def make_safe(self) -> Awaitable[None] | None: ...


@runtime_checkable
class HasContactRules(Protocol):
    """An end effector whose contacts must obey geometric rules (checked before touchdown)."""

    rules: ContactRules


@runtime_checkable
class Configurable(Protocol):
    """A factory whose ``Params`` (a pydantic model) validates its recipe params, so that
    ``labflow check`` names a bad parameter's line before anything runs."""

    Params: type[Any]


@runtime_checkable
class AnalysesFilms(Protocol):
    """An analyser that also gives a result per film, as soon as a film's last planned pose
    is committed (while the robot moves on)."""

    def analyse_film(self, film: Film, measurements: Sequence[Measurement]) -> dict[str, Any]: ...


@runtime_checkable
class Describable(Protocol):
    """A stage that says what it will do, for ``labflow run --dry-run``."""

    def describe(self, graph: StageGraph) -> str: ...


@runtime_checkable
class Estimable(Protocol):
    """A stage that estimates its own duration in seconds (None: cannot tell)."""

    def estimate_s(self, graph: StageGraph) -> float | None: ...


@runtime_checkable
class PlansContacts(Protocol):
    """A stage that knows, before the run, how many contacts it will plan.

    The graph sums these into :attr:`StageGraph.planned_contacts` when it is compiled.
    """

    def planned_contacts(self, graph: StageGraph) -> int: ...


@runtime_checkable
class EstimatesContacts(Protocol):
    """An end-effector factory that models the seconds one contact takes."""

    def estimate_contact_s(self, graph: StageGraph) -> float | None: ...


# --- Factories, one type per plugin kind (see labflow.hookspecs) ----------------------------

DeviceFactory = Callable[..., Any]  # factory(**params) -> device
EndEffectorFactory = Callable[..., EndEffector]  # factory(devices: dict, **params)
SegmenterFactory = Callable[..., Segmenter]
PosePredictorFactory = Callable[..., PosePredictor]
PlannerFactory = Callable[..., Planner]
AnalyserFactory = Callable[..., Analyser]
SinkFactory = Callable[..., Sink]  # factory(run: RunInfo, **params)
StageFactory = Callable[..., Stage]
ContactPolicyFactory = Callable[..., ContactPolicy]  # factory(**options)
