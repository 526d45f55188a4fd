"""The paper's comparison: its architecture, the seven supervised baselines and their labels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from labflow.errors import UsageError
from labflow.geometry import ContactRules, Pose, check_contacts
from labflow_sdcnn.params import TrainConfig
from labflow_sdcnn.supervised import LOSSES, flip_half_turn, order_contacts, supervised_loss

PX_RULES = ContactRules().in_units(1 / 0.117)

# Errors -0.5, 3 and 12 (px or deg): inside and beyond each loss's bend.
PRED = torch.tensor([[0.0, 3.0, 12.0]])
TARGET = torch.tensor([[0.5, 0.0, 0.0]])
HAND = {
    "mse": [0.25, 9.0, 144.0],
    "mae": [0.5, 3.0, 12.0],
    "huber": [0.125, 2.5, 11.5],  # delta 1: e^2 / 2, then |e| - 1/2
    # w = 10, eps = 2: 10 ln(1 + |e| / 2) below 10, then |e| - (10 - 10 ln 6)
    "wing": [10 * math.log(1.25), 10 * math.log(2.5), 12 - 10 + 10 * math.log(6)],
    # c = 0.2 x 12 = 2.4: |e| below, (e^2 + c^2) / 2c above
    "berhu": [0.5, (9 + 2.4**2) / 4.8, (144 + 2.4**2) / 4.8],
    "barron": [math.sqrt(1.25) - 1, math.sqrt(10) - 1, math.sqrt(145) - 1],  # alpha 1, c 1
    # rate floored at 1e-3: rate - y ln(rate)
    "poisson": [1e-3 - 0.5 * math.log(1e-3), 3.0, 12.0],
}


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_each_loss_matches_its_hand_computed_value(name):
    got = LOSSES[name](PRED, TARGET)[0].tolist()
    assert got == pytest.approx(HAND[name], rel=1e-5)
    assert float(supervised_loss(name, PRED, TARGET)[0]) == pytest.approx(np.mean(HAND[name]),
                                                                          rel=1e-5)


def test_the_poisson_loss_is_least_at_the_target():
    target = torch.full((1, 5), 3.0)
    pred = torch.tensor([[1.0, 2.0, 3.0, 4.0, 6.0]])
    assert int(LOSSES["poisson"](pred, target).argmin()) == 2
    assert float(LOSSES["poisson"](torch.tensor([[2.0]]), torch.tensor([[3.0]]))) == (
        pytest.approx(2 - 3 * math.log(2)))


def test_every_loss_pulls_the_prediction_towards_the_label():
    for name in LOSSES:
        pred = torch.tensor([[5.0, -4.0]], requires_grad=True)
        LOSSES[name](pred + 10, torch.tensor([[10.0, 10.0]])).sum().backward()
        assert pred.grad[0, 0] > 0 and pred.grad[0, 1] < 0, name


def test_labels_are_ordered_and_turn_with_the_film():
    poses = torch.tensor([[[40.0, 5.0, 10.0], [3.0, 50.0, 30.0], [20.0, 20.0, 0.0]]])
    ordered = order_contacts(poses)
    assert ordered[0, :, 0].tolist() == [3.0, 20.0, 40.0]
    assert ordered[0, 0].tolist() == [3.0, 50.0, 30.0]  # a contact's x, y and yaw stay together
    turned = flip_half_turn(ordered, 64)
    assert turned[0, 0].tolist() == [63 - 40.0, 63 - 5.0, 10.0]
    assert torch.equal(flip_half_turn(turned, 64), ordered)


def _valid(framed, region, canon) -> bool:
    xy = framed.to_input(canon[:, :2].numpy())
    poses = [Pose(float(x), float(y), float(t))
             for (x, y), t in zip(xy, canon[:, 2].tolist(), strict=True)]
    return all(check_contacts(poses, region, PX_RULES))


def test_labels_are_valid_wherever_the_random_search_found_a_valid_set():
    from labflow_sdcnn.framing import film_region, frame_mask
    from labflow_sdcnn.predictors import candidate_sets
    from labflow_sdcnn.shapes import TRAIN_MIX, make_films
    from labflow_sdcnn.supervised import make_labels

    # Training-mix films from 5 to 18 mm: on some no set of 3 fits, on some only a few do.
    masks = [f.mask for f in make_films(TRAIN_MIX, 24, 5)]
    regions = [film_region(m) for m in masks]
    framed = [frame_mask(m, 0.117, ContactRules(), r) for m, r in zip(masks, regions,
                                                                        strict=True)]
    labels = make_labels(framed, regions, 3, n=100, seed=0)
    assert labels.shape == (24, 3, 3)
    found = 0
    for i, (f, region) in enumerate(zip(framed, regions, strict=True)):
        sets = candidate_sets(torch.from_numpy(f.prior), 3, 100, 0, i, (0.0, 44.0))
        if any(_valid(f, region, s) for s in sets):
            found += 1
            assert _valid(f, region, labels[i]), f"film {i}: a valid set existed"
    assert 5 <= found < 24  # both kinds of film are in the sample
    # The label generator is seeded: the same labels again, others under another seed.
    assert torch.equal(make_labels(framed[:3], regions[:3], 3, 100, 0), labels[:3])
    assert not torch.equal(make_labels(framed[:3], regions[:3], 3, 100, 1), labels[:3])


TINY = dict(images=30, val_split=0.2, epochs=3, batch=8, lr=1e-2, patience=10, threads=1,
            widths=(4, 8, 8), hidden=16, val_films=4, k=3, label_n=10)


def test_a_tiny_supervised_run_lowers_its_validation_loss():
    from labflow_sdcnn.train import train

    result = train(TrainConfig(**TINY, objective="huber"))
    assert result.best_val_loss < result.history[0]["val_loss"]


@pytest.fixture(scope="module")
def tiny_paper_weights(tmp_path_factory):
    """A reduced-width sdcnn-paper, trained self-supervised for one epoch."""
    from labflow_sdcnn.train import save_result, train

    config = TrainConfig(**{**TINY, "epochs": 1}, arch="sdcnn-paper",
                         arch_options={"input_px": 24, "channels": (2, 4), "fc": (8, 8)})
    result = train(config)
    out = tmp_path_factory.mktemp("paper") / "paper.pt"
    save_result(result, config, out, "test")
    return out


def test_the_paper_network_has_the_papers_layers_and_size():
    from labflow_sdcnn.network import PaperNet, SpatialAttention, parameter_count

    net = PaperNet(k=3, input_px=40, channels=(3, 5), fc=(12, 6))
    kinds = [type(m).__name__ for m in net.features] + [type(m).__name__ for m in net.regressor]
    assert kinds == ["Conv2d", "BatchNorm2d", "ReLU", "SpatialAttention", "Conv2d",
                     "BatchNorm2d", "ReLU", "MaxPool2d", "Dropout", "Flatten",
                     "Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert isinstance(net.features[3], SpatialAttention)
    # 40 -> 38 -> 36 px, pooled to 18: 18 x 18 x 5 inputs to FC 12, then FC 6, then 3k.
    fc = 18 * 18 * 5 * 12 + 12 + 12 * 6 + 6 + 6 * 9 + 9
    convs = 2 * 3 * 9 + 2 * 3 + 2 * 7 * 7 + 3 * 5 * 9 + 2 * 5
    assert parameter_count(net) == fc + convs
    out = net.eval()(torch.rand(2, 2, 64, 64), torch.zeros(2, 2), torch.full((2,), 3))
    assert out.shape == (2, 3, 3)
    assert (out[..., 2] >= 0).all() and (out[..., 2] <= 44).all()
    # At full width, the 0.92 billion weights the authors' code has: counted, not built.
    side = (200 - 4) // 2
    assert 0.91e9 < side * side * 80 * 1200 < 0.93e9


def _names():
    from labflow.plugins import get_registry

    return get_registry().names("pose_predictor")


def test_every_predictor_name_is_registered():
    assert set(_names()) >= {"sdcnn", "refine", "random-search", "sdcnn-paper", "sdcnn-equal",
                             *LOSSES}


@pytest.mark.parametrize("name", ["sdcnn", "refine", "random-search", "sdcnn-paper",
                                  "sdcnn-equal", *sorted(LOSSES)])
def test_every_predictor_runs_on_a_few_masks(name, held_out_films, tiny_paper_weights):
    from labflow_sdcnn.commands import make_predictor

    # The full-width paper network (3.7 GB) is only for the benchmark's timing.
    params = {"weights": str(tiny_paper_weights)} if name == "sdcnn-paper" else {}
    predictor = make_predictor(name, **params)
    masks = [f.mask for f in held_out_films[:3]]
    results = predictor.predict_detailed(masks, 3)
    assert len(results) == 3
    for mask, result in zip(masks, results, strict=True):
        from labflow.geometry import MaskRegion

        assert len(result.raw) == 3 and 1 <= len(result.poses) <= 3
        assert all(check_contacts(result.poses, MaskRegion(mask), PX_RULES))


def test_a_network_trained_at_one_k_refuses_another(tiny_paper_weights):
    from labflow_sdcnn.commands import make_predictor

    predictor = make_predictor("sdcnn-paper", weights=str(tiny_paper_weights))
    with pytest.raises(UsageError, match="trained for k = 3 only"):
        predictor.predict([np.ones((50, 50), bool)], 2)


def test_the_shipped_baselines_record_the_equal_budget():
    from labflow_sdcnn.network import load_weights
    from labflow_sdcnn.predictors import WEIGHTS_DIR

    configs = {}
    for name in ("sdcnn-equal", *LOSSES):
        _, meta = load_weights(WEIGHTS_DIR / f"{name}.pt")
        assert meta["command"].startswith("labflow train ")
        assert meta["objective"] == ("sdcnn" if name == "sdcnn-equal" else name)
        config = dict(meta["config"])
        config.pop("objective")
        configs[name] = config
    first = configs["sdcnn-equal"]
    assert first["k"] == 3
    assert all(c == first for c in configs.values())  # only the objective differs


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "mse", "--k", "7"], "--k must be from 1 to 6"),
        (["train", "wing", "--label-n", "0"], "--label-n must be >= 1"),
        (["train", "sdcnn-paper", "--channels", "4"], "--channels must be two positive"),
        (["train", "comparison"], "name the folder for the weights files with --out"),
        (["train", "comparison", "--out", "x", "--models", "mse,nope"], "unknown model(s) nope"),
        (["bench", "poses", "--timing-films", "0"], "and --timing-films must be >= 1"),
    ],
)
def test_bad_comparison_options_get_one_line(capsys, argv, message):
    from labflow.cli import main

    assert main(argv) == 1
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_the_comparison_benchmark_prints_the_papers_claims_beside_the_measured(capsys):
    from labflow.cli import main

    names = ",".join(["sdcnn", "sdcnn-equal", *LOSSES])
    code = main(["bench", "poses", "--films", "3", "--trials", "2", "--reference", "0",
                 "--threads", "1", "--predictors", names, "--timing", "sdcnn-equal",
                 "--timing-films", "2"])
    out = capsys.readouterr().out
    assert code == 0
    assert "sdcnn-equal (timing only, 2 films)" in out
    claims = out[out.index("the paper's claim"):]
    for ours in ("sdcnn", "sdcnn-equal"):
        rows = [line for line in claims.splitlines() if line.startswith(ours + " ")]
        assert len(rows) == 2, claims
        assert "+20.0%" in rows[0] and "robust (wing, berhu, barron)" in rows[0]
        assert "+16.2%" in rows[1] and "conventional (mse, mae, huber, poisson)" in rows[1]
