"""The shipped predictor: loads, meets a floor on held-out films, serves k = 1..6, and never
passes on an invalid pose, whatever the network produces."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest
import torch
from sdcnn_helpers import MM_PER_PX, disc

from labflow.geometry import ContactRules, MaskRegion, PixelFrame, check_contacts
from labflow.protocols import Film, FilmSet, Unplaced
from labflow_sdcnn.metrics import evaluate
from labflow_sdcnn.network import parameter_count
from labflow_sdcnn.predictors import DEFAULT_WEIGHTS

RULES = ContactRules()
PX_RULES = RULES.in_units(1 / MM_PER_PX)


def all_valid(masks, results) -> bool:
    return all(all(check_contacts(poses, MaskRegion(m), PX_RULES))
               for m, poses in zip(masks, results, strict=True))


def test_shipped_weights_are_small_and_load(shipped):
    assert DEFAULT_WEIGHTS.stat().st_size <= 5 * 2**20
    assert shipped.max_k == 6
    assert 10_000 < parameter_count(shipped.net) < 1_000_000
    assert "command" in shipped.meta  # the weights say how they were made


def test_shipped_weights_meet_a_floor_on_held_out_films(shipped, held_out_films):
    masks = [f.mask for f in held_out_films]
    ev = evaluate(shipped, masks, 3, MM_PER_PX, RULES)
    assert ev.raw.valid_rate >= 0.9  # the network alone
    assert ev.repaired.valid_rate >= 0.97 and ev.repaired.all_valid_rate >= 0.95
    assert ev.repaired.coverage > 0.15  # spread over the film, not stacked


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6])
def test_any_k_from_one_to_six_without_retraining(shipped, held_out_films, k):
    masks = [f.mask for f in held_out_films[:12]]
    results = shipped.predict_detailed(masks, k)
    assert all(len(r.raw) == k and len(r.poses) <= k for r in results)
    assert all_valid(masks, [r.poses for r in results])
    big = [r for r, f in zip(results, held_out_films, strict=False) if f.diameter_mm > 10]
    assert big and all(len(r.poses) == k for r in big)  # room for k on large films


def test_nan_or_wild_network_output_is_never_passed_on(shipped, monkeypatch):
    masks = [disc(50), disc(40)]
    real = shipped.net

    def broken(image, scalars, k):
        out = real(image, scalars, k)
        out[0] = float("nan")
        out[1, :, :2] = 1e6  # far off the grid
        return out

    monkeypatch.setattr(shipped, "net", broken)
    results = shipped.predict_detailed(masks, 3)
    assert all(not p.is_finite() for p in results[0].raw)
    assert any("not finite" in n for n in results[0].notes)
    assert all(len(r.poses) == 3 for r in results)
    assert all_valid(masks, [r.poses for r in results])


def test_random_search_and_refine_never_return_invalid_poses(held_out_films):
    from labflow_sdcnn.predictors import RandomSearchPredictor, RefinePredictor

    masks = [f.mask for f in held_out_films[:8]]
    for predictor in (RandomSearchPredictor(n=50), RefinePredictor(steps=5)):
        assert all_valid(masks, predictor.predict(masks, 3))


def test_refine_lowers_the_loss_of_the_network_poses(shipped, held_out_films):
    from labflow_sdcnn.framing import frame_mask
    from labflow_sdcnn.loss import PoseLoss
    from labflow_sdcnn.predictors import film_tensors, refine_poses

    framed = [frame_mask(f.mask, MM_PER_PX, RULES) for f in held_out_films[:10]]
    start = shipped.propose(framed, 3)
    refined = refine_poses(framed, start, steps=20, lr=0.3, yaw_range=(0.0, 44.0))
    _, _, prior, probe, sep = film_tensors(framed)
    loss = PoseLoss()
    with torch.no_grad():
        before = loss(torch.tensor(start, dtype=torch.float32), prior, probe, sep).total.mean()
        after = loss(torch.tensor(refined, dtype=torch.float32), prior, probe, sep).total.mean()
    assert after < before


def test_predict_poses_stage_fills_robot_frame_poses(shipped):
    from labflow_sdcnn.stage import PredictPosesStage

    # Two films on a slide; each crop is 200 x 200 px at 0.117 mm/px around its film.
    films = []
    for i, (cx, cy) in enumerate([(20.0, 30.0), (30.0, 30.0)]):
        frame = PixelFrame(origin=(cx - 99.5 * MM_PER_PX, cy - 99.5 * MM_PER_PX),
                           mm_per_px=MM_PER_PX)
        crop = disc(45 + 5 * i)
        films.append(Film(f"f{i}", MaskRegion(crop, frame), (cx, cy), crop=crop,
                          crop_frame=frame))
    films.append(Film("nocrop", films[0].region, (0.0, 0.0)))

    class Ctx:
        log = logging.getLogger("test")
        events: list = []

        async def publish(self, kind, **data):
            self.events.append(kind)

    async def go():
        queue: asyncio.Queue = asyncio.Queue()
        for item in (FilmSet(films), "passes through"):
            await queue.put(item)

        async def inbox():
            while not queue.empty():
                yield await queue.get()

        out = []

        async def emit(item):
            out.append(item)

        await PredictPosesStage(k=3).run(Ctx(), inbox(), emit)
        return out

    out = asyncio.run(go())
    # The film without a crop is announced as unplaced, ahead of the film set.
    assert out[0] == Unplaced("nocrop", (0, 1, 2), "film has no crop")
    assert out[2] == "passes through"
    poses = out[1].poses
    assert poses["nocrop"] == []
    for film in films[:2]:
        assert len(poses[film.id]) == 3
        assert all(check_contacts(poses[film.id], film.region, RULES))  # mm, robot frame
        xs = np.array([p.x for p in poses[film.id]])
        assert np.all(np.abs(xs - film.centroid[0]) < 5)  # near the film, in mm
