"""The bed camera sees the loaded slide where its exchange put it."""

from __future__ import annotations

import numpy as np

from labflow_sim.bedcamera import BedCamera
from labflow_sim.realism import Exchange


def _dark_centroid(frame: np.ndarray, near: np.ndarray, r: int = 60) -> np.ndarray:
    """Centroid (px) of the darker-than-bed pixels in a window around ``near``."""
    x0, y0 = (np.round(near) - r).astype(int)
    win = frame[y0:y0 + 2 * r, x0:x0 + 2 * r].mean(axis=2)
    weight = np.clip(win.max() - win, 0, None)
    weight[weight < 0.5 * weight.max()] = 0
    yy, xx = np.mgrid[y0:y0 + 2 * r, x0:x0 + 2 * r]
    return np.array([(weight * xx).sum(), (weight * yy).sum()]) / weight.sum()


def test_without_an_exchange_it_sees_what_the_station_sees(slide, camera):
    bed = BedCamera(slide, camera.config, camera.look)
    assert np.array_equal(bed.frame(noise=False), camera.frame(noise=False))


def test_a_film_appears_where_the_exchange_moved_it(slide, camera):
    glass = slide.glass_mm
    centre = ((glass[0] + glass[2]) / 2, (glass[1] + glass[3]) / 2)
    exchange = Exchange(0.35, -0.25, 0.8, centre)
    bed = BedCamera(slide, camera.config, camera.look, exchange=exchange)
    film = slide.films[0]
    where = np.asarray(film.center, float)[None]
    on_bed = exchange.to_bed(where)
    assert np.allclose(exchange.to_slide_xy(on_bed), where)
    seen = _dark_centroid(bed.frame(noise=False), bed.robot_to_pixel(on_bed)[0])
    before = _dark_centroid(camera.frame(noise=False), camera.robot_to_pixel(where)[0])
    moved = seen - before
    expected = bed.robot_to_pixel(on_bed)[0] - camera.robot_to_pixel(where)[0]
    assert np.linalg.norm(expected) > 3  # the exchange moves the film by several pixels
    assert np.allclose(moved, expected, atol=0.3)


def test_overlays_paint_the_scene(slide, camera):
    bed = BedCamera(slide, camera.config, camera.look)

    def spot(scene: np.ndarray, cam: BedCamera) -> None:
        scene[100, 200] = 255.0

    bed.overlays.append(spot)
    assert (bed.frame(noise=False)[100, 200] == 255).all()


def test_the_lab_puts_a_loaded_slide_under_the_bed_camera_with_its_exchange():
    from labflow.clock import SimClock
    from labflow_sim.lab import SimLab, camera_at, lab_config

    async def main():
        lab = SimLab(lab_config(seed=3, slide={"rows": 2, "cols": 3}), truth_maps=False)
        await lab.open()
        try:
            bed = camera_at(lab.addresses["bed_camera"])
            before = bed.exchange
            await lab.present("b1")
            await lab.load("b1")
            return before, bed.exchange, bed.slide is lab.slide, lab.gantry.exchange
        finally:
            await lab.close()

    before, after, same_slide, gantry_exchange = SimClock(1e5).run(main)
    assert before == Exchange() and same_slide
    assert after == gantry_exchange and after != Exchange()
