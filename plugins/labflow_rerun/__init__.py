"""The Rerun sink: a live view of a run, and a recording (run.rrd) kept with it."""

from __future__ import annotations

from labflow import hookimpl


@hookimpl
def labflow_register_sinks() -> dict:
    from labflow_rerun.sink import RerunSink

    return {"rerun": RerunSink}


@hookimpl
def labflow_register_commands() -> dict:
    from labflow_rerun.view import ViewCommand

    return {"view": ViewCommand()}
