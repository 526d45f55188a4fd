"""`labflow poses` against the contract, and the bad-input cases: one line, never a traceback."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from sdcnn_helpers import MM_PER_PX, disc

from labflow.cli import main
from labflow.geometry import ContactRules, MaskRegion, Pose, check_contacts

RULES_PX = ContactRules().in_units(1 / MM_PER_PX)


def write(path, image) -> str:
    cv2.imwrite(str(path), image)
    return str(path)


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["poses", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_poses_writes_valid_poses_per_mask_in_its_pixels(tmp_path, capsys):
    a = write(tmp_path / "a.png", disc(55).astype(np.uint8) * 255)
    b = write(tmp_path / "b.png", disc(45, centre=(80.0, 120.0)).astype(np.uint8))
    out = tmp_path / "poses.json"
    code, stdout, err = run(capsys, a, b, "--k", "3", "--out", str(out))
    assert code == 0, err
    poses = json.loads(out.read_text())
    assert set(poses) == {"a.png", "b.png"}
    for name, mask in (("a.png", disc(55)), ("b.png", disc(45, centre=(80.0, 120.0)))):
        assert len(poses[name]) == 3
        assert set(poses[name][0]) == {"x", "y", "theta_deg"}
        got = [Pose(p["x"], p["y"], p["theta_deg"]) for p in poses[name]]
        assert all(check_contacts(got, MaskRegion(mask), RULES_PX))
    assert "wrote" in stdout


def test_other_scales_come_back_in_the_input_pixels(tmp_path, capsys):
    # The same 12 mm film drawn at twice the resolution: poses must be valid in that frame.
    fine = disc(6.0 / (MM_PER_PX / 2), size=400)
    path = write(tmp_path / "fine.png", fine.astype(np.uint8) * 255)
    out = tmp_path / "p.json"
    code, _, err = run(capsys, path, "--mm-per-px", str(MM_PER_PX / 2), "--out", str(out))
    assert code == 0, err
    got = [Pose(p["x"], p["y"], p["theta_deg"]) for p in json.loads(out.read_text())["fine.png"]]
    rules = ContactRules().in_units(2 / MM_PER_PX)
    assert len(got) == 3 and all(check_contacts(got, MaskRegion(fine), rules))
    assert max(p.x for p in got) > 200  # in the 400 px frame, not the model's 200 px one


@pytest.mark.parametrize("predictor", ["random-search", "refine"])
def test_every_predictor_runs_from_the_command_line(tmp_path, capsys, predictor):
    path = write(tmp_path / "m.png", disc(50).astype(np.uint8) * 255)
    out = tmp_path / "p.json"
    code, _, err = run(capsys, path, "--predictor", predictor, "--k", "2", "--out", str(out))
    assert code == 0, err
    assert len(json.loads(out.read_text())["m.png"]) == 2


def test_an_empty_mask_gives_no_poses_and_a_warning(tmp_path, capsys):
    path = write(tmp_path / "empty.png", np.zeros((200, 200), np.uint8))
    out = tmp_path / "p.json"
    code, _, err = run(capsys, path, "--out", str(out))
    assert code == 0
    assert json.loads(out.read_text()) == {"empty.png": []}
    assert "warning: empty.png: mask holds no film" in err


def test_a_small_film_gives_fewer_poses_with_a_warning(tmp_path, capsys):
    # 5.8 mm across: room for a few parallel contacts, not for six.
    path = write(tmp_path / "small.png", disc(2.9 / MM_PER_PX).astype(np.uint8) * 255)
    out = tmp_path / "p.json"
    code, _, err = run(capsys, path, "--k", "6", "--out", str(out))
    assert code == 0
    got = json.loads(out.read_text())["small.png"]
    assert len(got) < 6 and "contacts fit on this film" in err


def test_grey_and_colour_images_are_thresholded_with_a_note(tmp_path, capsys):
    film = disc(50)
    grey = np.where(film, 200, 40).astype(np.uint8)
    grey = cv2.GaussianBlur(grey, (0, 0), 2)  # soft edges: many grey levels
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    colour[..., 2] = np.clip(colour[..., 2].astype(int) + 30, 0, 255)
    paths = [write(tmp_path / "grey.png", grey), write(tmp_path / "colour.png", colour)]
    out = tmp_path / "p.json"
    code, _, err = run(capsys, *paths, "--out", str(out))
    assert code == 0
    assert "warning: grey.png: not a two-level mask: thresholded" in err
    assert "warning: colour.png: colour image converted to grey" in err
    got = json.loads(out.read_text())
    for name in ("grey.png", "colour.png"):
        poses = [Pose(p["x"], p["y"], p["theta_deg"]) for p in got[name]]
        assert len(poses) == 3 and all(check_contacts(poses, MaskRegion(film), RULES_PX))


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such file"),
        (b"this is not a png", "not an image OpenCV can read"),
    ],
)
def test_missing_and_non_image_files_get_one_line(tmp_path, capsys, content, message):
    path = tmp_path / "bad.png"
    if content is not None:
        path.write_bytes(content)
    code, _, err = run(capsys, str(path), "--out", str(tmp_path / "p.json"))
    assert code == 1
    assert message in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_corrupt_or_wrong_weights_get_one_clear_line(tmp_path, capsys):
    mask = write(tmp_path / "m.png", disc(50).astype(np.uint8) * 255)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x80\x04not really a checkpoint")
    import torch

    other = tmp_path / "other.pt"
    torch.save({"some": "dict"}, other)
    for weights, message in ((junk, "corrupt"), (other, "not an SDCNN weights file"),
                             (tmp_path / "none.pt", "does not exist")):
        code, _, err = run(capsys, mask, "--weights", str(weights), "--out",
                           str(tmp_path / "p.json"))
        assert code == 1 and message in err, err
        assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--k", "0"], "--k must be at least 1"),
        (["--k", "7"], "out of range for predictor 'sdcnn'"),
        (["--mm-per-px", "-1"], "must be positive"),
        (["--predictor", "sdcn"], "did you mean 'sdcnn'"),
        (["--predictor", "random-search", "--weights", "w.pt"], "takes no weights"),
    ],
)
def test_bad_options_get_one_line(tmp_path, capsys, argv, message):
    mask = write(tmp_path / "m.png", disc(50).astype(np.uint8) * 255)
    code, _, err = run(capsys, mask, *argv, "--out", str(tmp_path / "p.json"))
    assert code == 1 and message in err, err


def test_the_benchmark_prints_a_table(capsys):
    code = main(["bench", "poses", "--films", "4", "--reference", "20", "--threads", "1",
                 "--predictors", "sdcnn,random-search"])
    out, _ = capsys.readouterr()
    assert code == 0
    assert "valid raw" in out and "random-search N=20 (ref)" in out
    assert len([line for line in out.splitlines() if line.startswith("sdcnn")]) == 1
