"""The four-point-probe end effector: photocurrent and photoconductance.

* end effector ``fourpoint`` (:class:`labflow_fourpoint.effector.FourPointProbe`);
* stage ``hand-poses`` (a plan of hand-placed poses, for smoke recipes and bring-up), on films
  from ``sim-truth`` (simulation only: film outlines from the simulated slide);
* benchmark ``measure`` (time per contact, point-by-point against buffered sweeps);
* benchmark ``campaign`` (the paper's procedure against labflow's under the timing model, the
  campaign recipe's wall time and memory);
* benchmark ``placement`` (where contacts really land on an ideal and a realistic simulated
  bench, against the simulator's truth);
* benchmark ``sweep`` (the paper's full sweep against the opt-in adaptive sweep,
  :mod:`labflow_fourpoint.adaptive_sweep`, on the same contacts).

See docs/instruments.md.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_end_effectors() -> dict[str, Any]:
    from labflow_fourpoint.effector import FourPointProbe

    return {"fourpoint": FourPointProbe}


@hookimpl
def labflow_register_stages() -> dict[str, Any]:
    from labflow_fourpoint.handposes import HandPoses

    return {"hand-poses": HandPoses}


@hookimpl
def labflow_register_benchmarks() -> dict[str, Any]:
    from labflow_fourpoint.bench import benchmarks

    return benchmarks()
