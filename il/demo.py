"""The main job (``make demo`` / ``deconf demo``): the whole pipeline on Hopper-v5 with the bundled expert.

bundled expert -> demonstrations (cached Minari dataset) -> drop the 3rd state dim, append the previous
action -> fit PPCA and run its held-out check -> substitute z -> BC, BC + z, graph-conditioned BC + z with
mask intervention -> a table of returns (mean and 95% interval over evaluation episodes) and a PNG of the
mask-learning curve.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import EvalResult
from deconf.il.experiment import PROFILES, CellConfig, Profile, run_cell
from deconf.il.expert import load_expert

DEMO_CELLS = (
    CellConfig(deconfounder="expert"),
    CellConfig(drop_dims=(2,), deconfounder="none"),
    CellConfig(drop_dims=(2,), deconfounder="ppca", latent_dim=1),
    CellConfig(drop_dims=(2,), deconfounder="ppca", latent_dim=1, mask_learning=True),
)
DEMO_LABELS = ("expert", "BC", "BC + z", "BC + z + mask")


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
        "demo" (default, ~10 min on 2 cores) or "smoke" (seconds; for tests).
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
    drop = DEMO_CELLS[1].drop_dims
    echo(f"[2/4] drop state dim {drop} (the paper's '3rd', thigh angle) and append the previous action;"
         " fit PPCA (k=1) on the kept state and check it")
    x = demos.states(drop)
    sub = deconf.substitute(x, "ppca", 1, seed=seed,
                            check_kwargs={"num_samples": max(prof.check_samples, 20)})
    chk = sub.check
    echo(f"      held-out predictive check: p-value {chk.pvalue:.3f}, per-row calibration KS {chk.calibration:.3f}"
         f" (p={chk.calibration_pvalue:.2g}), held-out log-lik/entry {chk.heldout_loglik:.3f}")
    if chk.calibration_pvalue < 0.05:
        echo("      calibration rejected at 0.05: PPCA k=1 misses structure in the kept state"
             " (see `deconf compare` for better fits); the demo uses it anyway, as the paper did")
    echo("[3/4] behavioral cloning, with and without z, and mask intervention")
    rows = []
    curve = None
    for cell, label in zip(DEMO_CELLS, DEMO_LABELS):
        # the PPCA cells reuse the substitution fitted and checked above instead of refitting it
        res = run_cell(cell, demos, prof, seed=seed, expert=expert, progress=progress,
                       substitution=sub if cell.deconfounder == "ppca" else None)
        ev = EvalResult.from_returns(res.returns, np.zeros(len(res.returns)), res.episode_seeds)
        mean, lo, hi = ev.mean, ev.ci_low, ev.ci_high
        rows.append({"config": label, "mean": mean, "ci_low": lo, "ci_high": hi, "episodes": len(res.returns),
                     "mask": res.mask, "inputs": res.input_names})
        if cell.mask_learning:
            curve = res.curve
        echo(f"      {label:15s} {mean:8.1f}  [{lo:7.1f}, {hi:7.1f}]  ({res.seconds:.0f} s)")
    table = _table(rows, prof, seed)
    echo("[4/4] results\n" + table)
    (out / "demo_results.md").write_text(table + "\n")
    png = _plot_curve(curve, out / "mask_learning.png", prof)
    echo(f"table: {out / 'demo_results.md'}\nmask-learning curve: {png}")
    return {"rows": rows, "check": chk.to_dict(), "png": str(png), "table": table}


def _table(rows: list[dict[str, Any]], prof: Profile, seed: int) -> str:
    lines = [
        f"Hopper-v5, 3rd state dim dropped, previous action appended; seed {seed}, "
        f"{prof.eval_episodes} evaluation episodes per row, mean and 95% t-interval over episodes.",
        "",
        "| configuration | return | 95% interval | mask (kept inputs) |",
        "|---|---:|---|---|",
    ]
    for r in rows:
        mask = ""
        if r["mask"]:
            names = r["inputs"].split(",")
            mask = ", ".join(n for n, b in zip(names, r["mask"]) if b == "1") or "(none)"
        lines.append(f"| {r['config']} | {r['mean']:.1f} | [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {mask} |")
    return "\n".join(lines)


def _plot_curve(curve: np.ndarray | None, path: Path, prof: Profile) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    if curve is not None:
        ax.plot(np.arange(1, len(curve) + 1), curve, marker="o", label="PPCA (k=1) + mask")
    ax.set_xlabel("mask-learning iteration")
    ax.set_ylabel(f"return of current mask ({prof.mask.eval_episodes} ep.)")
    ax.set_title("Mask intervention, Hopper-v5, 3rd dim dropped")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
