"""``labflow sim ...`` through the real command line, with only this plugin loaded."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

import labflow_sim
from labflow import cli
from labflow.plugins import Registry, make_manager, reset_registry


@pytest.fixture(autouse=True)
def only_sim():
    reset_registry(Registry(make_manager(extra=[labflow_sim], load_entry_points=False)))
    yield
    reset_registry()


def test_render_writes_a_frame_and_its_truth(tmp_path, capsys):
    out, truth = tmp_path / "frame.png", tmp_path / "truth"
    small = tmp_path / "small.yaml"
    small.write_text("slide:\n  rows: 2\n  cols: 3\nlook: dim\n")
    args = ["sim", "render", "--seed", "4", "--config", str(small), "--out", str(out),
            "--truth", str(truth)]
    assert cli.main(args) == 0
    assert "wrote" in capsys.readouterr().out
    frame = cv2.imread(str(out))
    assert frame.shape == (900, 1400, 3)
    labels = cv2.imread(str(truth / "labels.png"), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint16 and labels.max() == 6
    doc = json.loads((truth / "slide.json").read_text())
    assert doc["config"]["seed"] == 4 and len(doc["films"]) == 6
    assert json.loads((truth / "camera.json").read_text())["size"] == [1400, 900]
    # Same command, same frame.
    again = tmp_path / "again.png"
    assert cli.main(args[:-4] + ["--out", str(again)]) == 0
    assert np.array_equal(cv2.imread(str(again)), frame)


def test_fixtures_writes_boards_and_point_pairs(tmp_path):
    assert cli.main(["sim", "fixtures", "--out", str(tmp_path), "--views", "2",
                     "--points", "6"]) == 0
    assert len(list(tmp_path.glob("checkerboard_*.png"))) == 2
    pairs = json.loads((tmp_path / "points.json").read_text())
    assert len(pairs["image_px"]) == 6 and pairs["noise_mm"] == 0.05


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sim", "render", "--out", "frame.gif"], "use one of"),
        (["sim", "render", "--out", "no/such/dir/frame.png"], "no directory"),
        (["sim", "render", "--out", "f.png", "--look", "sunset"], "unknown look 'sunset'"),
        (["sim", "render", "--out", "f.png", "--config", "missing.yaml"], "cannot read"),
        (["sim", "fixtures", "--out", "d", "--views", "0"], "--views must be"),
        (["sim", "fixtures", "--out", "d", "--points", "2"], "--points must be"),
    ],
)
def test_bad_input_is_one_line(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bad_config_names_file_line_and_field(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("slide:\n  seed: 1\n  pitch_mm: 2\n")
    assert cli.main(["sim", "render", "--out", str(tmp_path / "f.png"), "--config",
                     str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.yaml:3" in err and "slide.pitch_mm" in err
    gaps = tmp_path / "gaps.yaml"
    gaps.write_text("slide:\n  missing: [[7, 1]]\n")
    assert cli.main(["sim", "render", "--out", str(tmp_path / "f.png"), "--config",
                     str(gaps)]) == 1
    assert "not on the grid" in capsys.readouterr().err


def test_sim_needs_an_action(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["sim"])
    assert exc.value.code == 2
    assert "ACTION" in capsys.readouterr().err


def test_actions_can_be_added(tmp_path):
    """Later parts of the simulator add sub-actions (e.g. ``serve``) by extending ACTIONS."""
    from labflow_sim.cli import ACTIONS, SimCommand

    class Hello:
        help = "say hello"

        def configure(self, parser):
            parser.add_argument("--name", default="lab")

        def run(self, args):
            (tmp_path / "hello").write_text(args.name)
            return 0

    command = SimCommand({**ACTIONS, "hello": Hello()})
    parser = argparse.ArgumentParser()
    command.configure(parser)
    assert command.run(parser.parse_args(["hello", "--name", "x"])) == 0
    assert (tmp_path / "hello").read_text() == "x"
    assert "hello" in command.help
