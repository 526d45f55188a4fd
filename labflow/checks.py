"""Checking a loaded recipe against the installed plugins, before anything opens.

:func:`labflow.recipe.check` validates names and each plugin's own ``Params``, then calls
:func:`check_recipe` here for what it cannot see without knowing how plugins refer to each
other:

- a param that names another plugin (a stage's ``predictor``, ``planner``, ``segmenter``...),
  declared by the stage itself with :class:`PluginRef` on its ``Params`` field::

      predictor: Annotated[str, PluginRef("pose_predictor")] = Field("sdcnn")

- every ``${device.key}`` reference, against the address keys that the device's plugin
  declares statically in ``address_keys`` (a device that publishes ``addresses`` once open,
  such as the simulated lab, lists their keys there, so no device has to open to check; one
  that declares none is left to the run, which finds its addresses only once it is open).

Each problem is one :class:`~labflow.recipe.RecipeError` with the recipe's line and, where a
known name is close, a "did you mean".
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Any, TypeGuard

from pydantic import BaseModel, ValidationError

from labflow.plugins import KINDS, Registry, UnknownPluginError, closest, get_registry
from labflow.plugins import params_model as plugin_params_model
from labflow.protocols import DeclaresAddresses
from labflow.recipe import ADDRESS_REF, LoadedRecipe, address_hint, plugins_used, string_leaves
from labflow.schema import PLUGIN_KIND_KEY

Path = tuple[str | int, ...]


@dataclass(frozen=True)
class PluginRef:
    """Marks a ``Params`` field whose value names a registered plugin of ``kind``.

    ``options`` names the sibling field that holds that plugin's own params (a dict), so that
    ``labflow check`` validates them against the plugin's ``Params`` too."""

    kind: str
    options: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"PluginRef: unknown plugin kind '{self.kind}'")

    def __get_pydantic_json_schema__(self, core_schema: Any, handler: Any) -> dict[str, Any]:
        """Tag the field, so that ``labflow schema`` can list the registered names there."""
        schema = dict(handler(core_schema))
        schema[PLUGIN_KIND_KEY] = self.kind
        return schema


def check_recipe(loaded: LoadedRecipe, registry: Registry | None = None) -> LoadedRecipe:
    """Raise the first plugin reference or address reference that does not resolve."""
    registry = registry or get_registry()
    for kind, name, params, path in plugins_used(loaded):
        params_model = plugin_params_model(registry.get(kind, name))
        if params_model is not None:
            _check_plugin_refs(loaded, registry, params_model, params, (*path, "params"))
    _check_address_refs(loaded, registry)
    return loaded


def address_keys(factory: Any) -> tuple[str, ...] | None:
    """The address keys a device plugin declares, or None if it publishes none."""
    return tuple(factory.address_keys) if isinstance(factory, DeclaresAddresses) else None


# --- plugin names in params -------------------------------------------------------------------


def _check_plugin_refs(
    loaded: LoadedRecipe, registry: Registry, model: type[BaseModel], params: Any, path: Path
) -> None:
    """Walk the params the recipe gives (defaults are the plugin's own concern)."""
    if not isinstance(params, dict):
        return
    for field_name, info in model.model_fields.items():
        key = info.alias or field_name
        ref = next((m for m in info.metadata if isinstance(m, PluginRef)), None)
        if ref is not None:
            for name, at in string_leaves(params.get(key), (*path, key)):
                try:
                    registry.get(ref.kind, name)
                except UnknownPluginError as exc:
                    raise loaded.error(at, str(exc)) from None
            chosen = params.get(key, info.default)  # the default plugin may take options too
            if ref.options is not None and ref.options in params and isinstance(chosen, str):
                _check_options(loaded, registry, ref.kind, chosen, params[ref.options],
                               (*path, ref.options))
            continue
        if key not in params:
            continue
        value, here = params[key], (*path, key)
        for nested in _models_in(info.annotation):
            if isinstance(value, list):
                for i, item in enumerate(value):
                    _check_plugin_refs(loaded, registry, nested, item, (*here, i))
            else:
                _check_plugin_refs(loaded, registry, nested, value, here)


def _check_options(loaded: LoadedRecipe, registry: Registry, kind: str, name: str,
                   options: Any, path: Path) -> None:
    """``options`` against the ``Params`` of plugin ``name``, if it declares them."""
    model = plugin_params_model(registry.get(kind, name))
    if model is None or not isinstance(options, dict):
        return
    if model.model_config.get("extra") != "allow":  # the factory would refuse what is left
        unknown = sorted(set(map(str, options)) - _field_keys(model))
        if unknown:
            hint = closest(unknown[0], _field_keys(model))
            raise loaded.error((*path, unknown[0]), f"{kind} '{name}' has no parameter "
                               f"'{unknown[0]}'" + (f" (did you mean '{hint}'?)" if hint else ""))
    try:
        model.model_validate(options)
    except ValidationError as exc:
        first = exc.errors()[0]
        message = str(first["msg"]).removeprefix("Value error, ")
        raise loaded.error((*path, *first["loc"]), f"{kind} '{name}': {message}") from None


def _field_keys(model: type[BaseModel]) -> set[str]:
    return {info.alias or key for key, info in model.model_fields.items()}


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation may hold, through Optional, list and Annotated."""
    if _is_model(annotation):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def _is_model(value: Any) -> TypeGuard[type[BaseModel]]:
    return isinstance(value, type) and issubclass(value, BaseModel)


# --- ${device.key} ----------------------------------------------------------------------------


def _check_address_refs(loaded: LoadedRecipe, registry: Registry) -> None:
    devices = loaded.recipe.devices
    for name, dev in devices.items():
        for text, at in string_leaves(dev.params, ("devices", name, "params")):
            for match in ADDRESS_REF.finditer(text):
                device, key = match.groups()
                if device not in devices:
                    continue  # recipe.check reports a reference to an undeclared device
                plugin = devices[device].plugin
                keys = address_keys(registry.get("device", plugin))
                ref = match.group(0)
                if keys is None:
                    continue  # declares nothing: its addresses are known only once it is open
                if key not in keys:
                    raise loaded.error(
                        at, f"'{ref}': device '{device}' ({plugin}) has no address '{key}' "
                        f"({address_hint(key, keys)})"
                    )
