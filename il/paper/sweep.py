"""The paper's experiments as a resumable sweep of cells, written to one xarray Dataset.

The tables' rows and every setting come from :mod:`deconf.il.paper.protocol`. :func:`run_sweep` plans the missing
(cell, seed) jobs (:mod:`deconf.il.paper.planning`), runs the worker entry points below on local processes or Ray
(:mod:`deconf.il.paper.executors`), and each (cell, seed) is written to ``<out>/cells/<key>__seed<s>.nc`` as soon
as it finishes, atomically (:mod:`deconf.il.paper.storage`), so an interrupted sweep started again skips what is
done and loses nothing. The public names of those three modules are importable from here as well.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from deconf.il.hidden_dims import HiddenDims
from deconf.il.paper.cell import choose, fit_substitute, run_cell
from deconf.il.paper.executors import execute
from deconf.il.paper.planning import (  # noqa: F401 - re-exported
    _rows_to_keep, check_seed_order, plan, planned_cells, power_targets, sweep_cells,
)
from deconf.il.paper.protocol import PROFILES, CellConfig, Profile, tables_dims
from deconf.il.paper.storage import (  # noqa: F401 - re-exported
    assemble, cell_path, choices_path, fit_path, host_id, load_choices, restore_cells, result_to_dataset, stack,
    write_atomic,
)

#: the names :mod:`deconf.il.paper.positions` and the tests import from here
_execute, _write_atomic = execute, write_atomic


def run_choose(drop: Sequence[int], profile: Profile, out: str, root: str | None) -> str:
    """Worker entry point: choose k per model for one dropped-dims setting (:func:`~deconf.il.paper.cell.choose`)
    and write ``choices/<dims>.json`` plus the two comparison Datasets (``.static.nc``, ``.sequence.nc``)."""
    import torch

    torch.set_num_threads(1)
    drop = HiddenDims(drop)
    t0 = time.perf_counter()
    demos, _ = _demos(profile, root)
    ch, static, seq = choose(drop, demos, profile)
    path = choices_path(Path(out), drop)
    write_atomic(static, path.with_suffix(".static.nc"))
    write_atomic(seq, path.with_suffix(".sequence.nc"))
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps({**ch.to_dict(), "seconds": time.perf_counter() - t0}, indent=1))
    os.replace(tmp, path)
    return f"{drop.key}: k {ch.latent_dim}, best static {ch.best_static}, best sequence {ch.best_sequence}"


def _demos(profile: Profile, root: str | None, n: int = 0):
    """The demonstrations of ``n`` expert episodes (0: the profile's count; reset seeds 0 .. n-1) and the expert."""
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.expert import load_expert

    task = profile.task_record
    expert = load_expert(task=task)
    demos = generate_demonstrations(expert, n or profile.demo_episodes, seed=0, root=root, progress=False,
                                    max_episode_steps=profile.max_episode_steps, env_id=task.env_id)
    return demos, expert


def run_one(cell_fields: dict[str, Any], seed: int, profile: Profile, out: str, root: str | None) -> str:
    """Worker entry point: run one (cell, seed) and write its file; returns a one-line summary."""
    return run_group([cell_fields], seed, profile, out, root)


def _seed_free_fit(out: Path, cell: CellConfig, demos: Any, profile: Profile, seed: int) -> Any:
    """Another seed's saved fit of this cell's model, without its check, when this seed runs no check and the
    model's fit does not use the seed on these data (``fit_uses_seed``; the same rows): the substitution a fit
    with ``seed`` would give, bit for bit, without fitting again. None otherwise."""
    import deconf

    if profile.check_samples > 0 and (profile.check_seeds is None or seed < profile.check_seeds):
        return None
    x = np.asarray(demos.states(cell.hidden), dtype=np.float64)
    for other in sorted((out / "fits").glob(f"{cell.fit_key}__seed*.safetensors")):
        sub = deconf.load(other)
        uses_seed = getattr(sub.model, "fit_uses_seed", None)
        if uses_seed is None or uses_seed(sub.obs, episode_starts=sub.episode_starts):
            return None
        same_controls = sub.controls is None or np.array_equal(sub.controls, demos.actions)
        if sub.obs.shape == x.shape and np.array_equal(sub.obs, x) and same_controls:
            return replace(sub, check=None, check_result=None)
    return None


def run_group(cells_fields: Sequence[dict[str, Any]], seed: int, profile: Profile, out: str, root: str | None) -> str:
    """Worker entry point: run cells that share one factor-model fit (or a single cell) with one seed.

    The fit is loaded from ``fits/<fit_key>__seed<s>.safetensors`` when an earlier run saved it, else fitted
    (and checked) once and saved, so the mask and no-mask cells of a substitute use the same z and an
    interrupted sweep never refits. Each cell's file is written as soon as it finishes.
    """
    import torch

    import deconf

    torch.set_num_threads(1)
    cells = [CellConfig(**f) for f in cells_fields]
    demos, expert = _demos(profile, root, cells[0].demos)
    sub = None
    lines = []
    for cell in cells:
        path = cell_path(Path(out), cell, seed)
        if path.exists():
            continue
        fit_seconds = 0.0
        if cell.fit_key is not None and sub is None:
            fp = fit_path(Path(out), cell, seed)
            if fp.exists():
                sub = deconf.load(fp)
            else:
                sub = _seed_free_fit(Path(out), cell, demos, profile, seed)
                if sub is None:
                    t0 = time.perf_counter()
                    sub, _ = fit_substitute(cell, demos, profile, seed=seed)
                    fit_seconds = time.perf_counter() - t0
                fp.parent.mkdir(parents=True, exist_ok=True)
                sub.save(fp)
        res = run_cell(cell, demos, profile, seed=seed, expert=expert, substitution=sub,
                       bc_store=Path(out) / "fits" / "bc")
        write_atomic(result_to_dataset(cell, seed, res, fit_seconds, profile.task), path)
        refit = "" if res.refit_returns is None else f", refit {np.mean(res.refit_returns):.0f}"
        lines.append(f"{cell.key} seed {seed}: return {res.mean:.0f}{refit} over {len(res.returns)} episodes "
                     f"({res.seconds:.0f} s)")
    return "\n".join(lines)


def run_sweep(
    tables: Sequence[str] = ("1", "2", "3"),
    *,
    seeds: int = 5,
    run_seeds: Sequence[int] | None = None,
    profile: str | Profile = "paper",
    out: str | Path = "results",
    workers: int | None = None,
    executor: str = "local",
    address: str | None = None,
    only: str | None = None,
    skip: str | None = None,
    root: str | None = None,
    progress: bool = True,
    echo: Callable[[str], Any] = print,
    assemble_only: bool = False,
    max_seeds: int | None = None,
) -> Path:
    """Run every missing (cell, seed) of the tables, then assemble ``<out>/results.nc``.

    Parameters
    ----------
    tables : sequence of "1" .. "5"
        Tables of :data:`~deconf.il.paper.protocol.TABLES`; tables 1-4 first choose k by :func:`deconf.compare`
        per dropped-dims setting (``choices/``, once).
    seeds : int
        Training seeds 0 .. seeds-1 per cell (the paper protocol asks for at least 5).
    run_seeds : sequence of int, optional
        Run only these of the seeds, in this order (e.g. ``[0, 3, 4, ..., 9]`` first: the paper profile runs
        the held-out check only for seeds below ``check_seeds``, so those cost more); ``results.nc`` still has
        ``seeds`` seeds, the others NaN until they run.
    profile : "smoke", "demo", "paper" or a Profile
    out : path
        Output folder: ``cells/`` (one file per finished cell and seed) and ``results.nc``.
    workers : int, optional
        Worker processes for the local executor (default: the number of CPU cores).
    executor : "local" or "ray"
        "ray" sends the cells to a Ray cluster (``address``; ``pip install deconf[ray]``).
    only : str, optional
        Run only cells whose key contains one of these comma-separated substrings (e.g. "ppca,expert").
    skip : str, optional
        Leave out cells whose key contains one of these comma-separated substrings (e.g. "dagger,noprev").
    assemble_only : bool
        Run nothing: assemble ``results.nc`` from the cells done so far (the others NaN), e.g. to report a
        sweep that is still running elsewhere.
    max_seeds : int, optional
        A second stage for power (:func:`~deconf.il.paper.planning.power_targets`): after the ``seeds`` seeds,
        each row whose 95% interval is wider than +-10% of the expert's return gets the seeds the 1/sqrt(seeds)
        rule asks for, at most ``max_seeds``; ``results.nc`` then has ``max(targets)`` seeds, NaN past each row's
        target (``attrs["seed_targets"]``). Default: no second stage.
    """
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    if max_seeds is not None and (isinstance(max_seeds, bool) or not isinstance(max_seeds, (int, np.integer))
                                  or max_seeds < seeds):
        raise ValueError(f"max_seeds must be an integer >= seeds ({seeds}); got {max_seeds!r}")
    second = max_seeds is not None and max_seeds > seeds
    if run_seeds is not None:
        run_seeds = check_seed_order(run_seeds, seeds)
    out = Path(out).resolve()  # absolute: Ray workers may start in another folder
    (out / "cells").mkdir(parents=True, exist_ok=True)
    if executor not in ("local", "ray"):
        raise ValueError(f"executor must be 'local' or 'ray'; got {executor!r}")
    run = {"executor": executor, "workers": workers, "address": address, "progress": progress}
    if assemble_only:
        choices = load_choices(out, tables_dims(tables, prof.task))
        ready = [t for t in tables if all(d in choices for d in tables_dims([t], prof.task))]
        if len(ready) < len(tables):
            echo(f"tables {', '.join(t for t in tables if t not in ready)} left out: their k choices are not made yet")
        if not ready:
            raise FileNotFoundError(f"{out / 'choices'} holds no k choices for tables {', '.join(tables)}")
        tables = ready
        every = sweep_cells(tables, choices=choices, profile=prof)
        restore_cells(out, every, prof)
        cells = _rows_to_keep(out, every, sweep_cells(tables, only, choices=choices, profile=prof, skip=skip), seeds)
        kw = dict(tables=tables, profile=prof, choices=choices, allow_missing=True)
        targets = power_targets(stack(out, cells, seeds, **kw), seeds, max_seeds) if second else None
        path = assemble(out, cells, seeds, targets=targets, max_seeds=max_seeds, **kw)
        echo(f"results (assembled from the finished cells): {path}")
        return path
    dims = tables_dims(tables, prof.task)
    missing = [d for d in dims if not choices_path(out, d).exists()]
    if missing and not prof.compare:
        raise ValueError(f"profile {prof.name!r} has no compare settings, so it cannot choose k for tables "
                         f"{', '.join(t for t in tables if tables_dims([t], prof.task))}; run them with the paper or smoke profile")
    for n in sorted({0, *prof.demo_counts, prof.few_demos} if set(tables) & {"4", "5"} else {0}):
        _demos(prof, root, n)  # generate (or load) each demonstration set once, before the workers read the cache
    if missing:
        echo(f"choosing k by deconf.compare for dropped dims {missing} ({prof.name} profile)")
        execute(run_choose, [(d, prof, str(out), root) for d in missing], desc="compare", echo=echo, **run)
    choices = load_choices(out, dims)
    cells = sweep_cells(tables, only, choices=choices, profile=prof, skip=skip)
    every = sweep_cells(tables, choices=choices, profile=prof)
    restored = restore_cells(out, every, prof)  # all of them: a filtered run must not drop rows from results.nc
    if restored:
        echo(f"{restored} finished cells restored from {out / 'results.nc'}")
    jobs = plan(cells, seeds, out, run_seeds)
    todo = sum(len(g) for g, _ in jobs)
    n = seeds if run_seeds is None else len(run_seeds)
    which = "" if run_seeds is None else f" (seeds {','.join(map(str, run_seeds))} of {seeds})"
    echo(f"{len(cells)} configurations x {n} seeds{which}: {len(cells) * n - todo} cells already done, {todo} to run "
         f"in {len(jobs)} jobs ({prof.name} profile)")
    execute(run_group, [([asdict(c) for c in g], s, prof, str(out), root) for g, s in jobs], desc="cells",
            weights=[len(g) for g, _ in jobs], echo=echo, **run)
    rows = _rows_to_keep(out, every, cells, seeds)
    partial = len(rows) > len(cells) or run_seeds is not None and len(run_seeds) < seeds
    kw = dict(tables=tables, profile=prof, choices=choices)
    targets = None
    if second:
        # targets for every row kept (an only/skip run must not cut another row's second stage out of results.nc);
        # jobs only for the chosen cells
        targets = power_targets(stack(out, rows, seeds, allow_missing=True, **kw), seeds, max_seeds)
        jobs = [(g, s) for g, s in plan(cells, seeds, out, run_seeds, targets) if s >= seeds]
        todo = sum(len(g) for g, _ in jobs)
        echo(f"power stage: {len(targets)} rows wider than +-10% of the expert's return after {seeds} seeds get "
             f"up to {max(targets.values(), default=seeds)} (at most {max_seeds}): {todo} cells to run in "
             f"{len(jobs)} jobs")
        execute(run_group, [([asdict(c) for c in g], s, prof, str(out), root) for g, s in jobs], desc="power",
                weights=[len(g) for g, _ in jobs], echo=echo, **run)
    else:
        later = sum(1 for p in (out / "cells").glob("*__seed*.nc") if int(p.stem.rpartition("__seed")[2]) >= seeds)
        if later:
            echo(f"{later} cells past seed {seeds - 1} (a power stage's) are left out of results.nc; pass max_seeds "
                 "(--max-seeds) to keep them")
    path = assemble(out, rows, seeds, targets=targets, max_seeds=max_seeds, allow_missing=partial, **kw)
    echo(f"results: {path}")
    return path
