"""Reference docs generated from the code: every hook, protocol and data type, and every recipe
key. The generated parts of ``docs/plugins.md`` and ``docs/recipes.md`` sit between marker
comments; a test fails when they drift from what this renders. Regenerate them with::

    python -m labflow.scaffold.reference
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import sys
from pathlib import Path
from typing import Any, Protocol

START, END = "<!-- generated:{} start -->", "<!-- generated:{} end -->"
DOCS = Path(__file__).resolve().parents[2] / "docs"


# --- signatures, from the code ---------------------------------------------------------------


def _annotation(value: Any) -> str:
    if value is inspect.Parameter.empty:
        return ""
    return value if isinstance(value, str) else getattr(value, "__name__", repr(value))


def signature(fn: Any, name: str | None = None) -> str:
    """``name(arg: type, ...) -> type``, from the annotations as written in the source."""
    sig = inspect.signature(fn)
    params = []
    for p in sig.parameters.values():
        text = p.name
        if p.kind is p.VAR_POSITIONAL:
            text = "*" + text
        elif p.kind is p.VAR_KEYWORD:
            text = "**" + text
        if p.annotation is not p.empty:
            text += f": {_annotation(p.annotation)}"
        if p.default is not p.empty:
            text += f" = {p.default!r}"
        params.append(text)
    out = f"{name or fn.__name__}({', '.join(params)})"
    if sig.return_annotation is not sig.empty:
        out += f" -> {_annotation(sig.return_annotation)}"
    return out


def _first_line(obj: Any) -> str:
    return (inspect.getdoc(obj) or "").strip().split("\n\n")[0].replace("\n", " ")


def hooks() -> list[tuple[str, str]]:
    """(signature, doc) of every hookspec, in source order."""
    from labflow import hookspecs

    specs = [f for _, f in inspect.getmembers(hookspecs, inspect.isfunction)
             if hasattr(f, f"{hookspecs.PROJECT}_spec")]
    specs.sort(key=lambda f: f.__code__.co_firstlineno)
    return [(signature(f), _first_line(f)) for f in specs]


def protocols() -> list[tuple[str, str, list[str]]]:
    """(name, doc, member lines) of every Protocol in ``labflow.protocols``."""
    from labflow import protocols as mod

    out = []
    classes = [c for _, c in inspect.getmembers(mod, inspect.isclass)
               if c.__module__ == mod.__name__ and Protocol in getattr(c, "__mro__", ())
               and c is not Protocol]
    for cls in sorted(classes, key=lambda c: inspect.getsourcelines(c)[1]):
        members = [f"{k}: {v}" for k, v in cls.__dict__.get("__annotations__", {}).items()]
        for name, fn in cls.__dict__.items():
            if inspect.isfunction(fn) and not name.startswith("_"):
                prefix = "async def " if inspect.iscoroutinefunction(fn) else "def "
                members.append(prefix + signature(fn, name))
        bases = [b.__name__ for b in cls.__bases__ if b is not Protocol]
        out.append((cls.__name__ + (f"({', '.join(bases)})" if bases else ""),
                    _first_line(cls), members))
    return out


def data_types() -> list[tuple[str, str, list[str]]]:
    """(name, doc, fields) of every shared dataclass in ``labflow.protocols``."""
    from labflow import protocols as mod

    out = []
    for _, cls in inspect.getmembers(mod, dataclasses.is_dataclass):
        if isinstance(cls, type) and cls.__module__ == mod.__name__:
            fields = [f"{f.name}: {f.type}" for f in dataclasses.fields(cls)]
            out.append((cls.__name__, _first_line(cls), fields,
                        inspect.getsourcelines(cls)[1]))
    return [row[:3] for row in sorted(out, key=lambda r: r[3])]


def _cell(text: str) -> str:
    """Text for a Markdown table cell: a bare ``|`` would split the cell, even in code."""
    return text.replace("|", "\\|")


def render_plugin_reference() -> str:
    lines = ["### Hooks", "", "| hook | what it is for |", "| --- | --- |"]
    lines += [f"| `{_cell(sig)}` | {_cell(doc)} |" for sig, doc in hooks()]
    lines += ["", "### Protocols", "",
              "A plugin object needs only these members; nothing is inherited.", ""]
    for name, doc, members in protocols():
        lines += [f"**`{name}`**: {doc}", "", "```python"]
        lines += members or ["..."]
        lines += ["```", ""]
    lines += ["### Data types", "", "| type | fields | |", "| --- | --- | --- |"]
    for name, doc, fields in data_types():
        cells = ", ".join(f"`{_cell(f)}`" for f in fields)
        lines.append(f"| `{name}` | {cells} | {_cell(doc)} |")
    return "\n".join(lines) + "\n"


# --- the recipe schema --------------------------------------------------------------------


def _type(node: dict[str, Any], defs: dict[str, Any]) -> str:
    if "$ref" in node:
        return node["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in node:
        return " or ".join(_type(n, defs) for n in node["anyOf"])
    if "enum" in node:
        return " \\| ".join(json.dumps(v) for v in node["enum"])
    if "const" in node:
        return json.dumps(node["const"])
    kind = node.get("type", "any")
    if kind == "array":
        if "prefixItems" in node:
            return "[" + ", ".join(_type(n, defs) for n in node["prefixItems"]) + "]"
        return f"list of {_type(node.get('items', {}), defs)}"
    if kind == "object" and "additionalProperties" in node:
        extra = node["additionalProperties"]
        return f"map of {_type(extra, defs) if isinstance(extra, dict) else 'any'}"
    return {"integer": "int", "number": "float", "string": "str", "boolean": "bool",
            "null": "null", "object": "map"}.get(kind, kind)


def _limits(node: dict[str, Any]) -> str:
    names = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<",
             "minLength": "length >=", "maxLength": "length <=", "minItems": "items >="}
    parts = [f"{op} {node[k]}" for k, op in names.items() if k in node]
    for option in node.get("anyOf", []):
        parts += [f"{op} {option[k]}" for k, op in names.items() if k in option]
    return ", ".join(parts)


def render_recipe_reference() -> str:
    """A table per model of the recipe's JSON Schema: key, type, default, description."""
    from labflow.schema import json_schema

    schema = json_schema()
    defs = schema.get("$defs", {})
    models = [("Recipe", schema)] + sorted(defs.items())
    lines = []
    for name, model in models:
        if "properties" not in model:
            continue
        lines += [f"### `{name}`", ""]
        if model.get("description"):
            lines += [model["description"].strip().split("\n\n")[0].replace("\n", " "), ""]
        lines += ["| key | type | default | description |", "| --- | --- | --- | --- |"]
        required = set(model.get("required", []))
        for key, prop in model["properties"].items():
            default = "required" if key in required else (
                f"`{json.dumps(prop['default'])}`" if "default" in prop else "")
            text = prop.get("description", "")
            limits = _limits(prop)
            text = f"{text} ({limits})" if text and limits else text or limits
            lines.append(f"| `{key}` | {_type(prop, defs)} | {default} | {_cell(text)} |")
        lines.append("")
    return "\n".join(lines)


# --- the docs' generated sections ----------------------------------------------------------

SECTIONS = {"plugins.md": ("reference", render_plugin_reference),
            "recipes.md": ("schema", render_recipe_reference)}


def section(text: str, tag: str) -> str:
    """The generated part of a document (between its markers)."""
    start, end = START.format(tag), END.format(tag)
    if start not in text or end not in text:
        raise ValueError(f"no '{start}' ... '{end}' section")
    return text.split(start, 1)[1].split(end, 1)[0].strip("\n") + "\n"


def update(path: Path, tag: str, body: str) -> bool:
    """Rewrite the section in ``path``; True if it changed."""
    text = path.read_text()
    old = section(text, tag)
    if old == body:
        return False
    head, rest = text.split(START.format(tag), 1)
    tail = rest.split(END.format(tag), 1)[1]
    path.write_text(f"{head}{START.format(tag)}\n{body}{END.format(tag)}{tail}")
    return True


def main() -> int:
    for name, (tag, render) in SECTIONS.items():
        changed = update(DOCS / name, tag, render())
        print(f"docs/{name}: {'updated' if changed else 'up to date'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
