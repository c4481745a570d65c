"""Why sequence models miss a one-line integrator, and which variant finds it (issue 31): one JSON line per fit.

On the bundled expert's 25 Hopper-v5 demonstrations, with the torso angle (``2nd``, drop (1,)) or the thigh angle
(``3rd``, drop (2,)) hidden, each variant is fitted on the kept dims of the first 20 episodes; z_t is its filtered
mean on all 25. Reported per fit: the held-out R^2 of each hidden dim from a least-squares readout of [x_t, z_t]
fitted on episodes 0-19 and scored on 20-24 (the rule of :func:`deconf.il.evaluate.heldout_r2`), the held-out
log-likelihood per row of episodes 20-24 (``score_samples``: one-step predictive, exact for the LGSSM), fit wall and
CPU seconds, EM iterations, the largest |eigenvalue| of A and the smallest r_j / var(x_j). Two rows need no fit:
``x_t alone`` and the **physics control** (:mod:`deconf.il.physics_control`: the trapezoid integral of the hidden
dim's own velocity column, a control that knows the physics).

Variants (``--variants``; default: all): see :data:`VARIANTS`. ``cva_lags20`` is a diagnostic: it sets the subspace
start's window length (the module constant ``_INIT_LAGS``) to 20 for that fit only.

    python benchmarks/hopper_recovery_variants.py                       # everything, resumable
    python benchmarks/hopper_recovery_variants.py --variants lgssm16 lagged26 --seeds 0 1
    python benchmarks/hopper_recovery_variants.py --table               # only rewrite RECOVERY.md

Resumable: a (variant, drop, seed) already in ``results/sequence/recovery_variants.jsonl`` is skipped; each result
is appended when its fit finishes; ``results/sequence/RECOVERY.md`` is rewritten from the file after each one.
Runs on one torch thread; on a shared machine the wall time is inflated, the CPU time much less.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

OUT = Path(__file__).resolve().parents[1] / "results" / "sequence"
JSONL = OUT / "recovery_variants.jsonl"
TABLE = OUT / "RECOVERY.md"
DROPS = {"2nd": (1,), "3rd": (2,)}
TRAIN_EPISODES = 20

#: name -> (model registry name, hyperparameters, what it tests)
VARIANTS: dict[str, tuple[str, dict[str, Any], str]] = {
    "lgssm4": ("lgssm", dict(latent_dim=4), "default LGSSM"),
    "lgssm16": ("lgssm", dict(latent_dim=16), "default LGSSM"),
    "lgssm26": ("lgssm", dict(latent_dim=26), "default LGSSM, the state size of lagged26"),
    "lgssm32": ("lgssm", dict(latent_dim=32), "default LGSSM, more states"),
    "cva_lags20": ("lgssm", dict(latent_dim=16), "default LGSSM, subspace start over 20-step windows (diagnostic)"),
    "lagged14": ("lgssm", dict(latent_dim=14, inputs="lagged"), 'inputs="lagged": 4 plain states + 10 integrators'),
    "lagged26": ("lgssm", dict(latent_dim=26, inputs="lagged"), 'inputs="lagged": 16 plain states + 10 integrators'),
}


def demonstrations() -> Any:
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.expert import load_expert

    return generate_demonstrations(load_expert(), 25, seed=0, progress=False)


def readout_r2(features: np.ndarray, target: np.ndarray, train: np.ndarray) -> list[float]:
    """Per-column R^2 on the held-out rows of a least-squares fit (with intercept) on the training rows."""
    a = np.c_[features, np.ones(len(features))]
    coef, *_ = np.linalg.lstsq(a[train], target[train], rcond=None)
    resid = target[~train] - a[~train] @ coef
    return (1 - (resid**2).sum(0) / ((target[~train] - target[~train].mean(0)) ** 2).sum(0)).tolist()


def run_variant(name: str, drop: tuple[int, ...], seed: int, demos: Any) -> dict[str, Any]:
    from deconf.models import MODELS
    import deconf.models.lgssm as lgssm_module

    x, y = demos.states(drop), demos.dropped_states(drop)
    starts, train = demos.episode_starts, demos.episode_ids < TRAIN_EPISODES
    kind, params, _ = VARIANTS[name]
    model = MODELS[kind](**params, progress=False)
    saved = lgssm_module._INIT_LAGS
    if name == "cva_lags20":
        lgssm_module._INIT_LAGS = 20
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        model.fit(x[train], episode_starts=starts[train], seed=seed)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        lgssm_module._INIT_LAGS = saved
    z = model.posterior_mean(x, episode_starts=starts)
    ll = model.score_samples(x[~train], episode_starts=starts[~train])
    row: dict[str, Any] = dict(
        variant=name, model=kind, params=params, seed=seed,
        r2=readout_r2(np.c_[x, z], y, train), heldout_ll=float(ll.mean()), fit_s=wall, cpu_s=cpu,
    )  # fmt: skip
    if hasattr(model, "A_"):
        row.update(
            n_iter=int(model.n_iter_),
            max_abs_eig_A=float(np.abs(np.linalg.eigvals(model.A_)).max()),
            min_r_over_var=float((model.r_ / x[train].var(0)).min()),
        )
    return row


def fixed_rows(drop_name: str, demos: Any) -> list[dict[str, Any]]:
    """The rows without a fit: x_t alone and the physics control."""
    from deconf.il.physics_control import velocity_columns, velocity_integral

    drop = DROPS[drop_name]
    x, y = demos.states(drop), demos.dropped_states(drop)
    starts, train = demos.episode_starts, demos.episode_ids < TRAIN_EPISODES
    z = velocity_integral(x, velocity_columns("hopper", drop), episode_starts=starts, dt=0.008)
    return [
        dict(variant="x_t alone", drop=drop_name, seed=None, r2=readout_r2(x, y, train)),
        dict(variant="physics control", drop=drop_name, seed=None, r2=readout_r2(np.c_[x, z], y, train)),
    ]


def load_rows(path: Path = JSONL) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table of RECOVERY.md from the rows of the jsonl file."""
    lines = [
        "# Hopper: which sequence model carries the hidden angle (issue 31)",
        "",
        "Generated by `benchmarks/hopper_recovery_variants.py` from `recovery_variants.jsonl`; do not edit by hand.",
        f"Bundled expert, 25 demonstrations; models fitted on the kept dims of episodes 0-{TRAIN_EPISODES - 1};"
        f" R^2 of the hidden dim from a linear readout of [x_t, z_t] (z_t filtered) fitted on those episodes and"
        f" scored on episodes {TRAIN_EPISODES}-24; held-out log-likelihood per row (one-step predictive, exact) on"
        f" episodes {TRAIN_EPISODES}-24. The physics control is the trapezoid integral of the hidden dim's own"
        " velocity column: a control that knows the physics, not a method.",
        "",
        "| variant | what | drop | seed | R^2 hidden dim | held-out loglik / row | EM iters | max abs eig A"
        " | min r / var | fit s (wall / CPU) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    order = {n: i for i, n in enumerate(["x_t alone", "physics control", *VARIANTS])}
    rows = sorted(rows, key=lambda r: (r["drop"], order.get(r["variant"], 99), r["seed"] if r["seed"] is not None else -1))
    for r in rows:
        what = VARIANTS[r["variant"]][2] if r["variant"] in VARIANTS else ("control: knows the physics" if r["variant"] == "physics control" else "")
        drop = f"{r['drop']} {DROPS[r['drop']]}"
        fmt = lambda key, spec: format(r[key], spec) if r.get(key) is not None else ""  # noqa: E731
        fit = f"{r['fit_s']:.0f} / {r['cpu_s']:.0f}" if r.get("fit_s") is not None else ""
        seed = "" if r["seed"] is None else str(r["seed"])
        lines.append(
            f"| {r['variant']} | {what} | {drop} | {seed} | {' / '.join(f'{v:.4f}' for v in r['r2'])} |"
            f" {fmt('heldout_ll', '.3f')} | {fmt('n_iter', 'd')} | {fmt('max_abs_eig_A', '.5f')} |"
            f" {fmt('min_r_over_var', '.1e')} | {fit} |"
        )
    return "\n".join(lines) + "\n"


def write_table() -> None:
    TABLE.write_text(markdown(load_rows()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--drops", nargs="+", default=list(DROPS), choices=list(DROPS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--table", action="store_true", help="only rewrite RECOVERY.md from the jsonl file")
    args = ap.parse_args()
    if args.table:
        write_table()
        return
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    demos = demonstrations()
    done = {(r["variant"], r["drop"], r["seed"]) for r in load_rows()}
    def append(row: dict[str, Any]) -> None:
        with JSONL.open("a") as f:
            f.write(json.dumps(row) + "\n")

    for drop_name in args.drops:
        for row in fixed_rows(drop_name, demos):
            if (row["variant"], drop_name, None) not in done:
                append(row)
        for name in args.variants:
            for seed in args.seeds:
                if (name, drop_name, seed) in done:
                    continue
                row = {"drop": drop_name, **run_variant(name, DROPS[drop_name], seed, demos)}
                append(row)
                print(json.dumps(row), flush=True)
                write_table()
    write_table()


if __name__ == "__main__":
    main()
