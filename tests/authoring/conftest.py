"""A throw-away virtual environment that sees the test environment's packages.

Generated plugins are pip-installed here, never into the test environment. The venv has no
pip of its own (``--without-pip``); a ``.pth`` file adds the running interpreter's
site-packages, so labflow, torch and the rest are there without being installed again, and
pip runs from the test environment with ``--python``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import sysconfig
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "plugins.md"
WALKTHROUGH = "photoprobe"


@dataclass
class Venv:
    root: Path
    python: Path

    def env(self) -> dict[str, str]:
        """The environment without the test session's plugin path and allow-list."""
        return {k: v for k, v in os.environ.items()
                if k not in ("PYTHONPATH", "LABFLOW_PLUGINS", "VIRTUAL_ENV")}

    def run(self, *args: str | Path, cwd: Path | None = None,
            timeout: float = 300) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(a) for a in args], cwd=cwd, env=self.env(), text=True,
                              capture_output=True, timeout=timeout)

    def pip_install(self, *dirs: Path, editable: tuple[Path, ...] = ()) -> None:
        """Install ``dirs``, and ``editable`` with ``-e`` as the guide does (an editable
        install is the one a project folder can shadow; it costs about 2 s a project)."""
        done = self.run(sys.executable, "-m", "pip", "--python", self.python, "install",
                        "--quiet", "--no-deps", "--no-build-isolation", "--no-compile",
                        "--disable-pip-version-check", *dirs,
                        *(arg for d in editable for arg in ("-e", d)))
        assert done.returncode == 0, done.stderr[-3000:]


@pytest.fixture(scope="session")
def authoring_venv(tmp_path_factory: pytest.TempPathFactory) -> Venv:
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    purelib = subprocess.check_output(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True
    ).strip()
    parent = sysconfig.get_paths()["purelib"]
    # addsitedir, not a bare path: the parent's own .pth files (labflow is editable) run too.
    Path(purelib, "_labflow_parent.pth").write_text(f"import site; site.addsitedir({parent!r})\n")
    return Venv(root, python)


def walkthrough_blocks(text: str) -> list[tuple[str, str]]:
    """(info, body) of each fenced block in the guide's walkthrough section."""
    part = text.split("## Walkthrough", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^```(\w+)\n(.*?)^```", part, flags=re.M | re.S)


def build_walkthrough(dest: Path) -> Path:
    """Run the guide's scaffold command, then write every ``# file:`` block over its output."""
    from labflow import cli

    blocks = walkthrough_blocks(GUIDE.read_text())
    commands = [line[2:].split() for info, body in blocks if info == "console"
                for line in body.splitlines() if line.startswith("$ labflow new-plugin")]
    assert commands, "the walkthrough has no `labflow new-plugin` command"
    for argv in commands:
        assert cli.main([*argv[1:], "--dir", str(dest)]) == 0
    root = dest / WALKTHROUGH
    files = 0
    for _, body in blocks:
        first = body.splitlines()[0]
        if first.startswith("# file: "):
            path = root / first.removeprefix("# file: ").strip()
            assert path.resolve().is_relative_to(root.resolve()), path
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body)
            files += 1
    assert files >= 4, "the walkthrough writes too few files"
    return root


def generated_package(kind: str) -> str:
    """The package the authoring tests generate for ``kind``: ``gen_serial_device``."""
    return "gen_" + kind.replace("-", "_")


@dataclass
class Built:
    """Generated plugins, installed in the venv: what `labflow plugins` lists, test results."""

    dest: Path
    listed: set[tuple[str, str, str]]
    cases: dict[tuple[str, str], list[str]] = field(default_factory=dict)
    output: str = ""

    def results(self, package: str) -> dict[str, list[str]]:
        """Test name -> failure tags (empty: passed) for one generated package's tests."""
        return {name: bad for (cls, name), bad in self.cases.items() if package in cls}


@pytest.fixture(scope="session")
def authoring_plugins(tmp_path_factory: pytest.TempPathFactory, authoring_venv: Venv) -> Built:
    """Every kind generated as ``gen_<kind>``, plus the guide's walkthrough plugin, installed
    with one pip call (the walkthrough and the serial device editable, as the guide says);
    then one `labflow plugins` and one pytest run over all their tests, both from the folder
    that holds the projects, where a project folder named like its package would shadow an
    editable install without the scaffold's src/ layout."""
    from labflow import cli, scaffold

    dest = tmp_path_factory.mktemp("plugins")
    roots = []
    for kind in sorted(scaffold.KINDS):
        package = generated_package(kind)
        assert cli.main(["new-plugin", package, "--kind", kind, "--dir", str(dest)]) == 0
        roots.append(dest / package)
    editable = (build_walkthrough(dest), dest / generated_package("serial-device"))
    authoring_venv.pip_install(*(r for r in roots if r not in editable), editable=editable)
    roots.append(editable[0])
    listed = authoring_venv.run(authoring_venv.python, "-m", "labflow", "plugins", "--json",
                                cwd=dest)
    assert listed.returncode == 0, listed.stderr
    assert "registers nothing" not in listed.stderr, listed.stderr
    report = dest / "junit.xml"
    tests = authoring_venv.run(
        authoring_venv.python, "-m", "pytest", "-q", "-p", "no:cacheprovider",
        "--import-mode=importlib", f"--junitxml={report}", *(r / "tests" for r in roots),
        cwd=dest,
    )
    cases = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        bad = [c.tag for c in case if c.tag in ("failure", "error", "skipped")]
        cases[(case.get("classname", ""), case.get("name", ""))] = bad
    rows = {(r["plugin"], r["kind"], r["name"]) for r in json.loads(listed.stdout)}
    return Built(dest, rows, cases, tests.stdout[-6000:])
