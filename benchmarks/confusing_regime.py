"""Where does the previous action confuse BC on Hopper-v5? Paired BC with vs without it.

For each setting, robust BC is trained with and without the previous action for training seeds 0..S-1 and
evaluated on the same E episodes (reset seeds 10_000..), so the per-seed difference ``without - with`` is
paired; the table gives its mean and a 95% t interval over seeds. The expert always acts on the full clean
state (its policy is a function of the state alone), so the previous action is a nuisance input, never a cause.

Two families of settings:

* :data:`SETTINGS` -- plain Hopper-v5 with dims dropped and few demonstrations (the first probes: the
  previous action is harmless or helps, e.g. velocities removed with 5 demos: 109 without vs 133 with it);
* :data:`REGIMES` -- :class:`deconf.il.regimes.Regime` settings: the expert's action held for ``repeat``
  steps at a higher control frequency (``frame_skip``), observation noise, dropped dims. Each row also has
  the expert's return on the same evaluation episodes and, when the regime hides or corrupts the state, an
  oracle BC (full clean state, no previous action) per seed.

Measured (robust BC, 20 seeds x 10 episodes, see :mod:`deconf.il.regimes`): plain Hopper-v5 with 2 demos,
without 3023 vs with 2166, paired 857 [277, 1437] (27% of the expert's 3188); frame_skip 1 with the expert's
action held 4 steps and 2 demos, 9271 vs 7132, 2139 [-906, 5183] (16/20 seeds positive). Screens (3 seeds x 5
episodes): held action with 5 demos -3% (1 seed); observation noise 0.5 x state std with 5 demos: both fail
(437 vs 340, oracle 3132); held action at frame_skip 2 with noise 0.5: both fail (369 vs 276, oracle 832).

Usage: ``python benchmarks/confusing_regime.py [--seeds 5] [--episodes 10] [--out FILE] [setting ...]``
(settings: keys of :data:`SETTINGS` or :data:`REGIMES`); ``--plain`` uses the plain BC recipe instead of the
robust one; ``--summarize`` prints the table of a results file.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from deconf.il.regimes import Regime

VELOCITIES = tuple(range(5, 11))  # Hopper-v5 observation: 5 positions (0..4), 6 velocities (5..10)
#: name -> (dropped dims, demonstration episodes)
SETTINGS: dict[str, tuple[tuple[int, ...], int]] = {
    "velocities removed, 25 demos": (VELOCITIES, 25),
    "velocities removed, 5 demos": (VELOCITIES, 5),
    "full state, 5 demos": ((), 5),
    "3rd dim dropped, 25 demos": ((2,), 25),
}
#: name -> (regime, demonstration episodes). The bundled expert works at frame_skip 1-2 when its action is held
#: to its training rate (frame_skip 4): returns scale with the number of steps (1000 * 4 / frame_skip).
FS1_R4 = Regime(frame_skip=1, repeat=4, max_episode_steps=4000)
FS2_R2 = Regime(frame_skip=2, repeat=2, max_episode_steps=2000)
FS2 = Regime(frame_skip=2, max_episode_steps=2000)
REGIMES: dict[str, tuple[Regime, int]] = {
    "plain Hopper-v5, 2 demos": (Regime(), 2),
    "fs1 r4, 5 demos": (FS1_R4, 5),
    "fs1 r4 learner-repeat, 5 demos": (Regime(frame_skip=1, repeat=4, max_episode_steps=4000, learner_repeat=True), 5),
    "fs1 r4 learner-repeat, 2 demos": (Regime(frame_skip=1, repeat=4, max_episode_steps=4000, learner_repeat=True), 2),
    "fs1 r4, 2 demos": (FS1_R4, 2),
    "fs2 r2, 5 demos": (FS2_R2, 5),
    "fs2 (no repeat), 5 demos": (FS2, 5),
    "noise 0.3, 5 demos": (Regime(noise=0.3), 5),
    "noise 0.3, 25 demos": (Regime(noise=0.3), 25),
    "fs1 r4, 3rd dropped, 5 demos": (Regime(frame_skip=1, repeat=4, max_episode_steps=4000, drop_dims=(2,)), 5),
    "fs1 r4, noise 0.2, 5 demos": (Regime(frame_skip=1, repeat=4, max_episode_steps=4000, noise=0.2), 5),
    "fs1 r4, noise 0.5, 5 demos": (Regime(frame_skip=1, repeat=4, max_episode_steps=4000, noise=0.5), 5),
    "noise 0.5, 5 demos": (Regime(noise=0.5), 5),
    "noise 1.0, 5 demos": (Regime(noise=1.0), 5),
    "fs2, noise 0.5, 5 demos": (Regime(frame_skip=2, max_episode_steps=2000, noise=0.5), 5),
    "fs2 r2, noise 0.5, 5 demos": (Regime(frame_skip=2, repeat=2, max_episode_steps=2000, noise=0.5), 5),
}
EVAL_SEED = 10_000


def _train(inputs, actions, seed, epochs, robust):
    from deconf.il.bc import train_bc

    return train_bc(inputs, actions, epochs=epochs, seed=seed, robust=robust, progress=False)


def run(names: list[str], seeds: int, episodes: int, out: Path, epochs: int = 50, robust: bool = True,
        seed0: int = 0) -> None:
    import torch

    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import load_expert
    from deconf.il.regimes import expert_returns, generate_regime_demonstrations

    torch.set_num_threads(1)
    expert = load_expert()
    recipe = "robust" if robust else "plain"
    with out.open("a") as f:
        for name in names:
            if name in SETTINGS:
                drop, n_demo = SETTINGS[name]
                demos = generate_demonstrations(expert, n_demo, seed=0, progress=False)
                for s in range(seed0, seed0 + seeds):
                    row = {"setting": name, "seed": s, "recipe": recipe}
                    for prev in (False, True):
                        pol = _train(demos.inputs(drop, prev_action=prev), demos.actions, s, epochs, robust)
                        res = evaluate(pol, lambda: make_env(drop_dims=drop, prev_action=prev), episodes,
                                       seed=EVAL_SEED)
                        row["with_prev" if prev else "without_prev"] = res.returns.tolist()
                    f.write(json.dumps(row) + "\n")
                    f.flush()
                continue
            regime, n_demo = REGIMES[name]
            demos = generate_regime_demonstrations(expert, regime, n_demo, seed=0)
            f.write(json.dumps({"setting": name, "expert": expert_returns(expert, regime, episodes,
                                                                           seed=EVAL_SEED).tolist(),
                                "demo_returns": demos.episode_returns.tolist(),
                                "frac_repeated": float(np.mean(np.all(demos.actions == demos.prev_actions, 1)))})
                    + "\n")
            f.flush()
            needs_oracle = regime.noise > 0 or bool(regime.drop_dims)
            clean = generate_regime_demonstrations(expert, regime, n_demo, seed=0, clean=True) if needs_oracle else None
            for s in range(seed0, seed0 + seeds):
                row = {"setting": name, "seed": s, "recipe": recipe}
                t0 = time.time()
                for prev in (False, True):
                    pol = _train(demos.inputs(prev_action=prev), demos.actions, s, epochs, robust)
                    res = evaluate(pol, lambda: regime.make_env(prev_action=prev), episodes, seed=EVAL_SEED)
                    row["with_prev" if prev else "without_prev"] = res.returns.tolist()
                if clean is not None:
                    pol = _train(clean.inputs(()), clean.actions, s, epochs, robust)
                    row["oracle"] = evaluate(pol, lambda: regime.oracle().make_env(), episodes,
                                             seed=EVAL_SEED).returns.tolist()
                row["seconds"] = time.time() - t0
                f.write(json.dumps(row) + "\n")
                f.flush()


def summarize(path: str | Path) -> str:
    """Markdown table: per setting and recipe, expert, oracle, BC without / with the previous action, paired diff."""
    from scipy import stats

    rows: dict[tuple[str, str], list] = {}
    expert: dict[str, float] = {}
    oracle: dict[tuple[str, str], list] = {}
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        if "expert" in r:
            expert[r["setting"]] = float(np.mean(r["expert"]))
            continue
        key = (r["setting"], r.get("recipe", "robust"))
        rows.setdefault(key, []).append((np.mean(r["without_prev"]), np.mean(r["with_prev"]),
                                         len(r["without_prev"])))
        if "oracle" in r:
            oracle.setdefault(key, []).append(np.mean(r["oracle"]))
    out = ["| setting | BC | seeds x episodes | expert | oracle BC | BC without prev. action | "
           "BC with prev. action | without − with [95% t CI] | [95% bootstrap CI] | seeds with diff > 0 | "
           "gap / expert |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (name, recipe), v in rows.items():
        a = np.asarray(v)
        diff = a[:, 0] - a[:, 1]
        half = stats.t.ppf(0.975, len(a) - 1) * diff.std(ddof=1) / np.sqrt(len(a)) if len(a) > 1 else np.nan
        boot = np.random.default_rng(0).choice(diff, (10_000, len(diff))).mean(1)
        lo, hi = np.percentile(boot, [2.5, 97.5])
        ex = expert.get(name)
        orc = oracle.get((name, recipe))
        out.append(f"| {name} | {recipe} | {len(a)} x {int(a[0, 2])} | {'' if ex is None else f'{ex:.0f}'} | "
                   f"{'' if orc is None else f'{np.mean(orc):.0f} (min {np.min(orc):.0f})'} | "
                   f"{a[:, 0].mean():.0f} (min {a[:, 0].min():.0f}) | "
                   f"{a[:, 1].mean():.0f} (min {a[:, 1].min():.0f}) | {diff.mean():.0f} "
                   f"[{diff.mean() - half:.0f}, {diff.mean() + half:.0f}] | [{lo:.0f}, {hi:.0f}] | "
                   f"{int(np.sum(diff > 0))}/{len(diff)} | "
                   f"{'' if ex is None else f'{diff.mean() / ex:.0%}'} |")
    return "\n".join(out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("settings", nargs="*", default=list(SETTINGS))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=50)
    ap.add_argument("--plain", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("confusing_regime.jsonl"))
    ap.add_argument("--summarize", action="store_true")
    a = ap.parse_args()
    if not a.summarize:
        run(a.settings, a.seeds, a.episodes, a.out, epochs=a.epochs, robust=not a.plain, seed0=a.seed0)
    print(summarize(a.out))
