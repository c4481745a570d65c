"""The paper's experiments as a resumable sweep of cells, written to one xarray Dataset: executors and persistence.

The tables' rows and every setting come from :mod:`deconf.il.paper.protocol`. Each (cell, seed) is written to ``<out>/cells/<key>__seed<s>.nc`` as soon as it finishes
(atomically), so an interrupted sweep started again skips what is done and loses nothing.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import xarray as xr

from deconf.il.hidden_dims import HiddenDims
from deconf.il.paper.cell import CellResult, choose, fit_substitute, run_cell
from deconf.il.paper.protocol import (
    PROFILES, CellConfig, Choices, Profile, protocol_record, table_cells, tables_dims,
)

def _substrings(text: str | None) -> list[str]:
    return [w.strip() for w in (text or "").split(",") if w.strip()]


def sweep_cells(tables: Iterable[str], only: str | None = None, *, choices: dict[tuple[int, ...], Choices] | None = None,
                profile: Profile | None = None, skip: str | None = None) -> list[CellConfig]:
    """Unique cells over tables (the expert and oracle run once), optionally filtered by key substrings: ``only``
    keeps the cells whose key contains one of its comma-separated substrings, ``skip`` then drops those whose key
    contains one of its own."""
    seen: dict[str, CellConfig] = {}
    for t in tables:
        for c in table_cells(t, choices, profile):
            seen.setdefault(c.key, c)
    cells = list(seen.values())
    if only is not None:
        cells = [c for c in cells if any(w in c.key for w in _substrings(only))]
    if skip is not None:
        cells = [c for c in cells if not any(w in c.key for w in _substrings(skip))]
    return cells


def planned_cells(tables: Iterable[str], out: str | Path, profile: Profile, only: str | None = None,
                  skip: str | None = None) -> list[CellConfig]:
    """The cells a sweep into ``out`` would run: with the k choices already in ``out``, else with k = 1 for every
    model as a placeholder (the real keys carry the k that compare chooses)."""
    from deconf.il.paper.protocol import HOPPER_MODEL_KWARGS

    dims = tables_dims(tables, profile.task)
    choices = load_choices(Path(out), dims)
    for d in dims:
        choices.setdefault(d, Choices({m: 1 for m in HOPPER_MODEL_KWARGS}, "ppca", "lgssm"))
    return sweep_cells(tables, only, choices=choices, profile=profile, skip=skip)


@functools.cache
def host_id(task: str = "hopper") -> str:
    """What a cell's numbers depend on beyond its configuration: the CPU model, the numerical libraries and the
    expert's weights (e.g. ``"AMD EPYC; x86_64; flags 3f9a0c1d; numpy 2.2.6; torch 2.13.0+cpu; mujoco 3.3.7;
    expert 1a2b3c4d5e6f"``; flags: a digest of the CPU's feature flags, which name the vector extensions).

    Training and simulation are deterministic on one machine but not across CPU models (vectorized kernels
    round differently, and Hopper's rollouts amplify the last bits), so paired comparisons pair cells of one host.
    """
    import hashlib
    import importlib.metadata as md
    import platform

    from deconf.il.tasks import get_task

    expert_path = get_task(task).expert_path
    cpu, flags = platform.processor() or "unknown CPU", ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip().lower() == "model name" and cpu == (platform.processor() or "unknown CPU"):
                cpu = value.strip()
            elif name.strip().lower() == "flags" and not flags:  # the vector extensions the kernels may use
                flags = hashlib.sha256(" ".join(sorted(value.split())).encode()).hexdigest()[:8]
    except OSError:
        pass
    libs = [f"flags {flags}"] if flags else []
    for pkg in ("numpy", "torch", "mujoco"):
        try:
            libs.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            pass
    expert = hashlib.sha256(expert_path.read_bytes()).hexdigest()[:12] if expert_path and expert_path.exists() else "none"
    return "; ".join([cpu, platform.machine(), *libs, f"expert {expert}"])


def choices_path(out: Path, drop: tuple[int, ...]) -> Path:
    return out / "choices" / f"{HiddenDims(drop).key}.json"


def fit_path(out: Path, cell: CellConfig, seed: int) -> Path:
    return out / "fits" / f"{cell.fit_key}__seed{seed}.safetensors"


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
    _write_atomic(static, path.with_suffix(".static.nc"))
    _write_atomic(seq, path.with_suffix(".sequence.nc"))
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps({**ch.to_dict(), "seconds": time.perf_counter() - t0}, indent=1))
    os.replace(tmp, path)
    return f"{drop.key}: k {ch.latent_dim}, best static {ch.best_static}, best sequence {ch.best_sequence}"


def load_choices(out: Path, dims: Sequence[tuple[int, ...]]) -> dict[tuple[int, ...], Choices]:
    """The choices written by :func:`run_choose` for these dims (missing ones are left out)."""
    got = {}
    for d in dims:
        path = choices_path(out, d)
        if path.exists():
            got[d] = Choices.from_dict(json.loads(path.read_text()))
    return got


def cell_path(out: Path, cell: CellConfig, seed: int) -> Path:
    return out / "cells" / f"{cell.key}__seed{seed}.nc"


def result_to_dataset(cell: CellConfig, seed: int, res: CellResult, fit_seconds: float = 0.0,
                      task: str = "hopper") -> xr.Dataset:
    """One (cell, seed) as a small Dataset with dims (episode,) and (iteration,); ``fit_seconds``: the factor-model
    fit this cell paid for (0 when it used a fit made or saved before); ``host``: :func:`host_id` of the machine
    that ran it (cells written before it was recorded have "")."""
    scalars = {n: getattr(res, n) for n in ("r2_z", "r2_x", "r2_xz", "pvalue", "calibration", "seconds",
                                            "expert_queries", "episodes_used")}
    refit = np.full(len(res.returns), np.nan) if res.refit_returns is None else res.refit_returns
    return xr.Dataset(
        {
            "returns": ("episode", np.asarray(res.returns, dtype=np.float64)),
            "refit_returns": ("episode", np.asarray(refit, dtype=np.float64)),
            "episode_seed": ("episode", np.asarray(res.episode_seeds, dtype=np.int64)),
            "curve": ("iteration", np.asarray(res.curve, dtype=np.float64)),
            **{n: ((), float(v)) for n, v in scalars.items()},
            "fit_seconds": ((), float(fit_seconds)),
            "mask": ((), res.mask),
            "refit_mask": ((), res.refit_mask),
            "inputs": ((), res.input_names),
            "host": ((), host_id(task)),
        },
        attrs={"key": cell.key, "seed": seed, **{k: str(v) for k, v in asdict(cell).items()}},
    )


def _write_atomic(ds: xr.Dataset, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)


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
                t0 = time.perf_counter()
                sub, _ = fit_substitute(cell, demos, profile, seed=seed)
                fit_seconds = time.perf_counter() - t0
                fp.parent.mkdir(parents=True, exist_ok=True)
                sub.save(fp)
        res = run_cell(cell, demos, profile, seed=seed, expert=expert, substitution=sub)
        _write_atomic(result_to_dataset(cell, seed, res, fit_seconds, profile.task), path)
        refit = "" if res.refit_returns is None else f", refit {np.mean(res.refit_returns):.0f}"
        lines.append(f"{cell.key} seed {seed}: return {res.mean:.0f}{refit} over {len(res.returns)} episodes "
                     f"({res.seconds:.0f} s)")
    return "\n".join(lines)


def restore_cells(out: Path, cells: Sequence[CellConfig], profile: Profile) -> int:
    """Write the cells that ``<out>/results.nc`` holds but ``<out>/cells/`` does not, so a sweep resumes from
    the committed results file alone (a clean checkout has no cell files). Returns the number written.

    Only a results file of the same profile (by name) is used. The restored files hold exactly what the cell
    files held, so the results file assembled from them is the same.
    """
    path = out / "results.nc"
    if not path.exists():
        return 0
    with xr.open_dataset(path, engine="h5netcdf") as f:
        res = f.load()
    stored = json.loads(res.attrs.get("profile", "{}")).get("name")
    if stored != profile.name:
        raise ValueError(f"{path} was written by the {stored!r} profile, not {profile.name!r}; use another --out")
    stored_task = str(res.attrs.get("task", "hopper"))  # files written before tasks existed are Hopper's
    if stored_task != profile.task:
        raise ValueError(f"{path} holds the {stored_task!r} task's cells, not {profile.task!r}; use another --out")
    have = set(res["config"].values.tolist())
    coords = [n for n in res.coords if n not in ("config", "seed")]
    written = 0
    for cell in cells:
        if cell.key not in have:
            continue
        for s in res["seed"].values.tolist():
            target = cell_path(out, cell, s)
            ds = res.sel(config=cell.key, seed=s).drop_vars(["config", "seed", *coords])
            if target.exists() or np.isnan(ds["returns"].values).all():
                continue
            ds = ds.assign({n: v.astype(str) for n, v in ds.data_vars.items() if v.dtype.kind == "O"})
            ds.attrs = {"key": cell.key, "seed": s, **{k: str(v) for k, v in asdict(cell).items()}}
            _write_atomic(ds, target)
            written += 1
    return written


def plan(cells: Sequence[CellConfig], seeds: int, out: Path, order: Sequence[int] | None = None,
         targets: dict[str, int] | None = None) -> list[tuple[list[CellConfig], int]]:
    """The missing (cells, seed) jobs: cells sharing a fit, or the same inputs (plain BC and its mask-learning
    cells, which share BC fits through :func:`~deconf.il.paper.cell.shared_bc`), form one job; seed-major
    order, so an interrupted sweep has every row for the first seeds rather than every seed for the first rows.
    ``order`` (seeds in 0 .. seeds-1): run only these seeds, in this order (default: 0 .. seeds-1).
    ``targets`` (config key -> seeds, from :func:`power_targets`): after the first stage, seeds ``seeds`` ..
    target-1 of those rows (the power design's second stage), also seed-major."""
    from dataclasses import replace

    targets = targets or {}
    first = list(range(seeds)) if order is None else check_seed_order(order, seeds)
    jobs: list[tuple[list[CellConfig], int]] = []
    for s in [*first, *range(seeds, max([seeds, *targets.values()]))]:
        groups: dict[str, list[CellConfig]] = {}
        for c in cells:
            if (s < seeds or targets.get(c.key, 0) > s) and not cell_path(out, c, s).exists():
                # DAgger trains on aggregated data (no fit to share): its own job, for parallelism
                share = c.fit_key or (c.key if c.dagger else replace(c, mask_learning=False, mask_mode="policy").key)
                groups.setdefault(share, []).append(c)
        jobs += [(g, s) for g in groups.values()]
    return jobs


def power_targets(res: xr.Dataset, seeds: int, max_seeds: int, frac: float = 0.1) -> dict[str, int]:
    """The second stage of a two-stage (Stein-type) seeds design: for each row whose 95% interval over its first
    ``seeds`` seeds is wider than +-``frac`` of the expert's return
    (:func:`~deconf.il.paper.report.power_table`), the seeds the 1/sqrt(seeds) rule asks for, at most
    ``max_seeds``. Computed from the first ``seeds`` seeds only and only for rows that have all of them, so the
    targets do not move as second-stage cells arrive: a resumed run, or a rerun from a clean checkout, plans the
    same cells."""
    from deconf.il.paper.report import power_table

    if max_seeds < seeds:
        raise ValueError(f"max_seeds ({max_seeds}) must be at least seeds ({seeds})")
    first = res.sel(seed=res["seed"] < seeds)
    return {r["config"]: min(max_seeds, r["seeds_needed"]) for r in power_table(first, frac)
            if r["seeds"] == seeds and r["seeds_needed"] > seeds}


def check_seed_order(order: Sequence[int], seeds: int) -> list[int]:
    """``order`` as a list of distinct seeds in 0 .. seeds-1 (ValueError otherwise)."""
    if isinstance(order, (str, bytes)) or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in order):
        raise ValueError(f"run_seeds must be a sequence of integers; got {order!r}")
    out = [int(s) for s in order]
    if not out:
        raise ValueError("run_seeds is empty")
    bad = [s for s in out if not 0 <= s < seeds]
    if bad:
        raise ValueError(f"run_seeds {bad} are outside 0 .. {seeds - 1} (seeds={seeds})")
    if len(set(out)) < len(out):
        raise ValueError(f"run_seeds repeats a seed: {out}")
    return out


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
        A second stage for power (:func:`power_targets`): after the ``seeds`` seeds, each row whose 95% interval
        is wider than +-10% of the expert's return gets the seeds the 1/sqrt(seeds) rule asks for, at most
        ``max_seeds``; ``results.nc`` then has ``max(targets)`` seeds, NaN past each row's target
        (``attrs["seed_targets"]``). Default: no second stage.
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
        _execute(run_choose, [(d, prof, str(out), root) for d in missing], desc="compare", echo=echo, **run)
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
    _execute(run_group, [([asdict(c) for c in g], s, prof, str(out), root) for g, s in jobs], desc="cells",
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
        _execute(run_group, [([asdict(c) for c in g], s, prof, str(out), root) for g, s in jobs], desc="power",
                 weights=[len(g) for g, _ in jobs], echo=echo, **run)
    else:
        later = sum(1 for p in (out / "cells").glob("*__seed*.nc") if int(p.stem.rpartition("__seed")[2]) >= seeds)
        if later:
            echo(f"{later} cells past seed {seeds - 1} (a power stage's) are left out of results.nc; pass max_seeds "
                 "(--max-seeds) to keep them")
    path = assemble(out, rows, seeds, targets=targets, max_seeds=max_seeds, allow_missing=partial, **kw)
    echo(f"results: {path}")
    return path


def _rows_to_keep(out: Path, every: Sequence[CellConfig], chosen: Sequence[CellConfig], seeds: int) -> list[CellConfig]:
    """The rows of a results file: the chosen ones and every other row with a finished cell, so a run filtered by
    ``only`` / ``skip`` never drops rows that ``results.nc`` (restored into ``cells/``) or an earlier run holds."""
    keys = {c.key for c in chosen}
    return [c for c in every if c.key in keys or any(cell_path(out, c, s).exists() for s in range(seeds))]


def _exit_with_parent(parent: int, interval: float = 1.0) -> None:
    """Worker initializer: end this worker when the sweep that started it is gone (killed by SIGKILL or SIGTERM,
    which the pool cannot forward), instead of running its cells on as an orphan beside a resumed sweep."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _execute(fn: Callable[..., str], args: Sequence[tuple], *, executor: str, workers: int | None,
             address: str | None, progress: bool, desc: str, echo: Callable[[str], Any],
             weights: Sequence[int] | None = None) -> None:
    """Run ``fn(*a)`` for every ``a`` in local processes or on Ray; print each returned line above a tqdm bar."""
    from tqdm.auto import tqdm

    weights = list(weights) if weights is not None else [1] * len(args)
    bar = tqdm(total=sum(weights), desc=desc, disable=not progress)

    def done(line: str, w: int) -> None:
        if progress and line:
            bar.write(line)  # one line per finished cell above the overall bar
        bar.update(w)

    try:
        if executor == "ray":
            _run_ray(fn, args, weights, address, done)
        elif (workers or os.cpu_count() or 1) == 1:
            for a, w in zip(args, weights):
                done(fn(*a), w)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers or os.cpu_count(), mp_context=mp.get_context("spawn"),
                                     initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
                futs = {pool.submit(fn, *a): w for a, w in zip(args, weights)}
                for f in as_completed(futs):
                    done(f.result(), futs[f])
    finally:
        bar.close()


def _run_ray(fn: Callable[..., str], args: Sequence[tuple], weights: Sequence[int], address: str | None,
             done: Callable[[str, int], None]) -> None:
    try:
        import ray
    except ImportError:
        raise SystemExit("the ray executor needs Ray: pip install 'deconf[ray]'") from None
    started = not ray.is_initialized()
    if address is None:  # a local instance for this sweep only: no dashboard, no log streaming
        ray.init(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    else:
        ray.init(address=address, log_to_driver=False, ignore_reinit_error=True)
    try:
        remote = ray.remote(num_cpus=1)(fn)
        refs = {remote.remote(*a): w for a, w in zip(args, weights)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                done(ray.get(r), refs[r])
    finally:
        if started:
            ray.shutdown()


def _blank(ds: xr.Dataset) -> xr.Dataset:
    """A cell not run yet: NaN numbers, empty strings, no attributes."""
    out = {}
    for n, v in ds.data_vars.items():
        if v.dtype.kind in "fc":
            out[n] = xr.full_like(v, np.nan)
        elif v.dtype.kind in "iu":
            out[n] = xr.full_like(v, -1)
        else:
            out[n] = xr.full_like(v, "", dtype=object)
    return xr.Dataset(out)


def _strings_as_objects(ds: xr.Dataset) -> xr.Dataset:
    """Fixed-width numpy strings would be cut to the first config's width by concat; use Python strings."""
    return ds.assign({n: v.astype(object) for n, v in ds.data_vars.items() if v.dtype.kind == "U"})


def assemble(out: Path, cells: Sequence[CellConfig], seeds: int, *, tables: Sequence[str], profile: Profile,
             choices: dict[tuple[int, ...], Choices] | None = None, allow_missing: bool = False,
             targets: dict[str, int] | None = None, max_seeds: int | None = None) -> Path:
    """Stack the per-cell files into ``<out>/results.nc`` with dims (config, seed, episode, iteration)
    (:func:`stack`) and write it atomically."""
    res = stack(out, cells, seeds, tables=tables, profile=profile, choices=choices, allow_missing=allow_missing,
                targets=targets, max_seeds=max_seeds)
    path = out / "results.nc"
    _write_atomic(res, path)
    return path


def stack(out: Path, cells: Sequence[CellConfig], seeds: int, *, tables: Sequence[str], profile: Profile,
          choices: dict[tuple[int, ...], Choices] | None = None, allow_missing: bool = False,
          targets: dict[str, int] | None = None, max_seeds: int | None = None) -> xr.Dataset:
    """The per-cell files as one Dataset with dims (config, seed, episode, iteration).

    ``allow_missing``: cells not run yet become NaN (returns) / "" (strings), and ``attrs["missing_cells"]``
    counts them, so a partial sweep can be reported; the report counts the seeds each row has.
    ``targets`` (config key -> seeds, the power stage's): those rows have seeds 0 .. target-1, the seed dim is
    as long as the largest target, and seeds past a row's target are NaN without counting as missing.
    """
    import importlib.metadata as md

    targets = dict(targets or {})
    want = {c.key: max(seeds, targets.get(c.key, seeds)) for c in cells}
    n_seeds = max([seeds, *want.values()])

    def read(c: CellConfig, s: int) -> xr.Dataset | None:
        path = cell_path(out, c, s)
        return _strings_as_objects(xr.open_dataset(path, engine="h5netcdf").load()) if path.exists() else None

    parts = {(c.key, s): read(c, s) if s < want[c.key] else None for c in cells for s in range(n_seeds)}
    missing = [f"{k} seed {s}" for (k, s), ds in parts.items() if ds is None and s < want[k]]
    if missing and not allow_missing:
        raise FileNotFoundError(f"{len(missing)} cells are not done yet (e.g. {missing[0]}); run the sweep or pass "
                                "allow_missing=True")
    done = [ds for ds in parts.values() if ds is not None]
    if not done:
        raise FileNotFoundError(f"no finished cell in {out / 'cells'}")
    # cells written before a variable existed (e.g. fit_seconds) get it as NaN, so every cell stacks
    template = xr.merge([_blank(ds) for ds in done], compat="override", combine_attrs="drop")
    parts = {key: None if ds is None else ds.assign({n: template[n] for n in template.data_vars if n not in ds})
             for key, ds in parts.items()}
    blank = template
    per_config = []
    for c in cells:
        ds = xr.concat([parts[(c.key, s)] if parts[(c.key, s)] is not None else blank for s in range(n_seeds)],
                       dim="seed", combine_attrs="drop_conflicts")
        per_config.append(ds.assign_coords(seed=np.arange(n_seeds)))
    res = xr.concat(per_config, dim="config", combine_attrs="drop")
    in_table = {c.key: ",".join(t for t in tables if c.key in {x.key for x in table_cells(t, choices, profile)})
                for c in cells}
    res = res.assign_coords(
        config=[c.key for c in cells],
        label=("config", [c.label for c in cells]),
        deconfounder=("config", [c.deconfounder for c in cells]),
        latent_dim=("config", [c.latent_dim for c in cells]),
        mask_learning=("config", [int(c.mask_learning) for c in cells]),
        drop_dims=("config", [c.hidden.coord for c in cells]),
        tables=("config", [in_table[c.key] for c in cells]),
        mask_mode=("config", [c.mask_mode if c.mask_learning else "" for c in cells]),
        dagger=("config", [int(c.dagger) for c in cells]),
        demos=("config", [c.demos or profile.demo_episodes for c in cells]),
        prev_action=("config", [int(c.prev_action and c.deconfounder not in ("expert", "oracle")) for c in cells]),
    )
    versions = {}
    for pkg in ("deconf", "torch", "pyro-ppl", "gymnasium", "mujoco", "numpy"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    res.attrs = {
        "title": (f"deconf: {profile.task_record.env_id} experiments"
                  + (" (de Haan et al. 2019, Tables 1-3 and Figure 3)" if profile.task == "hopper" else
                     " (the key table with the Hopper rules unchanged)")),
        "task": profile.task,
        "profile": json.dumps(profile.to_dict(), default=str),
        "protocol": json.dumps(protocol_record(profile, tables, choices), default=str),
        "tables": ",".join(tables),
        "seeds": seeds,
        **({"max_seeds": int(max_seeds), "seed_targets": json.dumps(targets, sort_keys=True)} if max_seeds else {}),
        "missing_cells": len(missing),
        "versions": json.dumps(versions),
        "python": sys.version.split()[0],
    }
    return res
