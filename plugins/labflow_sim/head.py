"""The simulated probe head: a four-point probe on an arm that pivots about the yaw axis.

The arm's transfer (commanded XY/yaw -> contact point) is the core's ``PivotArm``; this adds
where the probe's tips land, which is what the simulated source meter needs to know.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labflow.geometry import Pose
from labflow.kinematics import PivotArm


@dataclass(frozen=True)
class ProbeHead:
    """Arm length ``r0_mm`` from pivot to contact; ``tips`` in a line ``probe_mm`` long."""

    r0_mm: float = 25.0
    probe_mm: float = 4.5
    tips: int = 4
    arm: PivotArm = field(init=False)

    def __post_init__(self) -> None:
        if self.r0_mm < 0 or self.probe_mm <= 0 or self.tips < 2:
            raise ValueError("a probe head needs r0 >= 0, a positive length and 2+ tips")
        object.__setattr__(self, "arm", PivotArm(self.r0_mm))

    def contact(self, command: Pose) -> Pose:
        """Where the contact segment's midpoint lands for an XY/yaw command."""
        return self.arm.contact_for(command)

    def segment(self, command: Pose) -> tuple[np.ndarray, np.ndarray]:
        """The outer tips' positions (the contact line's ends) for an XY/yaw command."""
        return self.contact(command).endpoints(self.probe_mm)

    def tip_positions(self, command: Pose) -> np.ndarray:
        """(tips, 2) positions of every tip, equally spaced along the contact line."""
        return self.tips_for(self.contact(command))

    def tips_for(self, contact: Pose) -> np.ndarray:
        """(tips, 2) positions of every tip for a contact pose (the line's midpoint, angle)."""
        a, b = contact.endpoints(self.probe_mm)
        t = np.linspace(0.0, 1.0, self.tips)[:, None]
        return a + t * (b - a)
