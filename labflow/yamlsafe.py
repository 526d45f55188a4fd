"""A hardened YAML reader that remembers where every value came from.

PyYAML's safe loader is used only to *compose* the node tree; values are then built here, so
that aliases are counted (an alias bomb stops at a node cap instead of expanding), only plain
data tags are accepted (no object construction), duplicate keys are refused, and each value's
line number is kept for error messages.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

MAX_BYTES = 1 << 20  # 1 MiB: a hand-written recipe is far smaller
MAX_NODES = 50_000  # counted with aliases expanded
MAX_DEPTH = 64

_STD = "tag:yaml.org,2002:"
_SCALAR_TAGS = {_STD + t for t in ("str", "int", "float", "bool", "null", "timestamp")}

PathKey = tuple[str | int, ...]


class YamlError(ValueError):
    """A document that cannot be read; ``line`` is 1-based, or None when unknown."""

    def __init__(self, message: str, line: int | None = None) -> None:
        super().__init__(message)
        self.message, self.line = message, line


class _Builder:
    def __init__(self) -> None:
        self.lines: dict[PathKey, int] = {}
        self.count = 0
        self._scalars = yaml.SafeLoader("")

    def build(self, node: yaml.Node, path: PathKey) -> Any:
        self.count += 1
        line = node.start_mark.line + 1
        if self.count > MAX_NODES:
            raise YamlError(f"document expands to more than {MAX_NODES} nodes (alias bomb?)", line)
        if len(path) > MAX_DEPTH:
            raise YamlError(f"nesting deeper than {MAX_DEPTH} levels", line)
        self.lines.setdefault(path, line)
        if isinstance(node, yaml.ScalarNode):
            if node.tag not in _SCALAR_TAGS:
                raise YamlError(f"tag '{node.tag}' is not allowed", line)
            return self._scalars.construct_object(node)
        if isinstance(node, yaml.SequenceNode):
            if node.tag != _STD + "seq":
                raise YamlError(f"tag '{node.tag}' is not allowed", line)
            return [self.build(item, (*path, i)) for i, item in enumerate(node.value)]
        if isinstance(node, yaml.MappingNode):
            if node.tag != _STD + "map":
                raise YamlError(f"tag '{node.tag}' is not allowed", line)
            return self._mapping(node, path)
        raise YamlError("unsupported YAML node", line)

    def _mapping(self, node: yaml.MappingNode, path: PathKey) -> dict[str, Any]:
        out: dict[str, Any] = {}
        merged: dict[str, Any] = {}
        for key_node, value_node in node.value:
            line = key_node.start_mark.line + 1
            if key_node.tag == _STD + "merge":
                value = self.build(value_node, path)
                for part in value if isinstance(value, list) else [value]:
                    if not isinstance(part, dict):
                        raise YamlError("a merge key '<<' needs a mapping", line)
                    merged.update(part)
                continue
            key = self.build(key_node, (*path, "<key>"))
            if not isinstance(key, str | int | float | bool) or key is None:
                raise YamlError("mapping keys must be plain scalars", line)
            key = str(key)
            if key in out:
                raise YamlError(f"duplicate key '{key}'", line)
            self.lines[(*path, key)] = line
            out[key] = self.build(value_node, (*path, key))
        return {**merged, **out}


def load(text: str | bytes) -> tuple[Any, dict[PathKey, int]]:
    """Parse one YAML document; return its data and the line of every path in it."""
    if isinstance(text, bytes):
        if len(text) > MAX_BYTES:
            raise YamlError(f"file is too large ({len(text) / 2**20:.1f} MiB; limit 1 MiB)")
        if b"\x00" in text:
            raise YamlError("file is binary, not YAML text")
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise YamlError(f"file is not UTF-8 text (byte {exc.start})") from None
    if len(text) > MAX_BYTES:
        raise YamlError(f"file is too large ({len(text) / 2**20:.1f} MiB; limit 1 MiB)")
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "invalid YAML"
        raise YamlError(problem, mark.line + 1 if mark else None) from None
    except yaml.YAMLError as exc:
        raise YamlError(f"invalid YAML: {exc}") from None
    except RecursionError:
        raise YamlError("nesting too deep") from None
    if node is None:
        raise YamlError("file is empty")
    builder = _Builder()
    return builder.build(node, ()), builder.lines


def load_file(path: str | Path) -> tuple[Any, dict[PathKey, int]]:
    """Read and parse a YAML file (see :func:`load`)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_BYTES:
            raise YamlError(f"file is too large ({size / 2**20:.1f} MiB; limit 1 MiB)")
        data = p.read_bytes()
    except OSError as exc:
        raise YamlError(f"cannot read file: {exc.strerror}") from None
    return load(data)
