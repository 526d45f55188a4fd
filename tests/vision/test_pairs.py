"""Pairs files: the shapes a teach session produces, and their mistakes, with line numbers."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.errors import UsageError
from labflow_vision.pairs import read_pairs

JOG = """\
points:
  - {label: touch-1, x: 5.0, y: 5.0, z: 1.0, yaw: 0.0}
  - {label: m1, x: 21.35, y: 14.02, z: 1.0, yaw: 0.0}
  - {label: m2, x: 60.02, y: 13.87, z: 1.0, yaw: 0.0}
marks:
  m2: [705.1, 121.7]
  m1: [212.4, 118.0]
"""


def test_a_jog_recording_with_mark_pixels_pairs_by_label(tmp_path):
    path = tmp_path / "points.yaml"
    path.write_text(JOG)
    pairs = read_pairs(path)
    assert np.allclose(pairs.image_px, [[212.4, 118.0], [705.1, 121.7]])
    assert np.allclose(pairs.robot_mm, [[21.35, 14.02], [60.02, 13.87]])  # touch-offs skipped


@pytest.mark.parametrize("text, needle", [
    (JOG.replace("  m1: [212.4, 118.0]\n", ""), ":3: point 'm1' has no pixel under 'marks'"),
    (JOG + "  m9: [1, 2]\n", "mark(s) m9 were never jogged to"),
    (JOG.replace("[705.1, 121.7]", "[705.1]"), ":6: expected [x, y] numbers"),
    ("pairs: {px: [1, 2]}\n", "'pairs' must be a list"),
    ("just: text\n", "expected 'pairs'"),
    ("pairs: [\n", "points.yaml"),
])
def test_mistakes_name_the_file_and_line(tmp_path, text, needle):
    path = tmp_path / "points.yaml"
    path.write_text(text)
    with pytest.raises(UsageError, match=None) as err:
        read_pairs(path)
    assert needle in str(err.value) and "\n" not in str(err.value)
