"""The pre-registered Hopper targets for mask learning (policy execution and expert query, each with refit).

Settings (robust BC everywhere, previous action appended unless said otherwise, full clean state):

* ``few``: plain Hopper-v5 with 2 demonstrations (:data:`deconf.il.regimes.FEW_DEMOS`), where the previous action
  confuses BC (measured in ``benchmarks/confusing_regime.py``);
* ``plain``: 25 demonstrations, where it is harmless.

Per training seed: BC with and without the previous action, then for each mode a graph-conditioned BC over the
groups state | previous action, the graph search, the conditioned policy at the chosen graph and a plain BC refit
on the chosen inputs; every policy is evaluated on the same episodes (reset seeds ``10_000 (seed + 1) + j``).
One JSON line per (setting, seed, row) is appended to ``--out``; ``--summarize`` prints the table and the targets.

Usage: ``python benchmarks/remedy_targets.py few --seeds 10 --out results/remedies/targets.jsonl``
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

SETTINGS = {"few": 2, "plain": 25}
#: budgets: policy execution 8 x 4 = 32 episodes; expert query 4 x 4 episodes and at most 2000 labels; plus the
#: paper profile's guard (policy: 2 x 8 episodes; expert: 2 x 1000 labels), which the rows inherit from it
MASK = {"iterations": 8, "episodes_per_iteration": 4, "eval_episodes": 0, "expert_labels": 2000}
EXPERT_MASK = {"iterations": 4, "episodes_per_iteration": 4}


def run(setting: str, seeds: list[int], out: Path, episodes: int, rows_wanted: list[str] | None = None,
        policy_iterations: int | None = None) -> None:
    import torch

    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.paper.cell import run_cell
    from deconf.il.paper.protocol import PROFILES, CellConfig
    from deconf.il.expert import load_expert

    torch.set_num_threads(1)
    expert = load_expert()
    demos = generate_demonstrations(expert, SETTINGS[setting], seed=0, progress=False)
    base = replace(PROFILES["paper"], demo_episodes=SETTINGS[setting], eval_episodes=episodes, check_samples=0,
                   bc={"robust": True}, mask_groups=True, refit=True, mask=replace(PROFILES["paper"].mask, **MASK))
    policy_mask = base.mask if policy_iterations is None else replace(base.mask, iterations=policy_iterations)
    rows = {
        "bc_prev": (CellConfig(drop_dims=(), deconfounder="none"), base),
        "bc_noprev": (CellConfig(drop_dims=(), deconfounder="none", prev_action=False), base),
        "mask_policy": (CellConfig(drop_dims=(), deconfounder="none", mask_learning=True),
                        replace(base, mask=policy_mask)),
        "mask_expert": (CellConfig(drop_dims=(), deconfounder="none", mask_learning=True, mask_mode="expert"),
                        replace(base, mask=replace(base.mask, **EXPERT_MASK))),
    }
    with out.open("a") as f:
        for seed in seeds:
            for name, (cell, prof) in rows.items():
                if rows_wanted and name not in rows_wanted:
                    continue
                t0 = time.perf_counter()
                res = run_cell(cell, demos, prof, seed=seed, expert=expert)
                rec = {"setting": setting, "seed": seed, "row": name, "returns": res.returns.tolist(),
                       "refit_returns": None if res.refit_returns is None else res.refit_returns.tolist(),
                       "mask": res.mask, "refit_mask": res.refit_mask, "inputs": res.input_names, "expert_queries": res.expert_queries,
                       "episodes_used": res.episodes_used, "seconds": time.perf_counter() - t0}
                f.write(json.dumps(rec) + "\n")
                f.flush()


def _ci(v: np.ndarray) -> tuple[float, float]:
    from scipy import stats

    if len(v) < 2:
        return float("nan"), float("nan")
    h = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return float(v.mean() - h), float(v.mean() + h)


def summarize(path: Path) -> str:
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    out = []
    for setting in sorted({r["setting"] for r in recs}):
        rs = [r for r in recs if r["setting"] == setting]
        seeds = sorted({r["seed"] for r in rs if r["row"] == "mask_expert"})
        get = {(r["row"], r["seed"]): r for r in rs}
        mean = lambda row, s, key="returns": float(np.mean(get[(row, s)][key]))  # noqa: E731
        seeds = [s for s in seeds if all((row, s) in get for row in ("bc_prev", "bc_noprev", "mask_policy"))]
        n_ep = len(get[("bc_prev", seeds[0])]["returns"]) if seeds else 0
        out += [f"### {setting}: {SETTINGS[setting]} demonstrations, {len(seeds)} training seeds x {n_ep} episodes", "",
                "| row | mean [95% t CI over seeds] | min seed | previous action dropped | paired diff vs BC without prev. [95% CI] | paired diff vs BC with it [95% CI] |",
                "|---|---|---:|---:|---|---|"]
        noprev = np.array([mean("bc_noprev", s) for s in seeds])
        prev = np.array([mean("bc_prev", s) for s in seeds])
        table = [("BC with the previous action", prev, None), ("BC without it", noprev, None)]
        for mode in ("policy", "expert"):
            row = f"mask_{mode}"
            dropped = sum(get[(row, s)]["mask"][-3:] == "000" for s in seeds)
            # the refit's graph (after the guard, when the run recorded it; else the search's)
            refit_dropped = sum(get[(row, s)].get("refit_mask", get[(row, s)]["mask"])[-3:] == "000" for s in seeds)
            table.append((f"mask learning ({mode}), conditioned policy", np.array([mean(row, s) for s in seeds]), dropped))
            table.append((f"mask learning ({mode}), refit", np.array([mean(row, s, "refit_returns") for s in seeds]),
                          refit_dropped))
        for label, v, dropped in table:
            lo, hi = _ci(v)
            dlo, dhi = _ci(v - noprev)
            plo, phi = _ci(v - prev)
            d = "" if dropped is None else f"{dropped}/{len(seeds)}"
            out.append(f"| {label} | {v.mean():.0f} [{lo:.0f}, {hi:.0f}] | {v.min():.0f} | {d} | "
                       f"{(v - noprev).mean():+.0f} [{dlo:+.0f}, {dhi:+.0f}] | "
                       f"{(v - prev).mean():+.0f} [{plo:+.0f}, {phi:+.0f}] |")
        q = [get[("mask_expert", s)]["expert_queries"] for s in seeds]
        e = [get[("mask_policy", s)]["episodes_used"] for s in seeds]
        out += ["", f"Budgets: policy execution {min(e)}-{max(e)} episodes; expert query {min(q)}-{max(q)} expert labels.", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("setting", nargs="?", choices=sorted(SETTINGS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("results/remedies/targets.jsonl"))
    ap.add_argument("--rows", nargs="*", help="only these rows (default: all)")
    ap.add_argument("--policy-iterations", type=int, help="policy-execution iterations of 4 episodes (default 8)")
    ap.add_argument("--summarize", action="store_true")
    a = ap.parse_args()
    if a.summarize:
        print(summarize(a.out))
        return
    run(a.setting, list(range(a.first_seed, a.first_seed + a.seeds)), a.out, a.episodes, a.rows, a.policy_iterations)


if __name__ == "__main__":
    main()
