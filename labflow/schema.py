"""The recipe's JSON Schema, for editors: every key, and each plugin's own params.

``labflow schema`` prints it. With a registry, each place that names a plugin lists the
registered names and checks that plugin's params, so an editor completes them as it types.
"""

from __future__ import annotations

from typing import Any

from pydantic import PydanticUserError

from labflow.plugins import Registry
from labflow.plugins import params_model as plugin_params_model
from labflow.recipe import Recipe

# In a params field's JSON Schema: the field names a plugin of this kind (labflow.checks).
PLUGIN_KIND_KEY = "x-labflow-plugin-kind"

# Where a recipe names a plugin: (registry kind, the spec's model, the key holding the name).
_PLUGIN_SPECS = (
    ("device", "DeviceSpec", "plugin"),
    ("end_effector", "EffectorSpec", "plugin"),
    ("stage", "StageSpec", "stage"),
    ("sink", "SinkSpec", "plugin"),
    ("analyser", "AnalyserSpec", "plugin"),
)


def json_schema(plugins: Registry | None = None) -> dict[str, Any]:
    """The JSON Schema of a recipe, for editors.

    With ``plugins``, each place that names a plugin lists the registered names, and its
    ``params`` follow that plugin's ``Params`` model (JSON Schema ``if``/``then`` on the name),
    so that an editor completes and checks them too.
    """
    schema = Recipe.model_json_schema()
    if plugins is None:
        return schema
    defs = schema["$defs"]
    for kind, spec, key in _PLUGIN_SPECS:
        names = plugins.names(kind)
        defs[spec]["properties"][key]["enum"] = names
        branches = []
        for name in names:
            params_model = plugin_params_model(plugins.get(kind, name))
            if params_model is None:
                continue
            ref = f"{kind}.{name}"
            try:
                params = params_model.model_json_schema(ref_template=f"#/$defs/{ref}.{{model}}")
            except PydanticUserError:  # a type JSON Schema cannot express: leave it free-form
                continue
            _list_plugin_names(params, plugins)
            defs.update({f"{ref}.{k}": v for k, v in params.pop("$defs", {}).items()})
            defs[ref] = params
            branches.append({
                "if": {"properties": {key: {"const": name}}, "required": [key]},
                "then": {"properties": {"params": {"$ref": f"#/$defs/{ref}"}}},
            })
        if branches:
            defs[spec]["allOf"] = branches
    return schema


def _list_plugin_names(node: Any, plugins: Registry) -> None:
    """Give each params field that names a plugin the registered names, as an ``enum``."""
    if isinstance(node, list):
        for item in node:
            _list_plugin_names(item, plugins)
    if not isinstance(node, dict):
        return
    kind = node.get(PLUGIN_KIND_KEY)
    if kind is not None:
        strings = [node] if node.get("type") == "string" else node.get("anyOf", [])
        for branch in strings:
            if branch.get("type") == "string":
                branch["enum"] = plugins.names(kind)
    for value in node.values():
        _list_plugin_names(value, plugins)
