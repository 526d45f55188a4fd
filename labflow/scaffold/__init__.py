"""``labflow new-plugin NAME --kind KIND``: a working, installable plugin package to start from.

Templates live in ``templates/<kind>/`` beside the shared ``templates/common/`` files; the
package goes under ``src/`` (a ``src/`` layout: the project folder, named like the package, can
never be imported in its place). Paths
holding ``PACKAGE`` or ``NAME`` are renamed, ``.tmpl`` is dropped, and these placeholders are
filled in: ``{{package}}`` (the Python package, NAME itself), ``{{name}}`` (the registered
name: NAME with ``-`` for ``_``), ``{{dist}}`` (the distribution), ``{{Class}}`` (a class name),
``{{kind}}``, ``{{kind_label}}`` and ``{{summary}}``.
"""

from __future__ import annotations

import importlib.util
import keyword
import re
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

from labflow.errors import UsageError

TEMPLATES = Path(__file__).with_name("templates")
_PACKAGE = re.compile(r"[a-z][a-z0-9_]*")


@dataclass(frozen=True)
class Kind:
    registry_kinds: tuple[str, ...]  # what the generated package registers, by registry kind
    label: str
    summary: str


KINDS: dict[str, Kind] = {
    "effector": Kind(("end_effector",), "end effector",
                     "A single-point resistance end effector (move, touch down, bias, lift)."),
    "device": Kind(("device",), "device",
                   "A minimal SCPI source meter over pyvisa: sweep and make_safe."),
    "serial-device": Kind(("device", "end_effector"), "serial device",
                          "A contact probe on a serial line protocol: driver, simulator, "
                          "effector."),
    "segmenter": Kind(("segmenter",), "segmenter",
                      "A colour-contrast film segmenter (Otsu threshold, connected parts)."),
    "predictor": Kind(("pose_predictor",), "pose predictor",
                      "Contact poses where the film is deepest, checked by the core rules."),
    "planner": Kind(("planner",), "planner",
                    "A nearest-neighbour path improved by 2-opt."),
    "analyser": Kind(("analyser",), "analyser",
                     "Per-film medians of a measured field, and its trend with a metadata key."),
    "sink": Kind(("sink",), "sink", "Writes every run event as a JSON line in the run directory."),
    "stage": Kind(("stage",), "pipeline stage",
                  "Keeps at most N planned contacts per film, in the planned order."),
}


def class_name(package: str) -> str:
    return "".join(part.capitalize() for part in package.split("_") if part)


def check_name(name: str, kind: str, dest: Path) -> None:
    """Raise a one-line :class:`UsageError` for a name that cannot become this plugin."""
    if kind not in KINDS:
        raise UsageError(f"unknown plugin kind '{kind}' (choose from {', '.join(KINDS)})")
    if not _PACKAGE.fullmatch(name) or keyword.iskeyword(name) or len(name) > 60:
        raise UsageError(
            f"'{name}' is not a valid package name: use lowercase letters, digits and "
            "underscores, starting with a letter (e.g. my_probe)"
        )
    target = dest / name
    if target.exists():
        raise UsageError(f"{target} already exists; choose another name or --dir")
    if any(ep.name == name for ep in entry_points(group="labflow")):
        raise UsageError(f"a labflow plugin named '{name}' is already installed")
    if importlib.util.find_spec(name) is not None:
        raise UsageError(f"'{name}' is already an importable module; choose another name")
    from labflow.plugins import get_registry

    registry = get_registry()
    registered = name.replace("_", "-")
    for registry_kind in KINDS[kind].registry_kinds:
        if registered in registry.names(registry_kind):
            owner = registry.entry(registry_kind, registered).plugin
            label = registry_kind.replace("_", " ")
            raise UsageError(f"{label} '{registered}' is already registered by '{owner}'")


def _fill(text: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", value)
    return text


def generate(name: str, kind: str, dest: str | Path = ".") -> Path:
    """Write the plugin package ``dest/name`` for ``kind``; returns its directory."""
    dest = Path(dest)
    check_name(name, kind, dest)
    spec = KINDS[kind]
    values = {
        "package": name,
        "name": name.replace("_", "-"),
        "dist": name.replace("_", "-"),
        "Class": class_name(name),
        "kind": kind,
        "kind_label": spec.label,
        "summary": spec.summary,
    }
    root = dest / name
    written = []
    for base in (TEMPLATES / "common", TEMPLATES / kind):
        for src in sorted(base.rglob("*.tmpl")):
            rel = src.relative_to(base).as_posix().removesuffix(".tmpl")
            rel = rel.replace("PACKAGE", values["package"]).replace("NAME", values["name"])
            written.append((root / rel, _fill(src.read_text(), values)))
    try:
        for path, text in written:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    except OSError as exc:
        raise UsageError(f"cannot write {root}: {exc.strerror}") from None
    return root
