"""The plugin makes torch's OpenMP threads wait asleep, unless the environment says otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

SHOW = ("import labflow_sdcnn, os; "
        "print(labflow_sdcnn.OMP_POLICY_DEFAULTED, os.environ['OMP_WAIT_POLICY'])")


def _policy(**env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    done = subprocess.run([sys.executable, "-c", SHOW], env={**base, **env}, check=True,
                          capture_output=True, text=True)
    return done.stdout.strip()


def test_the_plugin_sets_passive_waits_before_torch_loads():
    assert _policy() == "True PASSIVE"


def test_a_policy_the_user_set_wins():
    assert _policy(OMP_WAIT_POLICY="ACTIVE") == "False ACTIVE"
