"""Hopper recovery probe: how well [x_t, z_t] linearly predicts a dropped state dim.

On the bundled expert's Hopper-v5 demonstrations (25 episodes, cached), for each dropped dim (the 3rd, thigh
angle; the 2nd, torso angle), fit a sequence model with its defaults on all 25 episodes' kept dims, take the
filtered means z_t = E[z_t | x_{1:t}] and report the held-out-by-episode R^2 of a least-squares fit of the dropped
dim on [x_t, z_t] (``deconf.il.evaluate.heldout_r2``), with the fit's wall and CPU seconds. The bar for the
sequence models is R^2 >= 0.9 at some k <= 16 (target 0.95); x_t alone gives 0.605 (3rd) and 0.782 (2nd).

    python benchmarks/hopper_recovery.py                      # lgssm and dmm, k in {4, 8, 16}, both drops
    python benchmarks/hopper_recovery.py --models dmm --ks 16 --seeds 0 1 2 --out /tmp/dmm.jsonl

Runs on one torch thread (``torch.set_num_threads(1)``); on a shared machine the wall time is inflated, the
CPU time much less.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import heldout_r2
from deconf.il.expert import load_expert
from deconf.models import MODELS

DROPS = {"3rd": (2,), "2nd": (1,)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["lgssm", "dmm"], choices=["lgssm", "dmm"])
    ap.add_argument("--ks", nargs="+", type=int, default=[4, 8, 16])
    ap.add_argument("--drops", nargs="+", default=list(DROPS), choices=list(DROPS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--episodes", type=int, default=25)
    ap.add_argument("--params", default="{}", help='JSON overrides of the defaults, e.g. \'{"overshoot": 0}\'')
    ap.add_argument("--out", default=None, help="append one JSON line per fit to this file")
    args = ap.parse_args()
    params = json.loads(args.params)
    torch.set_num_threads(1)
    demos = generate_demonstrations(load_expert(), args.episodes, seed=0, progress=False)
    print(f"{'model':6} {'k':>3} {'drop':5} {'seed':>4} {'R2':>7} {'R2 x_t':>7} {'fit s':>7} {'cpu s':>7}", flush=True)
    for drop_name in args.drops:
        drop = DROPS[drop_name]
        x, y = demos.states(drop), demos.dropped_states(drop)
        r2_x = heldout_r2(x, y, demos.episode_ids)
        for name in args.models:
            for k in args.ks:
                for seed in args.seeds:
                    t0, c0 = time.perf_counter(), time.process_time()
                    model = MODELS[name](k, progress=False, **params).fit(x, episode_starts=demos.episode_starts, seed=seed)
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    z = model.posterior_mean(x, episode_starts=demos.episode_starts)
                    r2 = heldout_r2(np.c_[x, z], y, demos.episode_ids)
                    print(f"{name:6} {k:>3} {drop_name:5} {seed:>4} {r2:7.3f} {r2_x:7.3f} {wall:7.1f} {cpu:7.1f}", flush=True)
                    if args.out:
                        row = dict(model=name, params=params, k=k, drop=drop_name, seed=seed, r2=r2, r2_x=r2_x, fit_s=wall, cpu_s=cpu)
                        with open(args.out, "a") as f:
                            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
