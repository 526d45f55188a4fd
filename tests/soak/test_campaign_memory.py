"""A long campaign must not keep every slide it has seen: the lab holds the bed's and the
station's slides only (each about 50 MB with its truth rasters)."""

from __future__ import annotations

import gc
import weakref

from labflow import clock as clocks
from labflow_sim.config import SimConfig
from labflow_sim.lab import SimLab


def test_slides_exchanged_off_the_bed_are_freed():
    async def main():
        refs = []
        async with SimLab(SimConfig(), truth_maps=False, slide_exchange_s=30) as lab:
            for batch in ("0", "1", "2"):
                await lab.present(batch)
                await lab.load(batch)
                refs.append(weakref.ref(lab.slide))
            await lab.present("3")  # at the station, while slide 2 is on the bed
            gc.collect()
            alive = [r() is not None for r in refs]
            seeds = [e["seed"] for e in lab.truth.events if e["kind"] == "slide_presented"]
        return alive, seeds

    alive, seeds = clocks.SimClock(1e9).run(main)
    assert alive == [False, False, True]
    assert seeds == [0, 1, 2, 3]  # a new seed for each slide, as before
