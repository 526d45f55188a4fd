"""Helpers for the Rerun tests: read a recording back, build a sink on a small schema."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from labflow.protocols import ArraySpec, FieldSpec, MeasurementSchema, RunInfo


def _read(path: Path) -> dict[str, dict[str, list[Any]]]:
    """entity path -> component (or timeline) name -> one value per row, over all chunks.

    ``path`` is one .rrd file, or a run directory: then every part, in the order written.
    """
    from rerun.chunk import RrdReader

    from labflow_rerun.view import recordings

    out: dict[str, dict[str, list[Any]]] = {}
    for part in recordings(path) if path.is_dir() else [path]:
        for chunk in RrdReader(part).stream():
            batch = chunk.to_record_batch()
            columns = out.setdefault(chunk.entity_path, {})
            for name in batch.schema.names:
                if name != "rerun.controls.RowId":
                    columns.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def _clears(path: Path) -> dict[str, list[tuple[int | None, bool]]]:
    """entity path -> (measurement index, recursive?) of each Clear logged there, in order."""
    from rerun.chunk import RrdReader

    from labflow_rerun.view import recordings

    out: dict[str, list[tuple[int | None, bool]]] = {}
    for part in recordings(path) if path.is_dir() else [path]:
        for chunk in RrdReader(part).stream():
            batch = chunk.to_record_batch()
            if "Clear:is_recursive" not in batch.schema.names:
                continue
            flags = batch.column("Clear:is_recursive").to_pylist()
            names = batch.schema.names
            index = batch.column("measurement").to_pylist() if "measurement" in names else None
            for row, flag in enumerate(flags):
                if flag is not None:
                    at = index[row] if index else None
                    out.setdefault(chunk.entity_path, []).append((at, bool(flag[0])))
    return out


@pytest.fixture
def read_clears() -> Callable[[Path], dict[str, list[tuple[int | None, bool]]]]:
    return _clears


@pytest.fixture
def read_rrd() -> Callable[[Path], dict[str, dict[str, list[Any]]]]:
    return _read


@pytest.fixture
def probe_run(tmp_path: Path) -> RunInfo:
    """A run with the four-point probe's shape of data: a G_ph field and three arrays."""
    schema = MeasurementSchema(
        fields={"g_ph_S": FieldSpec("float")},
        arrays={"voltage": ArraySpec("V"), "i_dark": ArraySpec("A"), "i_light": ArraySpec("A")},
    )
    return RunInfo(tmp_path, "t", 0, schema)
