"""Positions-only benchmark: how well each sequence model's z recovers the hidden velocities.

For every saved fit of a benchmark folder (``fits/<row>-k<k>__seed<s>.safetensors``, written by
``deconf experiment --benchmark positions-only``), the held-out-by-episode R^2 (``deconf.il.evaluate.heldout_r2``,
the last 20% of the episodes held out) of a least-squares fit of each hidden velocity on [x_t, z_t], x_t the kept
positions and z_t the fit's filtered means on the benchmark's training transitions; the first line is x_t alone.
A substitute that a policy can use should carry the velocities (the hidden confounders of this benchmark).

    python benchmarks/positions_recovery.py results/positions/hopper
    python benchmarks/positions_recovery.py results/positions/hopper --seed 0
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np


def recovery(folder: str | Path, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """(label, R^2 per hidden column) for x alone and for each saved fit of ``seed`` in ``folder``."""
    import deconf
    from deconf.il.evaluate import heldout_r2
    from deconf.il.history_bc import History
    from deconf.il.paper.positions import BenchmarkProfile, _demos
    from deconf.il.tasks import get_task

    folder = Path(folder)
    meta = json.loads((folder / "benchmark.json").read_text())
    prof = BenchmarkProfile(**{**meta["profile"], "windows": tuple(meta["profile"]["windows"])})
    task = get_task(meta["task"])
    demos, _ = _demos(task, prof, None)
    drop = History(1, prof.kept(task)).drop_dims(demos.observations.shape[1])
    x, hidden = demos.states(drop), demos.dropped_states(drop)
    ids = np.cumsum(demos.episode_starts) - 1

    def r2(features: np.ndarray) -> np.ndarray:
        return np.array([heldout_r2(features, hidden[:, j], ids) for j in range(hidden.shape[1])])

    out = [("x alone", r2(x))]
    for path in sorted((folder / "fits").glob(f"*__seed{seed}.safetensors")):
        name = path.stem.rsplit("__seed", 1)[0]
        if not re.fullmatch(r"[a-z]+-k\d+", name):  # (the rollouts refits are of the demonstrations + rollouts)
            continue
        out.append((name, r2(np.c_[x, deconf.load(path).z])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for label, values in recovery(args.folder, args.seed):
        print(f"| {label} | " + " | ".join(f"{v:.3f}" for v in values) + f" | {values.mean():.3f} |")


if __name__ == "__main__":
    main()
