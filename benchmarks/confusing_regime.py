"""Where does the previous action confuse BC on Hopper-v5? Paired BC with vs without it (issue 12).

For each setting (dims dropped from the observation, number of demonstrations) robust BC is trained with
and without the previous action for training seeds 0..S-1 and evaluated on the same E episodes (reset
seeds 10_000..), so the per-seed difference ``without - with`` is paired; the table gives its mean and a
95% t interval over seeds. The expert always acts on the full state (its policy is a function of the
state alone), so the previous action is a nuisance input, never a cause.

Usage: ``python benchmarks/confusing_regime.py [--seeds 5] [--episodes 10] [--out FILE] [setting ...]``
(settings: the keys of :data:`SETTINGS`); ``--summarize`` prints the table of a results file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

VELOCITIES = tuple(range(5, 11))  # Hopper-v5 observation: 5 positions (0..4), 6 velocities (5..10)
#: name -> (dropped dims, demonstration episodes)
SETTINGS: dict[str, tuple[tuple[int, ...], int]] = {
    "velocities removed, 25 demos": (VELOCITIES, 25),
    "velocities removed, 5 demos": (VELOCITIES, 5),
    "full state, 5 demos": ((), 5),
    "3rd dim dropped, 25 demos": ((2,), 25),
}
EVAL_SEED = 10_000


def run(names: list[str], seeds: int, episodes: int, out: Path, epochs: int = 50) -> None:
    import torch

    from deconf.il.bc import train_bc
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import load_expert

    torch.set_num_threads(1)
    expert = load_expert()
    with out.open("a") as f:
        for name in names:
            drop, n_demo = SETTINGS[name]
            demos = generate_demonstrations(expert, n_demo, seed=0, progress=False)
            for s in range(seeds):
                row = {"setting": name, "seed": s}
                for prev in (False, True):
                    pol = train_bc(demos.inputs(drop, prev_action=prev), demos.actions, epochs=epochs, seed=s,
                                   robust=True, progress=False)
                    res = evaluate(pol, lambda: make_env(drop_dims=drop, prev_action=prev), episodes, seed=EVAL_SEED)
                    row["with_prev" if prev else "without_prev"] = res.returns.tolist()
                f.write(json.dumps(row) + "\n")
                f.flush()


def summarize(path: str | Path) -> str:
    """Markdown table: per setting, mean return without / with the previous action and the paired difference."""
    from scipy import stats

    rows: dict[str, list] = {}
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        rows.setdefault(r["setting"], []).append((np.mean(r["without_prev"]), np.mean(r["with_prev"])))
    out = ["| setting | seeds | BC without prev. action | BC with prev. action | without − with [95% CI] |",
           "|---|---|---|---|---|"]
    for name, v in rows.items():
        a = np.asarray(v)
        diff = a[:, 0] - a[:, 1]
        half = stats.t.ppf(0.975, len(a) - 1) * diff.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else np.nan
        out.append(f"| {name} | {len(a)} | {a[:, 0].mean():.0f} (min {a[:, 0].min():.0f}) | "
                   f"{a[:, 1].mean():.0f} (min {a[:, 1].min():.0f}) | {diff.mean():.0f} "
                   f"[{diff.mean() - half:.0f}, {diff.mean() + half:.0f}] |")
    return "\n".join(out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("settings", nargs="*", default=list(SETTINGS))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("confusing_regime.jsonl"))
    ap.add_argument("--summarize", action="store_true")
    a = ap.parse_args()
    if not a.summarize:
        run(a.settings, a.seeds, a.episodes, a.out)
    print(summarize(a.out))
