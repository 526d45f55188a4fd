"""Benchmark code lives in each plugin's ``bench`` subpackage, apart from the runtime.

Read from the source (ast), so a stray import fails here before it slows every run: no module
outside a ``bench`` subpackage imports one, except the plugin's ``__init__`` registering its
benchmarks from its own ``bench`` package (the light entry: name, help, arguments); and no
benchmark reaches into another plugin's private (``_underscore``) names.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PLUGINS = ROOT / "plugins"
BENCHMARKS = {"engine", "measure", "campaign", "maps", "placement", "planners", "poses", "sim",
              "sim-wire", "stations", "sweep", "vision"}


def _modules() -> Iterator[tuple[str, Path]]:
    """(dotted name, file) of every module in the core and the built-in plugins."""
    for base, top in ((ROOT, ROOT / "labflow"), (PLUGINS, PLUGINS)):
        for path in sorted(top.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            yield ".".join(parts), path


def _imports(name: str, path: Path) -> Iterator[tuple[int, str, list[str]]]:
    """(line, absolute module, imported names) for each import statement, relative ones
    resolved against ``name``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([module] if module else []))
            names = [a.name for a in node.names]
            yield node.lineno, module, names
            for n in names:  # `from pkg import bench` imports the module pkg.bench
                if _is_module(f"{module}.{n}"):
                    yield node.lineno, f"{module}.{n}", []


def _is_module(dotted: str) -> bool:
    """Whether ``dotted`` names a module (not a function or class) of the core or a plugin."""
    base = ROOT if dotted.split(".")[0] == "labflow" else PLUGINS
    path = base.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _in_bench(name: str) -> bool:
    parts = name.split(".")
    return len(parts) >= 2 and parts[0].startswith("labflow_") and parts[1] == "bench"


def test_every_plugin_with_benchmarks_has_a_bench_package():
    owners = {name.split(".")[0] for name, _ in _modules() if _in_bench(name)}
    assert owners == {"labflow_demo", "labflow_fourpoint", "labflow_maps", "labflow_planners",
                      "labflow_sdcnn", "labflow_sim", "labflow_vision"}
    stray = [str(p.relative_to(ROOT)) for name, p in _modules()
             if not _in_bench(name) and "bench" in p.stem]
    assert stray == []


def test_no_runtime_module_imports_benchmark_code():
    bad = []
    for name, path in _modules():
        if _in_bench(name):
            continue
        plugin = name.split(".")[0]
        registration = name == plugin and plugin.startswith("labflow_")
        for line, module, _ in _imports(name, path):
            if not _in_bench(module):
                continue
            if registration and module == f"{plugin}.bench":
                continue  # the one registration point: the light entry of its own benchmarks
            bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert bad == []


def _plugin_aliases(tree: ast.AST) -> dict[str, str]:
    """Local name -> plugin package, for names bound to a plugin's modules by an import."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("labflow_"):
                    out[a.asname or a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("labflow_"):
            for a in node.names:
                out[a.asname or a.name] = node.module.split(".")[0]  # type: ignore[union-attr]
    return out


def test_no_benchmark_imports_another_plugins_private_names():
    bad = []
    for name, path in _modules():
        if not _in_bench(name):
            continue
        plugin = name.split(".")[0]
        for line, module, names in _imports(name, path):
            owner = module.split(".")[0]
            if not owner.startswith("labflow_") or owner == plugin:
                continue
            private = [p for p in module.split(".") if p.startswith("_")]
            private += [n for n in names if n.startswith("_")]
            if private:
                bad.append(f"{path.relative_to(ROOT)}:{line} {module}: {private}")
        tree = ast.parse(path.read_text(encoding="utf-8"))
        aliases = _plugin_aliases(tree)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                    and not node.attr.startswith("__") and isinstance(node.value, ast.Name)
                    and aliases.get(node.value.id, plugin) != plugin):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.value.id}.{node.attr}")
    assert bad == []


@pytest.mark.parametrize(("source", "expected"), [
    ("from labflow_demo.bench.engine import engine_run", []),
    ("from labflow_demo.bench.engine import _bare_run", ["_bare_run"]),
    ("import labflow_sim.slide as s\ns._conductance(1, 2)", ["s._conductance"]),
])
def test_the_private_name_scan_sees_what_it_should(tmp_path, monkeypatch, source, expected):
    """The scan above, on one planted benchmark module of another plugin."""
    fake = tmp_path / "plugins" / "labflow_other" / "bench"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "probe.py").write_text(source + "\n")
    monkeypatch.setitem(globals(), "PLUGINS", tmp_path / "plugins")
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    (tmp_path / "labflow").mkdir()
    if expected:
        with pytest.raises(AssertionError) as info:
            test_no_benchmark_imports_another_plugins_private_names()
        assert all(e in str(info.value) for e in expected)
    else:
        test_no_benchmark_imports_another_plugins_private_names()


PROBE = """
import json, sys
from labflow.cli import build_parser
from labflow.plugins import get_registry
build_parser()  # registers every plugin and configures every benchmark's arguments
names = get_registry().names("benchmark")
loaded = sorted(m for m in sys.modules if m.split(".")[0].startswith("labflow_")
                and m.split(".")[1:2] == ["bench"])
print(json.dumps({"benchmarks": sorted(names), "loaded": loaded}))
"""


def test_registering_and_configuring_benchmarks_loads_only_their_entries():
    """A normal run (and `labflow --help`) imports each bench package's light entry only."""
    env = {k: v for k, v in os.environ.items() if k != "LABFLOW_PLUGINS"}
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=120, check=True)
    out = json.loads(proc.stdout.splitlines()[-1])
    assert set(out["benchmarks"]) == BENCHMARKS
    assert out["loaded"] == sorted(f"{p}.bench" for p in (
        "labflow_demo", "labflow_fourpoint", "labflow_maps", "labflow_planners",
        "labflow_sdcnn", "labflow_sim", "labflow_vision"))


def test_each_benchmark_entry_runs_a_module_that_defines_run():
    """Each entry's run() imports ``run`` from a module in its bench package: it is there."""
    found = {}
    for name, path in _modules():
        if not (_in_bench(name) and path.name == "__init__.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and node.name == "run":
                (target,) = [n for n in ast.walk(node) if isinstance(n, ast.ImportFrom)]
                assert target.module and target.module.startswith(f"{name}.")
                assert [a.name for a in target.names] == ["run"]
                file = PLUGINS.joinpath(*target.module.split(".")).with_suffix(".py")
                tops = {n.name for n in ast.parse(file.read_text(encoding="utf-8")).body
                        if isinstance(n, ast.FunctionDef)}
                assert "run" in tops, file
                found[target.module] = file
    assert len(found) == len(BENCHMARKS)
