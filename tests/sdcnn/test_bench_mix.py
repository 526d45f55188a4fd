"""The benchmark's sim-slide trials are the simulator's own films, rasterised faithfully."""

from __future__ import annotations

import numpy as np


def test_sim_slide_masks_are_the_slides_films_at_the_crop_scale():
    from labflow_sdcnn.bench import sim_slide_masks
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
