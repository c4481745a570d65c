"""Robust BC: plain BC recipes on the full clean Hopper-v5 observation, many training seeds.

Every candidate trains on the bundled expert's 25 cached demonstrations with training seeds 0..S-1 and is
evaluated on the same E episodes (reset seeds 10_000..10_000+E-1) for every seed, so seeds are paired.
One JSON line per (candidate, seed) is appended to ``--out`` as it finishes (long run: poll the file).

Usage: ``python benchmarks/robust_bc.py [--seeds 10] [--first-seed 0] [--episodes 20] [--out FILE] [candidate ...]``;
``summarize(FILE)`` prints the table (mean, 95% t interval over seeds, min seed, % of the expert).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

#: candidate name -> train_bc keyword arguments (on top of epochs=50, 2 x 256)
CANDIDATES: dict[str, dict] = {
    "plain (linear, Adam)": {},
    "tanh + AdamW 1e-4": {"robust": True, "members": 1},
    "tanh + AdamW + early stop (20% episodes)": {"robust": True, "members": 1, "val_frac": 0.2},
    "tanh + AdamW + input noise 0.1": {"robust": True, "members": 1, "input_noise": 0.1},
    "tanh + AdamW, 3-member ensemble": {"robust": True, "members": 3},  # = robust=True
    "linear + AdamW 1e-4": {"optimizer": "adamw", "weight_decay": 1e-4},
}
EVAL_SEED = 10_000


def run(names: list[str], seeds: int, episodes: int, out: Path, demo_episodes: int = 25, first_seed: int = 0,
        expert_row: bool = True) -> None:
    import torch

    from deconf.il.bc import train_bc
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import load_expert

    torch.set_num_threads(1)
    expert = load_expert()
    demos = generate_demonstrations(expert, demo_episodes, seed=0, progress=False)
    x = demos.inputs(())
    with out.open("a") as f:
        if expert_row:
            res = evaluate(expert, make_env, episodes, seed=EVAL_SEED)
            f.write(json.dumps({"candidate": "expert", "seed": 0, "returns": res.returns.tolist()}) + "\n")
            f.flush()
        for name in names:
            for s in range(first_seed, first_seed + seeds):
                t0 = time.perf_counter()
                pol = train_bc(x, demos.actions, seed=s, progress=False, episode_ids=demos.episode_ids,
                               **CANDIDATES[name])
                t1 = time.perf_counter()
                res = evaluate(pol, make_env, episodes, seed=EVAL_SEED)
                f.write(json.dumps({"candidate": name, "seed": s, "returns": res.returns.tolist(),
                                    "train_s": t1 - t0, "eval_s": time.perf_counter() - t1}) + "\n")
                f.flush()


def summarize(path: str | Path) -> str:
    """Markdown table of a results file: per candidate, mean over seeds of the per-seed mean return."""
    from scipy import stats

    rows: dict[str, list] = {}
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        rows.setdefault(r["candidate"], []).append((r["seed"], np.mean(r["returns"])))
    expert = np.mean(rows.pop("expert")[0][1])
    lines = [f"expert: {expert:.0f}", "", "| candidate | seeds | mean [95% CI over seeds] | min seed | % expert (mean / min) |",
             "|---|---|---|---|---|"]
    for name, vals in rows.items():
        m = np.array([v for _, v in vals])
        half = stats.t.ppf(0.975, len(m) - 1) * m.std(ddof=1) / np.sqrt(len(m)) if len(m) > 1 else 0.0
        lines.append(f"| {name} | {len(m)} | {m.mean():.0f} [{m.mean() - half:.0f}, {m.mean() + half:.0f}] | "
                     f"{m.min():.0f} | {100 * m.mean() / expert:.1f} / {100 * m.min() / expert:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="*", default=list(CANDIDATES))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("robust_bc.jsonl"))
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--summarize", action="store_true")
    a = ap.parse_args()
    if not a.summarize:
        run(a.candidates, a.seeds, a.episodes, a.out, first_seed=a.first_seed, expert_row=a.first_seed == 0)
    print(summarize(a.out))
