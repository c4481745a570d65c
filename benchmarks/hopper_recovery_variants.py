"""Why sequence models miss a one-line integrator, and which variant finds it: one JSON line per fit.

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
    "integrators26": ("lgssm", dict(latent_dim=26, inputs="integrators"),
                      'inputs="integrators": 16 plain states + 10 integrators kept fixed'),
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
        if getattr(model, "B_", None) is not None:  # the state's own dynamics are A + B C (x_{t-1} ~ C z_{t-1})
            row["max_abs_eig_A_plus_BC"] = float(np.abs(np.linalg.eigvals(model.A_ + model.B_ @ model.C_)).max())
        if params.get("inputs") == "integrators":  # the integrators' learned noise sd per step, in standardized
            k1 = model.latent_dim - x.shape[1]  # units of the integrated column (the integrator adds 0.01 x_std)
            row["max_integrator_noise_per_step"] = float((np.sqrt(np.diag(model.Q_)[k1:]) / 0.01).max())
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


def var_gain_rows(drop_name: str, demos: Any, lags: tuple[int, ...] = (1, 2, 5, 20)) -> list[dict[str, Any]]:
    """How much the likelihood can reward the hidden angle: held-out Gaussian log-likelihood per row of a
    least-squares VAR(L) of the kept dims (x_t on x_{t-1..t-L}), and its gain when the true hidden angle at t-1,
    or the integrals (from reset) of all six observed velocity columns at t-1, are added as regressors."""
    from deconf.il.physics_control import velocity_integral

    drop = DROPS[drop_name]
    x, y = demos.states(drop), demos.dropped_states(drop)
    starts, train = demos.episode_starts, demos.episode_ids < TRAIN_EPISODES
    time_index = np.arange(len(x)) - np.repeat(np.flatnonzero(starts), np.diff(np.append(np.flatnonzero(starts), len(x))))
    vel = [j for j in range(x.shape[1]) if x.shape[1] - j <= 6]  # the last six kept columns are the velocities

    def lag(a: np.ndarray, k: int) -> np.ndarray:
        out = np.zeros_like(a)
        out[k:] = a[:-k]
        return out

    integrals = lag(velocity_integral(x, vel, episode_starts=starts), 1)
    rows = []
    for L in lags:
        ok = time_index >= L
        tr, te = ok & train, ok & ~train
        base = np.concatenate([lag(x, j) for j in range(1, L + 1)], 1)

        def loglik(features: np.ndarray) -> float:
            a = np.c_[features, np.ones(len(features))]
            coef, *_ = np.linalg.lstsq(a[tr], x[tr], rcond=None)
            resid = x[te] - a[te] @ coef
            return float(-0.5 * np.linalg.slogdet(np.cov(resid.T))[1] - 0.5 * x.shape[1] * (1 + np.log(2 * np.pi)))

        ll = loglik(base)
        rows.append(dict(variant=f"diag VAR({L})", drop=drop_name, seed=None, r2=None, heldout_ll=ll,
                         gain_true_angle=loglik(np.c_[base, lag(y, 1)]) - ll,
                         gain_velocity_integrals=loglik(np.c_[base, integrals]) - ll))  # fmt: skip
    return rows


def load_rows(path: Path = JSONL) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table of RECOVERY.md from the rows of the jsonl file."""
    lines = [
        "# Hopper: which sequence model carries the hidden angle",
        "",
        "Generated by `benchmarks/hopper_recovery_variants.py` from `recovery_variants.jsonl`; do not edit by hand.",
        f"Bundled expert, 25 demonstrations; models fitted on the kept dims of episodes 0-{TRAIN_EPISODES - 1};"
        f" R^2 of the hidden dim from a linear readout of [x_t, z_t] (z_t filtered) fitted on those episodes and"
        f" scored on episodes {TRAIN_EPISODES}-24; held-out log-likelihood per row (one-step predictive, exact) on"
        f" episodes {TRAIN_EPISODES}-24. The physics control is the trapezoid integral of the hidden dim's own"
        " velocity column: a control that knows the physics, not a method.",
        "",
        "| variant | what | drop | seed | R^2 hidden dim | held-out loglik / row | EM iters | max abs eig A (inputs: A + BC)"
        " | min r / var | fit s (wall / CPU) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    diag = [r for r in rows if r["variant"].startswith("diag")]
    rows = [r for r in rows if not r["variant"].startswith("diag")]
    order = {n: i for i, n in enumerate(["x_t alone", "physics control", *VARIANTS])}
    rows = sorted(rows, key=lambda r: (r["drop"], order.get(r["variant"], 99), r["seed"] if r["seed"] is not None else -1))
    for r in rows:
        what = VARIANTS[r["variant"]][2] if r["variant"] in VARIANTS else ("control: knows the physics" if r["variant"] == "physics control" else "")
        drop = f"{r['drop']} {DROPS[r['drop']]}"
        fmt = lambda key, spec: format(r[key], spec) if r.get(key) is not None else ""  # noqa: E731
        fit = f"{r['fit_s']:.0f} / {r['cpu_s']:.0f}" if r.get("fit_s") is not None else ""
        if r.get("params", {}).get("inputs"):  # A alone is not the state's dynamics there
            r = {**r, "max_abs_eig_A": r.get("max_abs_eig_A_plus_BC")}
        seed = "" if r["seed"] is None else str(r["seed"])
        lines.append(
            f"| {r['variant']} | {what} | {drop} | {seed} | {' / '.join(f'{v:.4f}' for v in r['r2'])} |"
            f" {fmt('heldout_ll', '.3f')} | {fmt('n_iter', 'd')} | {fmt('max_abs_eig_A', '.5f')} |"
            f" {fmt('min_r_over_var', '.1e')} | {fit} |"
        )
    if diag:
        lines += [
            "",
            "## What the likelihood can pay for the hidden angle",
            "",
            "Least-squares VAR(L) of the kept dims fitted on the training episodes; held-out Gaussian log-likelihood"
            " per row (residual covariance of the held-out rows) and its gain, in nats per row, when the true hidden"
            " angle at t-1 or the integrals of all six observed velocity columns at t-1 are added as regressors.",
            "",
            "| drop | model | held-out loglik / row | + true hidden angle | + integrals of all velocity columns |",
            "|---|---|---:|---:|---:|",
        ]
        for r in sorted(diag, key=lambda r: (r["drop"], int(r["variant"][9:-1]))):
            lines.append(f"| {r['drop']} {DROPS[r['drop']]} | {r['variant'][5:]} | {r['heldout_ll']:.3f} |"
                         f" +{r['gain_true_angle']:.4f} | +{r['gain_velocity_integrals']:.4f} |")  # fmt: skip
    lines += ["", NOTES]
    return "\n".join(lines) + "\n"


#: fixed text of RECOVERY.md (what the rows above show; the scratch measurements named as such)
NOTES = """## Reading the rows

- The LGSSM fits are deterministic: the subspace start uses the seed only for directions beyond the rank of its
  windows, which these k do not reach, so seeds 0 and 1 give the same fit bit for bit (the lagged26 2nd-dim rows
  and all four integrators26 rows).
- `inputs="lagged"` (`LinearGaussianSSM(26, inputs="lagged")`: 16 plain states + one unit-root integrator per
  observed column) carries the torso angle (R^2 0.989 >= the 0.97 target) and most of the thigh angle (0.960 < 0.99),
  against 0.84 / 0.68 for the default LGSSM(16) and 0.85 / 0.83 for a plain LGSSM(26) of the same state size.
- `inputs="integrators"` (`LinearGaussianSSM(26, inputs="integrators")`: the same start and plain stage, but in
  the input-driven stage the integrators' rows of A stay [0, I] and their rows of B, b those of the start, 0.01
  per standardized unit of each column, every column alike, so the model is still not told which column is
  whose velocity; Q is block-diagonal between the 16 plain states and the 10 integrators; EM learns the plain
  rows of A, B, b, both blocks of Q, C, d, r, m0, V0) meets both targets: R^2 0.9958 torso / 0.9989 thigh, the
  physics control's 0.9960 / 0.9989 to three decimals, on seeds 0 and 1. Its M-step is exact: with Q
  block-diagonal the transition's expected log-likelihood is a sum over the two blocks, the plain rows are the
  usual regression on [z_{t-1}, x_{t-1}, 1] and the integrators' Q block is the mean smoothed second moment of
  their residual s_t - s_{t-1} - B_s x_{t-1} - b_s, so EM's log-likelihood never decreases (the tests check it
  to rounding). Block-diagonal rather than full Q: the start's Q is block-diagonal, a cross-covariance would let
  the plain states load on the integrators' innovations (another route for the likelihood to repurpose them),
  and its M-step would regress on an innovation of variance ~1e-8. The integrators' learned noise stays small
  (largest sd per step 0.055 / 0.043 standardized units of the column, from 0.01 at the start; the field
  max_integrator_noise_per_step of the seed-1 rows); its input-driven stage, like lagged26's, stopped at max_iter.
- The likelihood does not prefer the models that recover more. Held-out log-likelihood per row (torso / thigh):
  plain LGSSM(26) 29.63 / 29.77 (it even stopped at max_iter) > lagged26 29.32 / 29.53 > integrators26
  29.27 / 29.42 > default LGSSM(16) 28.68 / 28.73. A ranking by held-out log-likelihood (`compare`, the held-out
  check) therefore puts integrators26 above the default LGSSM(16) but below lagged26 and the plain LGSSM(26):
  the reverse of their recovery at equal state size. Why: the VAR table shows the hidden angle is worth only
  +0.03-0.04 nats per row once a few lags are known, while more lags are worth far more (VAR(2) -> VAR(20):
  +1.4); a plain state spends its dimensions on short-lag dynamics, the integrators spend ten of them on
  integrals of which one or two matter, and lagged26's EM gains its 0.05 / 0.10 nats per row over
  integrators26 by leaking the integrators into such uses. Selecting by likelihood cannot find the integrator
  here; it has to be kept by structure.
- Scratch measurements of this session (not rerun by this script): continuing EM from the start of lagged26
  (the plain fit + integrators, likelihood unchanged) the thigh angle's R^2 fell 0.999 -> 0.997 -> 0.985 -> 0.980
  after 0 / 40 / 110 / 140 iterations while the held-out log-likelihood rose 28.73 -> 29.17 -> 29.32 -> 29.36:
  EM leaks the integrator away because the likelihood pays more for other uses of that state. An EM started
  from states that include the true hidden angle (CVA states + the angle, a diagnostic that knows the answer) lost
  it too (R^2 0.86 torso / 0.90 thigh after 300 iterations). In the default LGSSM(16) the true hidden angle at
  t-1 explains 0-1.1% of the one-step innovations' variance per column (+0.005 / +0.011 nats per row), and EM
  drives every r_j to 1e-8..1e-3 of var(x_j): z_t copies x_t, so k - p states are left for memory.
"""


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
        for row in fixed_rows(drop_name, demos) + var_gain_rows(drop_name, demos):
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
