"""The benchmarks' shared output: aligned tables and the JSON beside them."""

from __future__ import annotations

import json

import pytest

from labflow.errors import UsageError
from labflow.tables import format_table, write_json


def test_a_table_pads_each_column_to_its_widest_cell():
    text = format_table(("name", "value"), [("a", 1.23456789), ("longer", 2)])
    header, rule, first, second = text.splitlines()
    assert rule == "------  -----" and first == "a       1.235" and second == "longer  2"
    assert header.startswith("name    value")


def test_json_is_written_and_an_unwritable_path_is_one_clear_line(tmp_path):
    write_json(tmp_path / "out.json", {"fixed": {"per_hour": 131.1}})
    assert json.loads((tmp_path / "out.json").read_text()) == {"fixed": {"per_hour": 131.1}}
    with pytest.raises(UsageError, match=r"no-such-dir/out.json: cannot write the JSON \("):
        write_json(tmp_path / "no-such-dir" / "out.json", {})
