"""The side-by-side planner comparison (its cache of optima, a tiny run) and the budget bins."""

from __future__ import annotations

import json

import pytest

from labflow_planners.bench import versus
from labflow_planners.costs import CostModel
from labflow_planners.exact import solve_open_path
from labflow_planners.layouts import make_graph


def test_cached_optima_are_used_only_for_the_same_poses(tmp_path) -> None:
    graphs = {"a": make_graph(0, films=2), "b": make_graph(1, films=2)}
    cache = tmp_path / "optima.json"
    fresh = versus.optima(graphs, cache, milp_s=30)
    for key, graph in graphs.items():
        assert fresh[key] == pytest.approx(
            solve_open_path(CostModel("mm").matrix(graph.poses)).length)
    stored = json.loads(cache.read_text())
    stored["a"]["length"] = 123.0  # a cached entry is trusted as it is...
    stored["b"]["length"], stored["b"]["poses"] = 456.0, "other poses"  # ...a stale one not
    cache.write_text(json.dumps(stored))
    again = versus.optima(graphs, cache, milp_s=30)
    assert again["a"] == 123.0
    assert again["b"] == pytest.approx(fresh["b"])


def test_the_same_tree_against_itself(tmp_path, capsys) -> None:
    args = ["--base", str(versus.HEAD), "--graphs", "2", "--scattered", "1", "--films", "3",
            "--repeats", "2", "--optima", str(tmp_path / "optima.json")]
    assert versus.main(args) == 0
    out = capsys.readouterr().out
    assert "optimum proven on 3/3" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.startswith(("base  ", "head  "))}  # the table's rows, not the ratio
    assert rows.keys() == {"base", "head"}
    for row in rows.values():
        assert row[-1] == "6/6"  # 10 nodes: fast-tsp is exact, both trees find every optimum
    assert "head / base, ms per path" in out


def test_budget_bins_every_call_by_its_cpu_time(capsys) -> None:
    from labflow_planners.bench import budget

    assert budget.main(["--budgets-ms", "1,2", "--repeats", "1"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()
            if line[:1].isdigit()]
    assert rows and sum(int(r[1]) for r in rows) == 2 * 135  # each slide once per budget
