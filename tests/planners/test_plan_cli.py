"""``labflow plan`` and ``labflow bench planners`` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from labflow.cli import main
from labflow.geometry import Pose
from labflow.kinematics import MotionModel
from labflow_planners.costs import CostModel, path_length
from labflow_planners.layouts import make_graph


def write_graph(path: Path, start, nodes) -> Path:
    path.write_text(json.dumps({"start": start, "nodes": nodes}))
    return path


@pytest.fixture
def graph_file(tmp_path: Path) -> Path:
    g = make_graph(12, films=3, k=3)
    return write_graph(tmp_path / "graph.json", g.start[:2].tolist(), g.nodes.tolist())


def test_plan_writes_the_contract(
    graph_file: Path, tmp_path: Path, capsys, brute_force
) -> None:
    out = tmp_path / "plan.json"
    assert main(["plan", "--input", str(graph_file), "--out", str(out), "--metric", "mm"]) == 0
    plan = json.loads(out.read_text())
    assert set(plan) == {"order", "length_mm", "travel_s", "seconds"}
    graph = json.loads(graph_file.read_text())
    poses = np.vstack([[*graph["start"], 0.0], graph["nodes"]])  # no yaw given: yaw 0
    assert sorted(plan["order"]) == list(range(9))
    # The default planner is exact on 9 nodes: its path is the brute-force optimum in mm.
    mm = CostModel("mm").matrix(poses)
    assert plan["length_mm"] == pytest.approx(brute_force(mm)[0])
    assert plan["length_mm"] == pytest.approx(path_length(mm, plan["order"]))
    # travel_s is the motion model's time along the same order, move by move.
    stops = [Pose(*poses[0])] + [Pose(*poses[i + 1]) for i in plan["order"]]
    motion = MotionModel()
    assert plan["travel_s"] == pytest.approx(
        sum(motion.move_time(a, b) for a, b in zip(stops, stops[1:], strict=False)))
    assert 0 < plan["seconds"] < 10
    assert "tsp on mm" in capsys.readouterr().out


def test_time_metric_plans_shorter_travel(tmp_path: Path) -> None:
    g = make_graph(3, films=4, k=3)
    graph = write_graph(tmp_path / "g.json", g.start.tolist(), g.nodes.tolist())
    plans = {}
    for metric in ("mm", "time"):
        out = tmp_path / f"{metric}.json"
        assert main(["plan", "--input", str(graph), "--out", str(out), "--metric", metric]) == 0
        plans[metric] = json.loads(out.read_text())
    # Each is optimal in its own metric (12 nodes: solved exactly), so each wins its own race.
    assert plans["time"]["travel_s"] <= plans["mm"]["travel_s"] + 1e-9
    assert plans["mm"]["length_mm"] <= plans["time"]["length_mm"] + 1e-9


@pytest.mark.parametrize("name", ["nearest", "noisy-dijkstra", "christofides", "genetic",
                                  "astar", "tsp"])
def test_each_planner_by_name(name: str, graph_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    extra = ["--param", "generations=20"] if name in ("noisy-dijkstra", "genetic") else []
    assert main(["plan", "--planner", name, "--input", str(graph_file), "--out", str(out),
                 *extra]) == 0
    assert sorted(json.loads(out.read_text())["order"]) == list(range(9))


BAD_GRAPHS = {
    "empty": ('{"start": [0, 0], "nodes": []}', "'nodes' is empty"),
    "nan": ('{"start": [0, 0], "nodes": [[1, 2, 3], [NaN, 1, 2]]}', "nodes[1] holds a non-finite"),
    "inf start": ('{"start": [0, Infinity], "nodes": [[1, 2, 3]]}', "'start' holds a non-finite"),
    "duplicate": ('{"start": [0, 0], "nodes": [[1, 2, 3], [4, 5, 6], [1, 2, 3]]}',
                  "nodes[0] and nodes[2] are the same pose"),
    "missing start": ('{"nodes": [[1, 2, 3]]}', "missing 'start'"),
    "missing nodes": ('{"start": [0, 0]}', "missing 'nodes'"),
    "short node": ('{"start": [0, 0], "nodes": [[1, 2]]}', "nodes[0] must be [x, y, yaw_deg]"),
    "text node": ('{"start": [0, 0], "nodes": [[1, "a", 2]]}', "nodes[0] must be"),
    "bad start": ('{"start": [0], "nodes": [[1, 2, 3]]}', "'start' must be [x, y] or"),
    "not an object": ("[1, 2, 3]", "expected an object"),
    "malformed": ('{"start": [0, 0], "nodes": [[1, 2, 3]', "not valid JSON"),
}


@pytest.mark.parametrize("case", sorted(BAD_GRAPHS))
def test_bad_graphs_get_one_line(case: str, tmp_path: Path, capsys) -> None:
    text, expect = BAD_GRAPHS[case]
    graph = tmp_path / "graph.json"
    graph.write_text(text)
    code = main(["plan", "--input", str(graph), "--out", str(tmp_path / "p.json")])
    err = capsys.readouterr().err
    assert code == 1
    assert err.count("\n") == 1 and err.startswith("labflow: ") and "Traceback" not in err
    assert expect in err and str(graph) in err
    assert not (tmp_path / "p.json").exists()


def run_err(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return code, err


def test_missing_file(tmp_path: Path, capsys) -> None:
    code, err = run_err(["plan", "--input", str(tmp_path / "nope.json"), "--out",
                         str(tmp_path / "p.json")], capsys)
    assert code == 1 and "no such graph file" in err


def test_more_nodes_than_the_planner_handles(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    nodes = np.column_stack([rng.uniform(0, 100, (2001, 2)), np.zeros(2001)]).tolist()
    graph = write_graph(tmp_path / "big.json", [0, 0], nodes)
    code, err = run_err(["plan", "--planner", "christofides", "--input", str(graph), "--out",
                         str(tmp_path / "p.json")], capsys)
    assert code == 1 and "2001 nodes is more than planner 'christofides' handles" in err


def test_bad_planner_and_params(graph_file: Path, tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "p.json")
    code, err = run_err(["plan", "--planner", "noisy-dijkstr", "--input", str(graph_file),
                         "--out", out], capsys)
    assert code == 1 and "did you mean 'noisy-dijkstra'" in err
    code, err = run_err(["plan", "--planner", "genetic", "--param", "mutation=2",
                         "--input", str(graph_file), "--out", out], capsys)
    assert code == 1 and "mutation" in err
    code, err = run_err(["plan", "--param", "colour=red", "--input", str(graph_file),
                         "--out", out], capsys)
    assert code == 1 and "colour" in err
    code, err = run_err(["plan", "--xy-speed", "0", "--input", str(graph_file),
                         "--out", out], capsys)
    assert code == 1 and "positive" in err
    code, err = run_err(["plan", "--input", str(graph_file), "--out",
                         str(tmp_path / "no" / "dir" / "p.json")], capsys)
    assert code == 1 and "cannot write plan" in err


def test_bench_smoke(tmp_path: Path, capsys) -> None:
    report = tmp_path / "bench.json"
    code = main(["bench", "planners", "--graphs", "2", "--films", "4", "--scattered", "1",
                 "--sizes", "5", "--size-graphs", "1", "--generations", "20",
                 "--planners", "nearest,noisy-dijkstra,christofides,tsp", "--json", str(report)])
    out = capsys.readouterr().out
    assert code == 0
    for title in ("grid: 2 graphs", "scattered: 1 graphs", "scaling:", "time metric:"):
        assert title in out
    data = json.loads(report.read_text())
    assert data["grid"]["proven"] == 2
    # Gaps are measured to a proven optimum, so the best-known is never beaten.
    for name in ("nearest", "noisy-dijkstra", "christofides", "tsp"):
        lengths = np.array(data["grid"][name]["lengths"])
        assert (lengths >= np.array(data["grid"]["best"]) - 1e-9).all()
