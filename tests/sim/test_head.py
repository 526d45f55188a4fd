"""The probe head: yaw swings the contact point, and the transfer lands it where it is meant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow_sim.head import ProbeHead


def test_yaw_moves_the_contact_on_an_arc_of_r0():
    head = ProbeHead()  # R0 = 25 mm
    at_zero = head.contact(Pose(50.0, 40.0, 0.0))
    assert (at_zero.x, at_zero.y) == pytest.approx((50.0, 40.0))
    turned = head.contact(Pose(50.0, 40.0, 30.0))
    moved = math.hypot(turned.x - 50.0, turned.y - 40.0)
    assert moved == pytest.approx(2 * 25.0 * math.sin(math.radians(15.0)))  # chord of the arc


def test_the_transfer_lands_the_tips_on_the_target():
    head = ProbeHead(r0_mm=31.0)
    target = Pose(62.0, 41.5, 37.0)
    tips = head.tip_positions(head.arm.command_for(target))
    assert tips.shape == (4, 2)
    assert tips.mean(0) == pytest.approx([62.0, 41.5])
    assert np.linalg.norm(tips[-1] - tips[0]) == pytest.approx(4.5)
    steps = np.diff(tips, axis=0)
    assert np.allclose(steps, steps[0])
    assert math.degrees(math.atan2(steps[0][1], steps[0][0])) == pytest.approx(37.0)
    a, b = head.segment(head.arm.command_for(target))
    assert np.allclose([a, b], [tips[0], tips[-1]])


def test_a_head_must_make_sense():
    with pytest.raises(ValueError, match="probe head"):
        ProbeHead(tips=1)
