"""Recipes: YAML -> a validated, typed model. Errors name the file, the line and the field.

A recipe declares devices, one end effector, the substrate's layout metadata, a linear pipeline
of stages, and where output and live streams go. Plugin names are checked against the
registry, and each plugin's ``Params`` model (when its factory has one) validates its params,
so ``labflow check`` catches a typo in a stage parameter before anything moves.
"""

from __future__ import annotations

import hashlib
import re
import types
import typing
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from labflow import yamlsafe
from labflow.errors import StageError
from labflow.filmids import film_id
from labflow.plugins import Registry, UnknownPluginError, closest, get_registry
from labflow.plugins import params_model as plugin_params_model
from labflow.protocols import HasAddresses
from labflow.roles import role_problems
from labflow.storage import STORE_HELP, StoreURL

# ``${device.key}`` in a device's params: ``key`` of an earlier device's ``addresses``.
ADDRESS_REF = re.compile(r"\$\{([A-Za-z_][\w-]*)\.([\w-]+)\}")


class RecipeError(ValueError):
    """A recipe that cannot be used. ``str()`` is the one-line message for the user."""

    def __init__(self, source: str, line: int | None, field: str, message: str) -> None:
        self.source, self.line, self.field, self.message = source, line, field, message
        where = f"{source}:{line}" if line else source
        super().__init__(f"{where}: {field + ': ' if field else ''}{message}")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DeviceSpec(_Model):
    plugin: str = Field(description="registered device name")
    params: dict[str, Any] = Field(default_factory=dict, description="passed to the factory")


class EffectorSpec(_Model):
    plugin: str = Field(description="registered end-effector name")
    devices: dict[str, str] = Field(
        default_factory=dict, description="role the effector expects -> declared device name"
    )
    params: dict[str, Any] = Field(default_factory=dict)


class StageSpec(_Model):
    stage: str = Field(description="registered pipeline-stage name")
    name: str | None = Field(default=None, description="label in the stage graph")
    devices: dict[str, str] = Field(default_factory=dict, description="role -> device name")
    params: dict[str, Any] = Field(default_factory=dict)

    @property
    def label(self) -> str:
        return self.name or self.stage


class SinkSpec(_Model):
    plugin: str = Field(description="registered sink name")
    params: dict[str, Any] = Field(default_factory=dict)


class AnalyserSpec(_Model):
    plugin: str = Field(description="registered analyser name")
    params: dict[str, Any] = Field(default_factory=dict)


class GridSpec(_Model):
    rows: int = Field(ge=1, le=1000)
    cols: int = Field(ge=1, le=1000)
    pitch_mm: float = Field(gt=0)
    origin_mm: tuple[float, float] = (0.0, 0.0)


class LinspaceSpec(_Model):
    linspace: tuple[float, float] = Field(description="first and last value, over all positions")


class FilmSpec(_Model):
    id: str
    row: int | None = None
    col: int | None = None
    metadata: dict[str, Any] = Field(default_factory=dict)


class LayoutSpec(_Model):
    """Where films were deposited and what each one is (e.g. its composition)."""

    grid: GridSpec | None = None
    metadata: dict[str, LinspaceSpec | list[Any] | str | float | int | bool] = Field(
        default_factory=dict,
        description="per-position values over the grid (row-major): a list, a linspace, or "
        "one constant",
    )
    missing: list[tuple[int, int]] = Field(default_factory=list, description="[row, col] gaps")
    films: list[FilmSpec] = Field(default_factory=list, description="explicit films")

    @model_validator(mode="after")
    def _lists_fit_grid(self) -> LayoutSpec:
        n = self.grid.rows * self.grid.cols if self.grid else 0
        for key, value in self.metadata.items():
            if not self.grid:
                raise ValueError(f"metadata '{key}' needs a grid")
            if isinstance(value, list) and len(value) != n:
                raise ValueError(f"metadata '{key}' has {len(value)} values for {n} positions")
        return self

    def positions(self) -> list[FilmSpec]:
        """Every film in the layout: the grid's (row-major, gaps removed), then explicit ones."""
        out: list[FilmSpec] = []
        if self.grid:
            g, n = self.grid, self.grid.rows * self.grid.cols
            gaps = {tuple(m) for m in self.missing}
            for i in range(n):
                r, c = divmod(i, g.cols)
                if (r, c) in gaps:
                    continue
                meta = {k: _value_at(v, i, n) for k, v in self.metadata.items()}
                out.append(FilmSpec(id=film_id(r, c), row=r, col=c, metadata=meta))
        return out + list(self.films)


