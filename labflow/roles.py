"""Does the device bound to each role have what the role needs? Answered without opening it.

An end effector (or a stage) declares ``roles``: each role it needs and the protocol (from
``labflow.protocols`` or its own) that the device in that role must satisfy. A device plugin is
judged by its factory: a class is checked for the protocol's methods; a factory function
declares what it returns (a ``provides`` attribute, or its return annotation). A factory that
tells neither is not judged.
"""

from __future__ import annotations

import re
import typing
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Protocol

from labflow.plugins import Registry, UnknownPluginError

if TYPE_CHECKING:
    from labflow.recipe import LoadedRecipe, RecipeError

RoleMap = Mapping[str, type]


def protocol_methods(protocol: type) -> list[str]:
    """The public methods a protocol asks for, its bases' first, in the order declared."""
    names: list[str] = []
    for base in reversed(protocol.__mro__):
        if base is Protocol or not getattr(base, "_is_protocol", False):
            continue
        names += [n for n, v in vars(base).items()
                  if callable(v) and not n.startswith("_") and n not in names]
    return names


def device_class(factory: Any) -> type | None:
    """What a device factory makes: the class itself, or what a factory function declares."""
    if isinstance(factory, type):
        return factory
    provides = getattr(factory, "provides", None)
    if isinstance(provides, type):
        return provides
    try:
        returned = typing.get_type_hints(factory).get("return")
    except Exception:  # an annotation that does not resolve tells nothing
        return None
    return returned if isinstance(returned, type) else None


def lacking(cls: type, protocol: type) -> list[str]:
    """The protocol's methods that ``cls`` does not have."""
    return [name for name in protocol_methods(protocol) if not callable(getattr(cls, name, None))]


def describe_protocol(protocol: type) -> str:
    """'a source meter' for ``SourceMeter``: the protocol's name in words, with its article."""
    words = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", protocol.__name__).lower()
    return ("an " if words[:1] in "aeiou" else "a ") + words


def role_problems(loaded: LoadedRecipe, registry: Registry) -> list[RecipeError]:
    """Every role whose device cannot do what the role needs, with the recipe line.

    The effector's roles are all required; a stage's are checked where the recipe binds them.
    """
    r = loaded.recipe
    users: list[tuple[tuple[str | int, ...], str, str, Mapping[str, str], bool]] = []
    if r.effector is not None:
        users.append((("effector",), "end_effector", r.effector.plugin, r.effector.devices, True))
    for i, stage in enumerate(r.pipeline):
        users.append((("pipeline", i), "stage", stage.stage, stage.devices, False))
    problems: list[RecipeError] = []
    for path, kind, plugin, bound, required in users:
        roles = _declared_roles(registry, kind, plugin)
        for role, protocol in roles.items():
            device = bound.get(role)
            if device is None:
                if required:
                    problems.append(loaded.error(
                        (*path, "devices"), f"{plugin} needs a device for role '{role}' "
                        f"({describe_protocol(protocol)})"))
                continue
            problem = _device_problem(r, registry, device, protocol)
            if problem:
                problems.append(loaded.error((*path, "devices", role), problem))
    return problems


def _declared_roles(registry: Registry, kind: str, plugin: str) -> RoleMap:
    try:
        factory = registry.get(kind, plugin)
    except UnknownPluginError:
        return {}
    roles = getattr(factory, "roles", None)
    return roles if isinstance(roles, Mapping) else {}


def _device_problem(recipe: Any, registry: Registry, device: str, protocol: type) -> str:
    spec = recipe.devices.get(device)
    if spec is None:
        return ""  # an undeclared device is reported by the recipe check itself
    try:
        cls = device_class(registry.get("device", spec.plugin))
    except UnknownPluginError:
        return ""
    missing = lacking(cls, protocol) if cls is not None else []
    if not missing:
        return ""
    return (f"device '{device}' ({spec.plugin}) is not {describe_protocol(protocol)} "
            f"(lacks {', '.join(missing)})")
