"""The main job (``make demo`` / ``deconf demo``): the whole pipeline on Hopper-v5 with the bundled expert.

bundled expert -> demonstrations (cached Minari dataset) -> drop the 3rd state dim, append the previous
action -> fit a linear-Gaussian state-space model on the kept state's episodes (z_t = E[Z_t | x_{1:t}], filtered
online in the environment) -> robust BC without and with z, and the strongest combination measured: a
graph-conditioned BC over the groups kept state | previous action | z whose graph is chosen by expert query
(de Haan et al. 2019) -> a table of returns (mean and 95% interval over evaluation episodes) next to the expert
and the oracle (BC on the full clean observation), and a PNG of the mask-learning curve.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import EvalResult
from deconf.il.experiment import HOPPER_MODEL_KWARGS, PROFILES, CellConfig, Profile, run_cell
from deconf.il.expert import load_expert

#: the substitute of the demo: the exact sequence model (its EM takes seconds; the DMM takes minutes)
DEMO_MODEL, DEMO_K = "lgssm", 8
DEMO_CELLS = (
    CellConfig(deconfounder="expert"),
    CellConfig(deconfounder="oracle"),
    CellConfig(drop_dims=(2,), deconfounder="none"),
    CellConfig(drop_dims=(2,), deconfounder=DEMO_MODEL, latent_dim=DEMO_K),
    CellConfig(drop_dims=(2,), deconfounder=DEMO_MODEL, latent_dim=DEMO_K, mask_learning=True, mask_mode="expert"),
)
DEMO_LABELS = ("expert", "oracle BC (full state)", "BC", "BC + z", "BC + z + graph (expert query)")


def run_demo(
    profile: str | Profile = "demo",
    *,
    seed: int = 0,
    out_dir: str | Path = "demo-output",
    root: str | Path | None = None,
    progress: bool = True,
    echo: Any = print,
) -> dict[str, Any]:
    """Run the demo pipeline and print its table; returns the table rows and file paths.

    Parameters
    ----------
    profile : str or Profile
        "demo" (default, about 3 min on 2 cores) or "smoke" (seconds; for tests).
    seed : int
        Seeds every stochastic step.
    out_dir : path
        Where the PNG and a markdown copy of the table go.
    root : path, optional
        Minari dataset root (default ``~/.cache/deconf/datasets``).
    """
    import deconf

    prof = PROFILES[profile] if isinstance(profile, str) else profile
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    expert = load_expert()
    echo(f"[1/4] demonstrations: {prof.demo_episodes} expert episodes on Hopper-v5 (cached after the first run)")
    demos = generate_demonstrations(expert, prof.demo_episodes, seed=seed, root=root, progress=progress,
                                    max_episode_steps=prof.max_episode_steps)
    echo(f"      {len(demos)} transitions, expert demonstration return {demos.episode_returns.mean():.0f}")
    drop = DEMO_CELLS[2].drop_dims
    echo(f"[2/4] drop state dim {drop} (the paper's '3rd', thigh angle) and append the previous action;"
         f" fit {DEMO_MODEL.upper()} (k={DEMO_K}) on the kept state's episodes and check it")
    x = demos.states(drop)
    kwargs = {**HOPPER_MODEL_KWARGS[DEMO_MODEL], **prof.model_kwargs.get(DEMO_MODEL, {})}
    sub = deconf.substitute(x, DEMO_MODEL, DEMO_K, episode_starts=demos.episode_starts, seed=seed,
                            check_kwargs={"num_samples": max(prof.check_samples, 20)}, **kwargs)
    chk = sub.check
    echo(f"      held-out predictive check: p-value {chk.pvalue:.3f}, per-row calibration KS {chk.calibration:.3f}"
         f" (p={chk.calibration_pvalue:.2g}), held-out log-lik/entry {chk.heldout_loglik:.3f}")
    if chk.calibration_pvalue < 0.05:
        echo(f"      calibration rejected at 0.05: the linear model misses structure of Hopper's (nonlinear)"
             " dynamics; z_t still carries part of the dropped dim (R2 below)")
    echo("[3/4] robust BC (tanh output, AdamW, 3-member ensemble) with and without z, and the graph search")
    rows = []
    curve = None
    for cell, label in zip(DEMO_CELLS, DEMO_LABELS):
        # the substitute cells reuse the substitution fitted and checked above instead of refitting it
        res = run_cell(cell, demos, prof, seed=seed, expert=expert, progress=progress,
                       substitution=sub if cell.deconfounder == DEMO_MODEL else None)
        ev = EvalResult.from_returns(res.returns, np.zeros(len(res.returns)), res.episode_seeds)
        rows.append({"config": label, "mean": ev.mean, "ci_low": ev.ci_low, "ci_high": ev.ci_high,
                     "episodes": len(res.returns), "mask": res.mask, "inputs": res.input_names,
                     "r2": res.r2_xz, "r2_x": res.r2_x, "queries": res.expert_queries})
        if cell.mask_learning:
            curve = res.curve
        echo(f"      {label:30s} {ev.mean:8.1f}  [{ev.ci_low:7.1f}, {ev.ci_high:7.1f}]  ({res.seconds:.0f} s)")
        if res.refit_returns is not None:  # a plain robust BC on exactly the chosen inputs
            ev = EvalResult.from_returns(res.refit_returns, np.zeros(len(res.refit_returns)), res.episode_seeds)
            rows.append({**rows[-1], "config": label + ", refit", "mean": ev.mean, "ci_low": ev.ci_low,
                         "ci_high": ev.ci_high})
            echo(f"      {label + ', refit':30s} {ev.mean:8.1f}  [{ev.ci_low:7.1f}, {ev.ci_high:7.1f}]")
    table = _table(rows, prof, seed)
    echo("[4/4] results\n" + table)
    (out / "demo_results.md").write_text(table + "\n")
    png = _plot_curve(curve, out / "mask_learning.png", prof)
    echo(f"table: {out / 'demo_results.md'}\nmask-learning curve: {png}")
    return {"rows": rows, "check": chk.to_dict(), "png": str(png), "table": table}


def _table(rows: list[dict[str, Any]], prof: Profile, seed: int) -> str:
    lines = [
        f"Hopper-v5, 3rd state dim dropped, previous action appended (the expert and the oracle see the full state); "
        f"seed {seed}, {prof.eval_episodes} evaluation episodes per row, mean and 95% t-interval over episodes. "
        "R2: held-out R2 of the dropped dim from [x, z] (x alone: "
        f"{next((r['r2_x'] for r in rows if np.isfinite(r['r2_x'])), float('nan')):.2f}).",
        "",
        "| configuration | return | 95% interval | R2 | graph (kept inputs) | expert labels |",
        "|---|---:|---|---:|---|---:|",
    ]
    for r in rows:
        graph = ""
        if r["mask"]:
            names = r["inputs"].split(",")
            kept = [n for n, b in zip(names, r["mask"]) if b == "1"]
            graph = _groups(kept) or "(none)"
        r2 = f"{r['r2']:.2f}" if np.isfinite(r["r2"]) else ""
        q = str(r["queries"]) if r["queries"] else ""
        lines.append(f"| {r['config']} | {r['mean']:.1f} | [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {r2} | {graph} | {q} |")
    return "\n".join(lines)


def _groups(kept: list[str]) -> str:
    """Kept input names by group: ``x0..x10 (10), a_prev (3), z (8)`` -> ``state, z``."""
    parts = [("state", "x"), ("previous action", "a_prev"), ("z", "z")]
    return ", ".join(name for name, prefix in parts if any(k.startswith(prefix) for k in kept))


def _plot_curve(curve: np.ndarray | None, path: Path, prof: Profile) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    if curve is not None:
        ax.plot(np.arange(1, len(curve) + 1), curve, marker="o", label=f"{DEMO_MODEL.upper()} z (k={DEMO_K}) + mask, expert query")
    ax.set_xlabel("mask-learning iteration")
    ax.set_ylabel(f"return of current mask ({prof.mask.eval_episodes} ep.)")
    ax.set_title("Graph search, Hopper-v5, 3rd dim dropped")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
