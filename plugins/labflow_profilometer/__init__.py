"""Profilometry: the stylus gauge over serial, and the thickness-profile end effector.

* device ``profilometer-gauge`` (:class:`labflow_profilometer.gauge.Gauge`): height query and
  stroke scan;
* end effector ``profilometer`` (:class:`labflow_profilometer.effector.Profilometer`): the
  thickness along a contact, against a glass baseline from the stroke's ends.

See docs/instruments.md.
"""

from __future__ import annotations

from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_devices() -> dict[str, Any]:
    from labflow_profilometer.gauge import Gauge

    return {"profilometer-gauge": Gauge}


@hookimpl
def labflow_register_end_effectors() -> dict[str, Any]:
    from labflow_profilometer.effector import Profilometer

    return {"profilometer": Profilometer}
