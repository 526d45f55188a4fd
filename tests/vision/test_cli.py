"""``labflow segment`` and ``labflow calibrate`` through the real CLI: contracts and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from labflow.cli import main
from labflow.plugins import get_registry
from labflow_sim.fixtures import point_pairs
from labflow_vision.calibration import Calibration
from labflow_vision.scoring import score

RECIPE = """
name: vision-cli
layout:
  grid: {rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}
  metadata: {composition: {linspace: [0, 1]}}
pipeline:
  - {stage: capture}
"""


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory, frame) -> Path:
    path = tmp_path_factory.mktemp("frames") / "slide.png"
    cv2.imwrite(str(path), frame)
    return path


def _one_line_error(capsys, *needles: str) -> None:
    err = capsys.readouterr().err.strip()
    assert err.startswith("labflow: ") and "\n" not in err, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err


def test_the_plugin_registers_every_kind():
    r = get_registry()
    assert "classical" in r.names("segmenter")
    assert {"capture", "rectify", "segment"} <= set(r.names("stage"))
    assert "opencv-camera" in r.names("device")
    assert {"calibrate", "segment"} <= set(r.names("command"))
    assert "vision" in r.names("benchmark")


def test_segment_writes_16_bit_labels_and_crops(tmp_path, frame_file, truth, capsys):
    labels_path, crops = tmp_path / "labels.png", tmp_path / "crops"
    assert main(["segment", str(frame_file), "--out", str(labels_path), "--crops", str(crops)]) == 0
    assert "35 films" in capsys.readouterr().out
    labels = cv2.imread(str(labels_path), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint16 and labels.shape == truth.shape
    n = int(labels.max())
    assert sorted(np.unique(labels)) == list(range(n + 1))  # 0 = background, then 1..n
    s = score(truth, labels)
    assert s.found == n == truth.max() and np.median(s.iou) > 0.98
    doc = json.loads((crops / "films.json").read_text())
    assert len(doc["films"]) == n
    for entry in doc["films"]:
        mask = cv2.imread(str(crops / entry["crop"]), cv2.IMREAD_UNCHANGED)
        assert mask.shape == (200, 200) and set(np.unique(mask)) <= {0, 255}
        assert entry["crop_frame"]["mm_per_px"] == 0.117
        # The crop shows the film whose label it names, centred.
        frame = entry["crop_frame"]
        centre = np.array(frame["origin_mm"]) + 99.5 * frame["mm_per_px"]
        assert np.allclose(centre, entry["centroid_mm"], atol=1e-3)
        assert mask[90:110, 90:110].all()


def test_segment_names_films_by_the_recipe_layout(tmp_path, frame_file, slide, truth):
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(RECIPE)
    out, crops = tmp_path / "labels.png", tmp_path / "crops"
    assert main(["segment", str(frame_file), "--out", str(out), "--crops", str(crops),
                 "--recipe", str(recipe)]) == 0
    doc = json.loads((crops / "films.json").read_text())
    assert [e["id"] for e in doc["films"]] == [f.id for f in slide.films]
    assert doc["layout"]["missing"] == [] and doc["layout"]["unassigned"] == []
    labels = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    for entry, film in zip(doc["films"], slide.films, strict=True):
        assert entry["metadata"]["composition"] == pytest.approx(film.composition)
        assert (crops / f"{film.id}.png").exists()
        # Label k in the image is the film listed with label k.
        i = slide.films.index(film)
        overlap = np.bincount(labels[truth == i + 1]).argmax()
        assert overlap == entry["label"]


def test_calibrate_from_boards_and_pairs(tmp_path, boards, camera, capsys):
    board_dir = tmp_path / "boards"
    board_dir.mkdir()
    for i, view in enumerate(boards):
        cv2.imwrite(str(board_dir / f"board_{i}.png"), view.image)
    pairs = point_pairs(camera.model, 15, 0.05, seed=7)
    pairs_file = tmp_path / "pairs.yaml"
    pairs_file.write_text("pairs:\n" + "".join(
        f"  - {{px: [{u:.3f}, {v:.3f}], mm: [{x:.4f}, {y:.4f}]}}\n"
        for (u, v), (x, y) in zip(pairs.image_px, pairs.robot_mm, strict=True)))
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--boards", str(board_dir), "--pairs", str(pairs_file),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "held-out RMS, mm (leave-one-out)" in printed and f"wrote {out}" in printed
    cal = Calibration.load(out)
    assert cal.intrinsics.views == len(boards)
    px = np.array([[100.0, 100.0], [700.0, 450.0], [1300.0, 800.0]])
    assert np.abs(cal.to_mm(px) - camera.model.pixel_to_robot(px)).max() < 0.15
    # A second teach session reuses the lens: only the pairs are new.
    again = tmp_path / "again.yaml"
    assert main(["calibrate", "--intrinsics", str(out), "--pairs", str(pairs_file),
                 "--out", str(again)]) == 0
    assert np.allclose(Calibration.load(again).intrinsics.K, cal.intrinsics.K)


# --- bad input: one line, exit 1, or an empty result with a warning -------------------------


@pytest.mark.parametrize("make, needle", [
    (lambda d: d / "nothing.png", "no such image"),
    (lambda d: (d / "notes.png").write_text("not pixels") and d / "notes.png",
     "is not an image OpenCV can read"),
    (lambda d: d, "is a directory, not an image"),
])
def test_segment_refuses_what_is_not_an_image(tmp_path, capsys, make, needle):
    src = make(tmp_path)
    assert main(["segment", str(src), "--out", str(tmp_path / "l.png")]) == 1
    _one_line_error(capsys, needle)


@pytest.mark.parametrize("level, word", [(0, "black"), (255, "white"), (None, "no films")])
def test_blank_frames_give_empty_labels_and_a_warning(tmp_path, capsys, level, word):
    img = (np.full((900, 1400, 3), level, np.uint8) if level is not None else
           np.random.default_rng(0).normal(190, 2, (900, 1400, 3)).clip(0, 255).astype(np.uint8))
    src, out = tmp_path / "blank.png", tmp_path / "labels.png"
    cv2.imwrite(str(src), img)
    assert main(["segment", str(src), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "0 films" in captured.out and word in captured.err and "warning" in captured.err
    assert not cv2.imread(str(out), cv2.IMREAD_UNCHANGED).any()


def test_segment_refuses_bad_options(tmp_path, frame_file, capsys):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((480, 640, 3), np.uint8))
    cases = [
        (["segment", str(small), "--out", str(tmp_path / "l.png")], "calibration is for 1400x900"),
        (["segment", str(frame_file), "--out", str(tmp_path / "l.jpg")], "must end in .png"),
        (["segment", str(frame_file), "--out", str(tmp_path / "no" / "l.png")], "no directory"),
        (["segment", str(frame_file), "--out", str(tmp_path / "l.png"), "--mm-per-px", "-1"],
         "must be positive"),
        (["segment", str(frame_file), "--out", str(tmp_path / "l.png"), "--segmenter", "fastsam"],
         "unknown segmenter 'fastsam'"),
        (["segment", str(frame_file), "--out", str(tmp_path / "l.png"), "--calibration",
          str(tmp_path / "none.json")], "no such calibration file"),
    ]
    for argv, needle in cases:
        assert main(argv) == 1, argv
        _one_line_error(capsys, needle)


def test_calibrate_refuses_degenerate_input(tmp_path, camera, capsys):
    out = str(tmp_path / "cal.json")
    pairs = point_pairs(camera.model, 15, 0.05, seed=1)
    few = tmp_path / "few.json"
    few.write_text(json.dumps({"image_size": [1400, 900],
                               "image_px": pairs.image_px[:4].tolist(),
                               "robot_mm": pairs.robot_mm[:4].tolist()}))
    line = tmp_path / "line.yaml"
    line.write_text("image_size: [1400, 900]\npairs:\n" + "".join(
        f"  - {{px: [{100 + 80 * i}, {100 + 40 * i}], mm: [{20 + 5 * i}, {15 + 2.5 * i}]}}\n"
        for i in range(8)))
    broken = tmp_path / "broken.yaml"
    broken.write_text("pairs:\n  - {px: [1, 2], mm: [3, 4]}\n  - {px: [1, 2, 3], mm: [3, 4]}\n")
    blank_dir = tmp_path / "boards"
    blank_dir.mkdir()
    cv2.imwrite(str(blank_dir / "wall.png"), np.full((900, 1400, 3), 128, np.uint8))
    good = tmp_path / "good.json"
    good.write_text(json.dumps(pairs.as_dict()))
    cases = [
        (["--pairs", str(few)], "4 point pairs are too few"),
        (["--pairs", str(line)], "lie (nearly) on one line"),
        (["--pairs", str(broken)], "broken.yaml:3: expected [x, y] numbers"),
        (["--pairs", str(tmp_path / "gone.yaml")], "no such pairs file"),
        (["--pairs", str(good)], "frame size is unknown"),
        (["--pairs", str(good), "--boards", str(blank_dir)], "wall.png: no 9x6 checkerboard"),
    ]
    for argv, needle in cases:
        assert main(["calibrate", *argv, "--out", out]) == 1, argv
        _one_line_error(capsys, needle)


def test_segment_reads_a_rectified_image_at_its_scale(tmp_path, frame, sim_calibration, slide,
                                                      capsys):
    from labflow_vision.rectify import Rectifier

    rect = Rectifier(sim_calibration, mm_per_px=0.08)
    src, out, crops = tmp_path / "rectified.png", tmp_path / "labels.png", tmp_path / "crops"
    cv2.imwrite(str(src), rect.rectify(frame))
    assert main(["segment", str(src), "--out", str(out), "--mm-per-px", "0.08",
                 "--crops", str(crops)]) == 0
    assert f"{len(slide.films)} films" in capsys.readouterr().out
    doc = json.loads((crops / "films.json").read_text())
    # Without a calibration the image's own pixels are the frame: mm from its corner.
    origin = np.array(rect.frame.origin)
    for entry in doc["films"]:
        centre = np.array(entry["centroid_mm"]) + origin
        nearest = min(np.hypot(*(centre - f.outline.vertices.mean(0))) for f in slide.films)
        assert nearest < 0.2
