"""The main job (``make demo`` / ``deconf demo``): the whole pipeline on Hopper-v5 with the bundled expert.

bundled expert -> demonstrations (cached Minari dataset) -> drop the 3rd state dim, append the previous
action -> fit a linear-Gaussian state-space model on the kept state's episodes (z_t = E[Z_t | x_{1:t}], filtered
online in the environment; k=8) -> robust BC without and with z, and the strongest combination the experiments
measured with the 3rd dim dropped (results/v2, 10 seeds): a graph-conditioned BC over the groups kept
state | previous action, trained on random group masks, whose graph is chosen by expert query (de Haan et al. 2019), with a plain BC
refitted on the chosen inputs and the guard (the refit is kept only if its imitation loss on 1000 expert-labeled
states it visits beats the refit on all inputs, i.e. plain BC) -> a table of returns (mean and 95% interval over evaluation episodes) next to the
expert and the oracle (BC on the full clean observation), and a PNG of the mask-learning curve.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import EvalResult
from deconf.il.expert import load_expert
from deconf.il.paper.cell import run_cell
from deconf.il.paper.protocol import PROFILES, CellConfig, Profile
from deconf.il.paper.report import demo_table, plot_mask_curve, save_figure

#: the substitute of the demo: the exact sequence model. The experiments' compare chose k=16, but its held-out
#: check (EM with missing entries) takes minutes at k=16, so the 3-minute demo uses k=8
DEMO_MODEL, DEMO_K = "lgssm", 8
DEMO_CELLS = (
    CellConfig(deconfounder="expert"),
    CellConfig(deconfounder="oracle"),
    CellConfig(drop_dims=(2,), deconfounder="none"),
    CellConfig(drop_dims=(2,), deconfounder=DEMO_MODEL, latent_dim=DEMO_K),
    CellConfig(drop_dims=(2,), deconfounder="none", mask_learning=True, mask_mode="expert"),
)
DEMO_LABELS = ("expert", "oracle BC (full state)", "BC", "BC + z", "graph-conditioned BC + graph (expert query)")
REFIT_LABEL = "refit at the guarded graph"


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
        "demo" (default, 3-5 min on 2 cores, by CPU) or "smoke" (seconds; for tests).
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
    kwargs = prof.model_settings(DEMO_MODEL)
    sub = deconf.substitute(x, DEMO_MODEL, DEMO_K, episode_starts=demos.episode_starts, seed=seed,
                            check_kwargs={"num_samples": max(prof.check_samples, 20)}, **kwargs)
    chk = sub.check
    echo(f"      held-out predictive check: p-value {chk.pvalue:.3f}, per-row calibration KS {chk.calibration:.3f}"
         f" (p={chk.calibration_pvalue:.2g}), held-out log-lik/entry {chk.heldout_loglik:.3f}")
    if chk.calibration_pvalue < 0.05:
        echo(f"      calibration rejected at 0.05: the linear model misses structure of Hopper's (nonlinear)"
             " dynamics; z_t still carries part of the dropped dim (R2 below)")
    echo("[3/4] robust BC (tanh output, AdamW, 3-member ensemble) with and without z, and the graph search over"
         " kept state | previous action")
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
            rows.append({**rows[-1], "config": REFIT_LABEL, "mean": ev.mean, "ci_low": ev.ci_low,
                         "ci_high": ev.ci_high, "mask": res.refit_mask})
            echo(f"      {REFIT_LABEL:30s} {ev.mean:8.1f}  [{ev.ci_low:7.1f}, {ev.ci_high:7.1f}]")
    table = demo_table(rows, prof, seed)
    echo("[4/4] results\n" + table)
    (out / "demo_results.md").write_text(table + "\n")
    ax = plot_mask_curve(curve, label="graph-conditioned BC, expert query",
                         eval_episodes=prof.mask.eval_episodes, title="Graph search, Hopper-v5, 3rd dim dropped")
    png = save_figure(ax, out / "mask_learning.png")
    echo(f"table: {out / 'demo_results.md'}\nmask-learning curve: {png}")
    return {"rows": rows, "check": chk.to_dict(), "png": str(png), "table": table}
