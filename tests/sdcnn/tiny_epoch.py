"""One short training epoch on tiny data, and the record of it that the tests compare against.

Re-make the recorded fixture (after a change that is meant to alter training) with

    python tests/sdcnn/tiny_epoch.py

which writes ``tests/fixtures/sdcnn_tiny_epoch.json``: the losses of every epoch row, the
weights' SHA-256 and the machine that made them.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

from labflow_sdcnn.params import TrainConfig
from labflow_sdcnn.train import TrainResult, machine, train

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "sdcnn_tiny_epoch.json"
CONFIG = TrainConfig(images=60, val_split=0.25, epochs=1, batch=15, lr=1e-2, patience=10,
                     threads=1, widths=(4, 8, 8), hidden=16, val_films=5)


def weights_sha256(result: TrainResult) -> str:
    digest = hashlib.sha256()
    for name, tensor in result.net.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def losses(result: TrainResult) -> list[list[Any]]:
    """[epoch, training loss, validation loss, validation valid-pose rate] per history row."""
    return [[r["epoch"], r["loss"], r["val_loss"], r["val_valid_rate"]] for r in result.history]


def record(result: TrainResult) -> dict[str, Any]:
    return {"losses": losses(result), "weights_sha256": weights_sha256(result),
            "machine": machine()}


if __name__ == "__main__":
    FIXTURE.write_text(json.dumps(record(train(CONFIG)), indent=1) + "\n")
    print(f"wrote {FIXTURE}", file=sys.stderr)
