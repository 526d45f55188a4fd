"""Self-supervised training: a tiny run lowers the loss, and a seed fixes the weights."""

from __future__ import annotations

import pytest
import torch

from labflow_sdcnn.params import TrainConfig
from labflow_sdcnn.train import train

TINY = TrainConfig(images=60, val_split=0.25, epochs=8, batch=15, lr=1e-2, patience=10,
                   threads=1, widths=(4, 8, 8), hidden=16, val_films=5)


def test_a_tiny_training_run_lowers_the_loss():
    result = train(TINY)
    before = result.history[0]["val_loss"]  # the untrained network
    assert result.best_val_loss < before - 5.0
    train_losses = [row["loss"] for row in result.history[1:]]
    assert train_losses[-1] < train_losses[0]
    assert 0.0 <= result.history[-1]["val_valid_rate"] <= 1.0


def test_training_is_seeded_and_deterministic():
    small = TrainConfig(**{**TINY.__dict__, "epochs": 1, "images": 30})
    a, b = train(small).net.state_dict(), train(small).net.state_dict()
    assert all(torch.equal(a[n], b[n]) for n in a)
    c = train(TrainConfig(**{**small.__dict__, "seed": 1})).net.state_dict()
    assert not all(torch.equal(a[n], c[n]) for n in a)


def test_the_train_command_checks_its_options(tmp_path, capsys):
    from labflow.cli import main

    for argv, message in (
        (["train"], "name a model to train: sdcnn"),
        (["train", "sdcnn", "--widths", "8,x,8"], "--widths must be three integers"),
        (["train", "sdcnn", "--images", "5"], "need --images >= 10"),
    ):
        assert main(argv) == 1
        assert message in capsys.readouterr().err


def test_the_train_command_writes_loadable_weights_with_its_command(tmp_path, capsys):
    from labflow.cli import main
    from labflow_sdcnn.network import load_weights

    out = tmp_path / "w.pt"
    code = main(["train", "sdcnn", "--images", "24", "--epochs", "1", "--batch", "8",
                 "--threads", "1", "--widths", "4,4,8", "--out", str(out)])
    assert code == 0 and "wrote" in capsys.readouterr().out
    net, meta = load_weights(out)
    assert meta["command"].startswith("labflow ") and "--images 24" in meta["command"]
    # where and from what it was made: bit for bit holds only on the same CPU kind and code
    assert meta["machine"]["cpu_capability"] and meta["machine"]["torch"] == torch.__version__
    assert meta["commit"] is None or len(meta["commit"].split("+")[0]) == 40
    assert meta["config"]["widths"] == [4, 4, 8] or tuple(meta["config"]["widths"]) == (4, 4, 8)


def test_one_short_epoch_reproduces_exactly_and_matches_the_recorded_fixture():
    import json

    import tiny_epoch

    a, b = train(tiny_epoch.CONFIG), train(tiny_epoch.CONFIG)
    sa, sb = a.net.state_dict(), b.net.state_dict()
    assert all(torch.equal(sa[n], sb[n]) for n in sa)
    assert tiny_epoch.losses(a) == tiny_epoch.losses(b)
    recorded = json.loads(tiny_epoch.FIXTURE.read_text())
    mine = tiny_epoch.record(a)
    if mine["machine"] == recorded["machine"]:  # the same CPU kernels and torch: bit for bit
        assert mine["losses"] == recorded["losses"]
        assert mine["weights_sha256"] == recorded["weights_sha256"]
    else:  # another CPU rounds differently (see docs/benchmarks.md); the run must still agree
        for got, want in zip(mine["losses"], recorded["losses"], strict=True):
            assert got[0] == want[0] and got[1:] == pytest.approx(want[1:], rel=1e-3)


def test_the_shipped_weights_name_the_commit_and_command_that_made_them():
    import hashlib
    import json
    from pathlib import Path

    from labflow_sdcnn.network import load_weights

    weights = Path(__file__).resolve().parents[2] / "plugins" / "labflow_sdcnn" / "weights"
    provenance = json.loads((weights / "sdcnn.provenance.json").read_text())
    shipped = weights / provenance["file"]
    assert hashlib.sha256(shipped.read_bytes()).hexdigest() == provenance["sha256"]
    _, meta = load_weights(shipped)
    assert provenance["command"] == meta["command"]
    assert len(provenance["commit"]) == 40
    benchmarks = (weights.parents[2] / "docs" / "benchmarks.md").read_text()
    assert provenance["commit"][:7] in benchmarks and "sdcnn.provenance.json" in benchmarks


def test_ten_steps_in_all_train_too():
    # 45 training films in one batch, 10 epochs: OneCycleLR's one-step warm-up divided by zero
    ten = TrainConfig(**{**TINY.__dict__, "epochs": 10, "batch": 45})
    assert len(train(ten).history) == 11