def _value_at(value: Any, i: int, n: int) -> Any:
    if isinstance(value, LinspaceSpec):
        a, b = value.linspace
        return a if n == 1 else a + (b - a) * i / (n - 1)
    return value[i] if isinstance(value, list) else value


class OutputSpec(_Model):
    dir: str = Field(default="runs", description="parent folder of run directories")
    synchronous: Literal["normal", "full"] = Field(
        default="normal",
        description="SQLite durability: normal survives a killed process, full survives power loss",
    )
    store: StoreURL | None = Field(default=None, description=STORE_HELP)


class ClockSpec(_Model):
    simulated: bool = Field(
        default=False, description="simulated time: only modelled device time counts"
    )
    time_scale: float = Field(
        default=1000.0, gt=0, description="simulated seconds per wall second (inf: flat out)"
    )


class StreamSpec(_Model):
    sinks: list[SinkSpec] = Field(default_factory=list)


class Recipe(_Model):
    """A whole recipe."""

    name: str = Field(min_length=1, max_length=200)
    description: str = ""
    seed: int = 0
    devices: dict[str, DeviceSpec] = Field(default_factory=dict)
    effector: EffectorSpec | None = None
    layout: LayoutSpec = Field(default_factory=LayoutSpec)
    pipeline: list[StageSpec] = Field(min_length=1)
    output: OutputSpec = Field(default_factory=OutputSpec)
    clock: ClockSpec = Field(default_factory=ClockSpec)
    stream: StreamSpec = Field(default_factory=StreamSpec)
    analysis: list[AnalyserSpec] = Field(
        default_factory=list, description="analysers run as each film and slide completes"
    )


class LoadedRecipe:
    """A validated recipe with its source text, hash and the line of every field."""

    def __init__(self, recipe: Recipe, text: str, source: str, lines: dict) -> None:
        self.recipe, self.text, self.source, self.lines = recipe, text, source, lines
        self.hash = hashlib.sha256(text.encode()).hexdigest()

    def line_of(self, *path: str | int) -> int | None:
        return _line_for(self.lines, path)

    def error(self, path: tuple[str | int, ...], message: str) -> RecipeError:
        """A RecipeError pointing at ``path`` in this recipe."""
        return RecipeError(self.source, _line_for(self.lines, path), _dotted(path), message)


# --- device addresses ------------------------------------------------------------------------


def resolve_addresses(params: Any, devices: Mapping[str, object]) -> Any:
    """Replace ``${device.key}`` in string params with ``devices[device].addresses[key]``.

    This is how a recipe points real drivers at simulators it started in-process: the
    simulated lab is a device declared first, and its ``addresses`` (ports, VISA resources)
    are only known once it is open (:class:`~labflow.protocols.HasAddresses`).
    """
    if isinstance(params, dict):
        return {k: resolve_addresses(v, devices) for k, v in params.items()}
    if isinstance(params, list):
        return [resolve_addresses(v, devices) for v in params]
    if not isinstance(params, str):
        return params

    def lookup(match: re.Match[str]) -> str:
        device, key = match.groups()
        if device not in devices:
            raise StageError(f"'{match.group(0)}': device '{device}' is not open yet")
        opened = devices[device]
        addresses = opened.addresses if isinstance(opened, HasAddresses) else {}
        if key not in addresses:
            raise StageError(f"'{match.group(0)}': device '{device}' has no address '{key}' "
                             f"({address_hint(key, addresses)})")
        return str(addresses[key])

    return ADDRESS_REF.sub(lookup, params)


def address_hint(key: str, keys: typing.Iterable[str]) -> str:
    """What to say of a missing address ``key``: the close one, and every key there is."""
    keys = list(keys)
    if not keys:
        return "it publishes none: a device that serves others sets `addresses` in open()"
    have = "it has " + ", ".join(keys)
    hint = closest(key, keys)
    return f"did you mean '{hint}'? {have}" if hint else have


