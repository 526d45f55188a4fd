"""The default pose predictor against another checkout's, on the same films, back to back.

    python -m labflow_sdcnn.bench.vs_base --base /tmp/base [--mix sim-slide] [--rounds 3]

``--base`` is a checkout to compare with (for instance ``git worktree add /tmp/base main``).
Each round runs one process per tree (PYTHONPATH set to that tree), alternating which goes
first, so load from other jobs falls on both alike. Each process times batched ``predict``
calls (best of ``--repeats``) on the same films and writes its poses; the report gives the
median ms per film of each tree, the ratio, and whether every returned pose is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parents[3]  # this checkout's root


def worker(args: argparse.Namespace) -> int:
    """Run in the tree on PYTHONPATH: time the predictor and dump its poses as JSON."""
    # The tree's package before torch: it may set the environment torch reads as it loads.
    from labflow_sdcnn.bench.poses import SIM_SLIDE, sim_slide_masks  # noqa: I001
    from labflow_sdcnn.commands import make_predictor
    from labflow_sdcnn.metrics import time_per_film
    from labflow_sdcnn.predictors import PoseWarning
    from labflow_sdcnn.shapes import HELD_OUT_SEED, MIXES, make_films
    import torch

    warnings.simplefilter("ignore", PoseWarning)
    torch.set_num_threads(args.threads)
    if args.mix == SIM_SLIDE:
        masks = sim_slide_masks(HELD_OUT_SEED + args.seed)[: args.films]  # as bench poses
    else:
        masks = [f.mask for f in make_films(MIXES[args.mix], args.films,
                                            HELD_OUT_SEED + args.seed)]
    pred = make_predictor("sdcnn")
    poses = pred.predict(masks, args.k)  # also the warm-up
    ms = time_per_film(pred, masks, args.k, repeats=args.repeats)
    import labflow_sdcnn

    out = {"tree": labflow_sdcnn.__file__, "ms": ms,
           "poses": [[[p.x, p.y, p.theta_deg] for p in film] for film in poses]}
    Path(args.worker).write_text(json.dumps(out), encoding="utf-8")
    return 0


def run_tree(tree: Path, args: argparse.Namespace, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{tree / 'plugins'}")
    import labflow_sdcnn

    if labflow_sdcnn.OMP_POLICY_DEFAULTED:  # this process's default: each tree sets its own
        env.pop("OMP_WAIT_POLICY", None)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(out),
           "--mix", args.mix, "--films", str(args.films), "--k", str(args.k),
           "--seed", str(args.seed), "--threads", str(args.threads),
           "--repeats", str(args.repeats)]
    subprocess.run(cmd, env=env, check=True, cwd=tree)
    result = json.loads(out.read_text(encoding="utf-8"))
    if not Path(result["tree"]).resolve().is_relative_to(tree):
        raise SystemExit(f"the run for {tree} imported {result['tree']}")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path)
    ap.add_argument("--mix", default="held-out", help="held-out, sim-like or sim-slide")
    ap.add_argument("--films", type=int, default=100)
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    if args.base is None or not (args.base / "plugins" / "labflow_sdcnn").is_dir():
        raise SystemExit("--base must name a labflow checkout")
    trees = {"base": args.base.resolve(), "new": HERE}
    ms: dict[str, list[float]] = {name: [] for name in trees}
    poses: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for name in order:
                result = run_tree(trees[name], args, Path(tmp) / f"{name}.json")
                ms[name].append(result["ms"])
                poses[name] = result["poses"]
    same = poses["base"] == poses["new"]
    print(f"{args.films} {args.mix} films, k={args.k}, {args.threads} threads, "
          f"{args.rounds} rounds")
    for name in trees:
        print(f"{name:5} ms/film median {statistics.median(ms[name]):.3f} "
              f"[{min(ms[name]):.3f}-{max(ms[name]):.3f}]")
    print(f"new / base: {statistics.median(ms['new']) / statistics.median(ms['base']):.3f}; "
          f"returned poses identical: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
