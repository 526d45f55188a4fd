"""The contact-policy plugin kind: listed, in the recipe's schema, checked by name."""

from __future__ import annotations

import subprocess
import sys

import pytest

from labflow.plugins import UnknownPluginError, get_registry
from labflow.schema import json_schema

BUILTIN = ["any", "coverage", "disagreement", "trend"]


def test_the_builtin_policies_are_registered_and_listed():
    assert get_registry().names("contact_policy") == BUILTIN
    with pytest.raises(UnknownPluginError, match="unknown contact policy 'trnd'.*'trend'"):
        get_registry().get("contact_policy", "trnd")
    out = subprocess.run([sys.executable, "-m", "labflow", "plugins"], capture_output=True,
                         text=True, timeout=60).stdout
    listed = {tuple(line.split()) for line in out.splitlines()}
    assert {("labflow_adaptive", "contact_policy", name) for name in BUILTIN} <= listed


def test_the_schema_lists_the_policies_where_the_measure_stage_names_one():
    defs = json_schema(get_registry())["$defs"]
    policy = defs["stage.measure.AdaptiveParams"]["properties"]["policy"]
    assert policy["enum"] == BUILTIN
    assert "adaptive" in defs["stage.measure"]["properties"]