def _dotted(loc: tuple[str | int, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _line_for(lines: dict, loc: tuple) -> int | None:
    for n in range(len(loc), -1, -1):
        if tuple(loc[:n]) in lines:
            return lines[tuple(loc[:n])]
    return None


def _unwrap(annotation: Any) -> list[Any]:
    """The concrete types an annotation may hold (through Optional, unions and Annotated)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return [t for arg in typing.get_args(annotation) for t in _unwrap(arg)]
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(annotation)[0])
    return [annotation]


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model that owns the field at ``loc``, for suggesting valid keys."""
    current: Any = model
    for part in loc:
        candidates = _unwrap(current)
        nxt = None
        for cand in candidates:
            origin = typing.get_origin(cand)
            if isinstance(cand, type) and issubclass(cand, BaseModel) and isinstance(part, str):
                if part in cand.model_fields:
                    nxt = cand.model_fields[part].annotation
            elif origin is list and isinstance(part, int):
                nxt = typing.get_args(cand)[0]
            elif origin is dict and isinstance(part, str):
                nxt = typing.get_args(cand)[1]
            if nxt is not None:
                break
        if nxt is None:
            return None
        current = nxt
    for cand in _unwrap(current):
        if isinstance(cand, type) and issubclass(cand, BaseModel):
            return cand
    return None


def _from_validation(
    exc: ValidationError, model: type[BaseModel], source: str, lines: dict, prefix: tuple = ()
) -> RecipeError:
    # An unknown key is usually a typo of a missing one: report it first, with a suggestion.
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    err = errors[0]
    # Drop pydantic's union-branch tags (e.g. 'LinspaceSpec') so the path is the user's own.
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p[:1].isupper()))
    full = (*prefix, *loc)
    if err["type"] == "extra_forbidden":
        owner = _model_at(model, loc[:-1])
        hint = closest(str(loc[-1]), owner.model_fields) if owner else None
        message = f"unknown key '{loc[-1]}'" + (f" (did you mean '{hint}'?)" if hint else "")
        return RecipeError(source, _line_for(lines, full), _dotted(full[:-1]), message)
    message = err["msg"]
    if err["type"] == "missing":
        message = "required field is missing"
    return RecipeError(source, _line_for(lines, full), _dotted(full), message)


def parse(text: str | bytes, source: str = "<recipe>") -> LoadedRecipe:
    """Read and validate a recipe's structure (plugins are checked by :func:`check`)."""
    try:
        data, lines = yamlsafe.load(text)
    except yamlsafe.YamlError as exc:
        raise RecipeError(source, exc.line, "", exc.message) from None
    if not isinstance(data, dict):
        kind = "a list" if isinstance(data, list) else f"a {type(data).__name__}"
        raise RecipeError(source, 1, "", f"the top level must be a mapping of keys, not {kind}")
    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as exc:
        raise _from_validation(exc, Recipe, source, lines) from None
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    loaded = LoadedRecipe(recipe, text, source, lines)
    _check_film_ids(loaded)
    return loaded


def _check_film_ids(loaded: LoadedRecipe) -> None:
    """Refuse two films with one id: the store keys every measurement by film id."""
    layout = loaded.recipe.layout
    positions = layout.positions()
    n_grid = len(positions) - len(layout.films)
    seen: dict[str, str] = {}  # id -> where it was first given, in the user's words
    for i, film in enumerate(positions):
        path: tuple[str | int, ...] = (
            ("layout", "grid") if i < n_grid else ("layout", "films", i - n_grid, "id")
        )
        if film.id in seen:
            raise loaded.error(path, f"film id '{film.id}' is already used by {seen[film.id]}")
        if i < n_grid:
            seen[film.id] = f"the grid (row {film.row}, column {film.col})"
        else:
            line = loaded.line_of(*path)
            seen[film.id] = f"layout.films[{i - n_grid}]" + (f" on line {line}" if line else "")


