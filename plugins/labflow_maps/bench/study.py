"""How much more contacts, or a better map model, can cut a clean film's map error (sampled).

``python -m labflow_maps.bench.study [--seed 1000] [--slides 20]``: on each slide drawn from
the simulator's film model, every clean film (no defect) gets up to 6 contacts spread out as
in ``labflow bench maps`` (:func:`~labflow_maps.bench.flags.spread_poses`: each the farthest
from those before, so the 4th sits in the largest gap the first 3 leave), reading the truth
averaged along the line with 0.3 % noise. For the films that hold 4 (and 6) contacts it
prints the median relative RMSE of the map against the truth with the first 3, 4 and 6
contacts, for both map models, the share of films whose error the 4th contact cuts by 30 %
or more, and the floor of a map drawn with the truth itself: the truth's best constant,
plane and quadratic over the film (least squares on every cell). Benchmarks only: it reads
the truth.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

MODELS = ("gaussian", "line-gp")
COUNTS = (3, 4, 6)


def _oracle(points: np.ndarray, truth: np.ndarray, degree: int) -> np.ndarray:
    """Least-squares polynomial of ``degree`` in x, y fitted to the truth on every cell."""
    x = (points - points.mean(axis=0)) / 3.0
    a = np.column_stack([x[:, 0] ** i * x[:, 1] ** j
                         for i in range(degree + 1) for j in range(degree + 1 - i)])
    coef, *_ = np.linalg.lstsq(a, truth, rcond=None)
    return np.asarray(a @ coef)


def study(seed: int, slides: int) -> dict[str, Any]:
    from labflow.protocols import Measurement
    from labflow_maps.analyser import FilmMaps
    from labflow_maps.bench.flags import spread_poses
    from labflow_maps.bench.judge import defect_share, film_kind, relative_rmse
    from labflow_maps.interpolate import region_raster
    from labflow_sim.slide import Slide

    analysers = {m: FilmMaps(map_model=m) for m in MODELS}
    err: dict[tuple[str, int], list[float]] = {(m, k): [] for m in MODELS for k in COUNTS}
    floor: dict[int, list[float]] = {d: [] for d in (0, 1, 2)}
    for s in range(seed, seed + slides):
        slide = Slide.generate(seed=s)
        rng = np.random.default_rng([s, 12])
        for index, truth in enumerate(slide.films):
            if film_kind(defect_share(slide, index)) != "clean":
                continue
            film = truth.to_film()
            poses = spread_poses(film.region, truth.center, truth.outline.r_max, max(COUNTS), rng)
            if len(poses) < 4:
                continue
            mask, frame = region_raster(film.region, 0.1)
            ii, jj = np.nonzero(mask)
            points = frame.to_mm(np.column_stack([jj, ii]).astype(float))
            on_film, g = slide.film_index_at(points) == index, slide.g_ph_at(points)
            reads = [float(slide.conductance_along(*p.endpoints(4.5))[1])
                     * float(np.exp(rng.normal(0.0, 0.003))) for p in poses]
            for m, analyser in analysers.items():
                for k in COUNTS:
                    if len(poses) < k:
                        err[(m, k)].append(np.nan)
                        continue
                    ms = [Measurement(film.id, i, p, "measured", True, fields={"g_ph_S": v})
                          for i, (p, v) in enumerate(zip(poses[:k], reads[:k], strict=True))]
                    values = analyser.analyse_film(film, ms)["map"]["values"][ii, jj]
                    err[(m, k)].append(relative_rmse(values, g, on_film) or np.nan)
            for d in floor:
                fit = _oracle(points[on_film], g[on_film], d)
                floor[d].append(relative_rmse(fit, g[on_film], np.ones(len(fit), bool)) or np.nan)
    return {"err": {key: np.array(v, float) for key, v in err.items()},
            "floor": {d: np.array(v, float) for d, v in floor.items()}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m labflow_maps.bench.study")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--slides", type=int, default=20)
    args = parser.parse_args(argv)
    out = study(args.seed, args.slides)
    err, base = out["err"], out["err"][("gaussian", 3)]
    print(f"seeds {args.seed}..{args.seed + args.slides - 1}: clean films holding 4 contacts "
          f"{len(base)}, holding 6 {int(np.isfinite(err[('gaussian', 6)]).sum())}")
    print("model, contacts: median relative RMSE (films holding 6 only) | median ratio to "
          "gaussian k=3 | to the model's own k=3 | share the model's own k=3 cut by >= 30 %")
    for (m, k), v in err.items():
        ok, own = np.isfinite(v), err[(m, 3)]
        six = ok & np.isfinite(err[("gaussian", 6)])
        print(f"{m:9s} k={k}: {np.median(v[ok]):.4f} ({np.median(v[six]):.4f}) | "
              f"{np.median(v[ok] / base[ok]):.3f} | {np.median(v[ok] / own[ok]):.3f} | "
              f"{np.mean(v[ok] <= 0.7 * own[ok]):.1%}")
    for d, v in out["floor"].items():
        print(f"truth's own best {('constant', 'plane', 'quadratic')[d]}: {np.median(v):.4f} "
              f"({np.median(v) / np.median(base):.3f}x gaussian k=3)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
