"""The benchmark's sim-slide trials are the simulator's own films, rasterised faithfully."""

from __future__ import annotations

import numpy as np


def test_sim_slide_masks_are_the_slides_films_at_the_crop_scale():
    from labflow_sdcnn.bench.poses import sim_slide_masks
    from labflow_sim.slide import Slide, SlideConfig

    masks = sim_slide_masks(7)
    films = Slide.generate(SlideConfig(seed=7)).films
    assert len(masks) == len(films) == 35
    for mask, film in zip(masks, films, strict=True):
        assert mask.shape == (200, 200) and mask.dtype == bool
        area_mm2 = mask.sum() * 0.117**2
        assert abs(area_mm2 / film.region.area() - 1) < 0.03
        ys, xs = np.nonzero(mask)
        assert abs(xs.mean() - 99.5) < 3 and abs(ys.mean() - 99.5) < 3  # centred on the film


def test_largest_component_agrees_with_full_labelling_on_awkward_masks():
    import cv2

    from labflow_sdcnn.framing import largest_component

    yy, xx = np.mgrid[:80, :90]
    r = np.hypot(xx - 45, yy - 40)
    ring_with_island = ((r > 15) & (r < 30)) | (r < 5)
    two_blobs = (np.hypot(xx - 20, yy - 20) < 10) | (np.hypot(xx - 65, yy - 50) < 14)
    touching_edge = np.hypot(xx, yy - 40) < 20
    diagonal = np.zeros((10, 10), bool)
    diagonal[2, 2] = diagonal[3, 3] = True  # one 8-connected blob
    for mask in (ring_with_island, two_blobs, touching_edge, diagonal, np.zeros((5, 5), bool)):
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8),
                                                               connectivity=8)
        blob, count, bbox = largest_component(mask)
        assert count == n - 1
        if count:
            best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            assert np.array_equal(blob, labels == best)
            assert bbox == tuple(int(v) for v in stats[best, :4])