def load(path: str | Path) -> LoadedRecipe:
    """Read, parse and validate the structure of a recipe file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise RecipeError(str(path), None, "", f"cannot read recipe: {exc.strerror}") from None
    if len(data) > yamlsafe.MAX_BYTES:
        raise RecipeError(
            str(path), None, "", f"file is too large ({len(data) / 2**20:.1f} MiB; limit 1 MiB)"
        )
    return parse(data, str(path))


def _check_plugin(
    loaded: LoadedRecipe, registry: Registry, kind: str, name: str, params: dict, path: tuple
) -> None:
    try:
        factory = registry.get(kind, name)
    except UnknownPluginError as exc:
        key = path + (("stage",) if kind == "stage" else ("plugin",))
        raise loaded.error(key, str(exc)) from None
    params_model = plugin_params_model(factory)
    if params_model is not None:
        try:
            params_model.model_validate(params)
        except ValidationError as exc:
            raise _from_validation(
                exc, params_model, loaded.source, loaded.lines, (*path, "params")
            ) from None


def plugins_used(loaded: LoadedRecipe) -> Iterator[tuple[str, str, dict, tuple]]:
    """(kind, name, params, path) of every plugin the recipe names, in recipe order."""
    r = loaded.recipe
    for name, dev in r.devices.items():
        yield "device", dev.plugin, dev.params, ("devices", name)
    if r.effector:
        yield "end_effector", r.effector.plugin, r.effector.params, ("effector",)
    for i, stage in enumerate(r.pipeline):
        yield "stage", stage.stage, stage.params, ("pipeline", i)
    for i, sink in enumerate(r.stream.sinks):
        yield "sink", sink.plugin, sink.params, ("stream", "sinks", i)
    for i, spec in enumerate(r.analysis):
        yield "analyser", spec.plugin, spec.params, ("analysis", i)


def string_leaves(value: Any, path: tuple = ()) -> Iterator[tuple[str, tuple]]:
    """Every string in nested params, with its path."""
    if isinstance(value, str):
        yield value, path
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from string_leaves(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from string_leaves(v, (*path, i))


def check(loaded: LoadedRecipe, registry: Registry | None = None) -> LoadedRecipe:
    """Check plugin names, plugin params and cross-references; raise the first problem.

    Everything that can be known before a device opens is checked here, so ``labflow check``,
    ``labflow run`` and every other caller refuse the same recipes.
    """
    registry = registry or get_registry()
    r = loaded.recipe
    for kind, name, params, path in plugins_used(loaded):
        _check_plugin(loaded, registry, kind, name, params, path)
    users: list[tuple[tuple, dict[str, str]]] = []
    if r.effector:
        users.append((("effector",), r.effector.devices))
    users += [(("pipeline", i), stage.devices) for i, stage in enumerate(r.pipeline)]
    for path, devices in users:
        for role, device in devices.items():
            if device not in r.devices:
                hint = closest(device, r.devices)
                message = f"device '{device}' is not declared under 'devices'" + (
                    f" (did you mean '{hint}'?)" if hint else ""
                )
                raise loaded.error((*path, "devices", role), message)
    declared: list[str] = []
    for name, dev in r.devices.items():
        for ref in _address_refs(dev.params):
            if ref not in declared:
                raise loaded.error(
                    ("devices", name, "params"),
                    f"'${{{ref}.…}}' must name a device declared above '{name}'",
                )
        declared.append(name)
    labels = [s.label for s in r.pipeline]
    for i, label in enumerate(labels):
        if label in labels[:i]:
            raise loaded.error(("pipeline", i), f"two stages are labelled '{label}'; name one")
    for problem in role_problems(loaded, registry):  # each role's device can do its part
        raise problem
    # Plugin names inside params, ${device.key} against declared keys (labflow.checks, which
    # builds on this module: hence the import here).
    from labflow.checks import check_recipe

    return check_recipe(loaded, registry)


def _address_refs(value: Any) -> list[str]:
    """Device names referenced as ``${device.key}`` anywhere in ``value``."""
    return [device for text, _ in string_leaves(value) for device, _ in ADDRESS_REF.findall(text)]


def load_checked(path: str | Path, registry: Registry | None = None) -> LoadedRecipe:
    """Load a recipe file and run every check on it."""
    return check(load(path), registry)
