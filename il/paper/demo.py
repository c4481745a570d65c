"""The main job (``make demo`` / ``deconf demo``): the whole pipeline on a robot with its bundled expert.

On Hopper-v5 (the default; ``task=`` or ``deconf demo --task`` for Walker2d-v5 and HalfCheetah-v5, whose index 2 is
their first thigh joint too):
bundled expert -> demonstrations (cached Minari dataset) -> drop the 3rd state dim, append the previous
action -> fit a linear-Gaussian state-space model on the kept state's episodes (z_t = E[Z_t | x_{1:t}], filtered
online in the environment; k=16, the k the experiments' compare chose) -> robust BC without and with z, and the
strongest combination the experiments measured with the 3rd dim dropped (results/v2): a graph-conditioned BC over
the groups kept state | previous action | z, trained on random group masks, whose graph is chosen by expert query
(de Haan et al. 2019), with a plain BC refitted on the chosen inputs and the guard (the refit is kept only if its
imitation loss on 1000 expert-labeled states it visits beats the refit on all inputs, i.e. BC + z) -> a table of
returns (mean and 95% interval over evaluation episodes) next to the expert and the oracle (BC on the full clean
observation), ending with one sentence of what it shows (the best remedy against plain BC, paired over the same
evaluation episodes), and a PNG of each row's return and its difference to plain BC.

On two or more cores the substitute's fit and held-out check (the longest step: EM with missing entries) and
the two cells that use z run in a second process while the other cells train here.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import EvalResult
from deconf.il.expert import load_expert
from deconf.il.paper.cell import CellResult, run_cell
from deconf.il.paper.figures import plot_demo, save_figure
from deconf.il.paper.protocol import PROFILES, CellConfig, Profile
from deconf.il.paper.tables import demo_table

#: the substitute of the demo: the exact sequence model at the k the experiments' compare chose; the demo profile
#: caps EM at 30 iterations (fit and the check's refit alike), which keeps the held-out check (EM with missing
#: entries, per-row covariances) at about 70 s here (fit and check, beside the other process): on the demo's data the dropped dim's held-out R2 from [x, z] was
#: 0.70 after 30 iterations and 0.68 after 100 or 300 (converged)
DEMO_MODEL, DEMO_K = "lgssm", 16
DEMO_CELLS = (
    CellConfig(deconfounder="expert"),
    CellConfig(deconfounder="oracle"),
    CellConfig(drop_dims=(2,), deconfounder="none"),
    CellConfig(drop_dims=(2,), deconfounder=DEMO_MODEL, latent_dim=DEMO_K),
    CellConfig(drop_dims=(2,), deconfounder=DEMO_MODEL, latent_dim=DEMO_K, mask_learning=True, mask_mode="expert"),
)
#: each row's key (what :func:`~deconf.il.paper.tables.demo_table` and the figure read) and its name for a reader
DEMO_KEYS = ("expert", "oracle", "bc", "bc_z", "search")
DEMO_LABELS = (
    "expert (the bundled policy)",
    "BC on the full state (nothing hidden)",
    "plain BC",
    "BC + z (z: a state-space model's estimate of the hidden state)",
    "BC on inputs chosen by expert queries",
)
REFIT_KEY, REFIT_LABEL = "refit", "BC retrained on the chosen inputs"
def _hidden(task: Any) -> tuple[str, str]:
    """The hidden dim's name for a reader and its place in the observation (DEMO_CELLS[2].drop_dims: observation
    index 2, the first thigh joint on every bundled robot)."""
    drop = DEMO_CELLS[2].drop_dims
    label = task.dims_label(drop).removesuffix(" hidden")
    return label, f"state dim {drop[0] + 1} of {task.obs_dim}"


@contextmanager
def _one_thread() -> Iterator[None]:
    """Every step of the demo runs with one torch thread, in either layout, so both give the same numbers."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _fit_and_check(demos: Any, prof: Profile, seed: int) -> Any:
    """The demo's substitute: LGSSM (k = DEMO_K) on the kept state's episodes, with its held-out check."""
    import deconf

    x = demos.states(DEMO_CELLS[2].drop_dims)
    with _one_thread():
        return deconf.substitute(x, DEMO_MODEL, DEMO_K, episode_starts=demos.episode_starts, seed=seed,
                                 check_kwargs={"num_samples": max(prof.check_samples, 20)},
                                 **prof.model_settings(DEMO_MODEL))


def _run_cells(indices: list[int], demos: Any, prof: Profile, seed: int, sub: Any = None, progress: bool = False,
               done: Any = None) -> list[tuple[int, CellResult]]:
    """Run ``DEMO_CELLS[i]`` for i in ``indices`` in this process; ``done(i, result)`` after each."""
    expert = load_expert(task=prof.task)
    out = []
    with _one_thread():
        for i in indices:
            cell = DEMO_CELLS[i]
            res = run_cell(cell, demos, prof, seed=seed, expert=expert, progress=progress,
                           substitution=sub if cell.deconfounder == DEMO_MODEL else None)
            out.append((i, res))
            if done is not None:
                done(i, res)
    return out


#: the cells that use z (second process) and the others (this one)
THEIRS, HERE = [3, 4], [1, 2, 0]


def _substitute_part(demos: Any, prof: Profile, seed: int) -> tuple[Any, list[tuple[int, CellResult]]]:
    """The second process's job: fit and check the substitute, then BC + z and the graph search on z (its refit on
    all inputs, the guard's reference, is BC + z's fit, shared in this process)."""
    sub = _fit_and_check(demos, prof, seed)
    return sub.check, _run_cells(THEIRS, demos, prof, seed, sub)


