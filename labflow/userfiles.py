"""Files a user names on the command line or in a recipe: anything wrong is one clear line."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from labflow import yamlsafe
from labflow.errors import UsageError


def output_dir(path: str | Path, what: str) -> Path:
    """Create (if needed) and return a directory to write ``what`` into."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{what} '{p}' exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create {what} '{p}': {_why_not(p, exc)}") from None
    return p


def _why_not(path: Path, exc: OSError) -> str:
    """Why ``path`` cannot be made, named by the folder in the way where there is one."""
    parent = next((a for a in path.absolute().parents if a.exists()), None)
    if parent is not None and not parent.is_dir():
        return f"'{parent}' is a file, not a folder"
    if parent is not None and not os.access(parent, os.W_OK | os.X_OK):
        return f"no permission to write in '{parent}'"
    return exc.strerror or str(exc)


def read_yaml(path: str | Path, what: str) -> tuple[Any, dict]:
    """Parse a YAML (or JSON) file with the hardened reader; data and the line of each path."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"no such {what}: '{p}'")
    try:
        return yamlsafe.load_file(p)
    except yamlsafe.YamlError as exc:
        where = f":{exc.line}" if exc.line else ""
        raise UsageError(f"{p}{where}: {exc.message}") from None
