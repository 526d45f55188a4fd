"""Self-supervised training: a tiny run lowers the loss, and a seed fixes the weights."""

from __future__ import annotations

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
    assert meta["config"]["widths"] == [4, 4, 8] or tuple(meta["config"]["widths"]) == (4, 4, 8)
