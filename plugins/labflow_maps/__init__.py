"""Per-film maps of a measured value, non-uniformity flags, slide trends and run reports.

* analyser ``film-maps`` (:class:`labflow_maps.analyser.FilmMaps`);
* command ``labflow report DIR`` (PNG figures and a one-page HTML summary of a run);
* benchmark ``labflow bench maps`` (the flag's detection and false-alarm rates).

See docs/analysis.md.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_analysers() -> dict[str, Any]:
    from labflow_maps.analyser import FilmMaps

    return {"film-maps": FilmMaps}


@hookimpl
def labflow_register_commands() -> dict[str, Any]:
    from labflow_maps.report import ReportCommand

    return {"report": ReportCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict[str, Any]:
    from labflow_maps.bench import benchmarks

    return benchmarks()