def run_demo(
    profile: str | Profile = "demo",
    *,
    seed: int = 0,
    out_dir: str | Path = "demo-output",
    root: str | Path | None = None,
    progress: bool = True,
    echo: Any = print,
    workers: int | None = None,
    task: str | None = None,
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
    workers : int, optional
        1: everything in this process; 2 (default where there are 2 or more cores): the substitute's fit and
        held-out check (the longest step) and the cells that use it run in a second process while the BC cells
        run here. Every cell uses one torch thread, so the numbers are the same either way.
    task : str, optional
        The robot (a name of :data:`deconf.il.tasks.TASKS` with a bundled expert); default: the profile's (Hopper).
    """
    import os
    from dataclasses import replace

    prof = PROFILES[profile] if isinstance(profile, str) else profile
    if task is not None:
        prof = replace(prof, task=task)
    t = prof.task_record
    hidden, hidden_dims = _hidden(t)
    workers = min(2, os.cpu_count() or 1) if workers is None else workers
    if workers not in (1, 2):
        raise ValueError(f"workers must be 1 or 2; got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    echo(f"[1/4] demonstrations: {prof.demo_episodes} expert episodes on {t.env_id} (cached after the first run)")
    demos = generate_demonstrations(load_expert(task=t), prof.demo_episodes, seed=seed, root=root, progress=progress,
                                    max_episode_steps=prof.max_episode_steps, env_id=t.env_id)
    echo(f"      {len(demos)} transitions, expert demonstration return {demos.episode_returns.mean():.0f}")
    drop = DEMO_CELLS[2].drop_dims
    where = " (in a second process, while step 3 runs)" if workers == 2 else ""
    echo(f"[2/4] drop state dim {drop} ({hidden_dims}, {hidden}) and append the previous action;"
         f" fit {DEMO_MODEL.upper()} (k={DEMO_K}) on the kept state's episodes and check it{where}")

    def report_check(chk: Any) -> None:
        echo(f"      held-out predictive check: p-value {chk.pvalue:.3f}, per-row calibration KS {chk.calibration:.3f}"
             f" (p={chk.calibration_pvalue:.2g}), held-out log-lik/entry {chk.heldout_loglik:.3f}")
        if chk.calibration_pvalue < 0.05:
            echo(f"      calibration rejected at 0.05: the linear model misses structure of {t.env_id}'s (nonlinear)"
                 " dynamics; z_t still carries part of the dropped dim (R2 below)")

    step3 = ("[3/4] robust BC (tanh output, AdamW, 3-member ensemble) with and without z, and the graph search over"
             " kept state | previous action | z")

    def report_cell(i: int, res: CellResult) -> None:
        echo(f"      {DEMO_LABELS[i]:{max(map(len, DEMO_LABELS))}s} {res.mean:8.1f}  ({res.seconds:.0f} s)")

    if workers == 2:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(1) as pool:  # leaving the block (Ctrl-C too) terminates the worker
            job = pool.apply_async(_substitute_part, (demos, prof, seed))
            echo(step3)
            results = _run_cells(HERE, demos, prof, seed, progress=progress, done=report_cell)
            chk, theirs = job.get()
        report_check(chk)
        for i, res in theirs:
            report_cell(i, res)
    else:
        sub = _fit_and_check(demos, prof, seed)
        chk = sub.check
        report_check(chk)
        echo(step3)
        theirs = _run_cells(THEIRS, demos, prof, seed, sub, progress=progress, done=report_cell)
        results = _run_cells(HERE, demos, prof, seed, progress=progress, done=report_cell)
    by_index = dict(results + theirs)
    rows = []
    for i, (key, label) in enumerate(zip(DEMO_KEYS, DEMO_LABELS)):
        res = by_index[i]
        rows.append(_row(key, label, res.returns, res.episode_seeds, mask=res.mask, inputs=res.input_names,
                         r2=res.r2_xz, r2_x=res.r2_x, queries=res.expert_queries))
        if res.refit_returns is not None:  # a plain robust BC on exactly the chosen inputs (after the guard)
            rows.append(_row(REFIT_KEY, REFIT_LABEL, res.refit_returns, res.episode_seeds, mask=res.refit_mask,
                             inputs=res.input_names, r2=res.r2_xz, r2_x=res.r2_x, queries=res.expert_queries))
    table = demo_table(rows, prof, seed, hidden=f"the {hidden}", hidden_dims=hidden_dims, env_id=t.env_id)
    echo("[4/4] results\n" + table)
    (out / "demo_results.md").write_text(table + "\n")
    title = f"{t.env_id}, {hidden} hidden (seed {seed}, {prof.eval_episodes} episodes)"
    png = save_figure(plot_demo(rows, title=title), out / "demo_results.png")
    echo(f"table: {out / 'demo_results.md'}\nfigure (returns and differences to plain BC): {png}")
    return {"rows": rows, "check": chk.to_dict(), "png": str(png), "table": table}


def _row(key: str, label: str, returns: np.ndarray, seeds: np.ndarray, **fields: Any) -> dict[str, Any]:
    """One row of the demo's table: its key and name, per-episode returns and their mean with a 95% t-interval."""
    ev = EvalResult.from_returns(returns, np.zeros(len(returns)), seeds)
    return {"key": key, "config": label, "mean": ev.mean, "ci_low": ev.ci_low, "ci_high": ev.ci_high,
            "episodes": len(returns), "returns": np.asarray(returns, dtype=np.float64),
            "episode_seeds": np.asarray(seeds), **fields}
