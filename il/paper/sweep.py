"""The paper's experiments as a resumable sweep of cells, written to one xarray Dataset: executors and persistence.

The tables' rows and every setting come from :mod:`deconf.il.paper.protocol`. Each (cell, seed) is written to ``<out>/cells/<key>__seed<s>.nc`` as soon as it finishes
(atomically), so an interrupted sweep started again skips what is done and loses nothing.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import xarray as xr

from deconf.il.paper.cell import CellResult, run_cell
from deconf.il.paper.protocol import PROFILES, CellConfig, Profile, protocol_record, table_cells

def sweep_cells(tables: Iterable[str], only: str | None = None) -> list[CellConfig]:
    """Unique cells over tables (the expert and oracle run once), optionally filtered by key substrings."""
    seen: dict[str, CellConfig] = {}
    for t in tables:
        for c in table_cells(t):
            seen.setdefault(c.key, c)
    cells = list(seen.values())
    if only is None:
        return cells
    wanted = [w.strip() for w in only.split(",") if w.strip()]
    return [c for c in cells if any(w in c.key for w in wanted)]


def cell_path(out: Path, cell: CellConfig, seed: int) -> Path:
    return out / "cells" / f"{cell.key}__seed{seed}.nc"


def result_to_dataset(cell: CellConfig, seed: int, res: CellResult) -> xr.Dataset:
    """One (cell, seed) as a small Dataset with dims (episode,) and (iteration,)."""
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
            "mask": ((), res.mask),
            "inputs": ((), res.input_names),
        },
        attrs={"key": cell.key, "seed": seed, **{k: str(v) for k, v in asdict(cell).items()}},
    )


def _write_atomic(ds: xr.Dataset, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)


def _demos(profile: Profile, root: str | None):
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.expert import load_expert

    expert = load_expert()
    demos = generate_demonstrations(expert, profile.demo_episodes, seed=0, root=root, progress=False,
                                    max_episode_steps=profile.max_episode_steps)
    return demos, expert


def run_one(cell_fields: dict[str, Any], seed: int, profile: Profile, out: str, root: str | None) -> str:
    """Worker entry point: run one (cell, seed) and write its file; returns a one-line summary."""
    import torch

    torch.set_num_threads(1)
    cell = CellConfig(**{**cell_fields, "drop_dims": tuple(cell_fields["drop_dims"])})
    demos, expert = _demos(profile, root)
    res = run_cell(cell, demos, profile, seed=seed, expert=expert)
    path = cell_path(Path(out), cell, seed)
    _write_atomic(result_to_dataset(cell, seed, res), path)
    return f"{cell.key} seed {seed}: return {res.mean:.0f} over {len(res.returns)} episodes ({res.seconds:.0f} s)"


def run_sweep(
    tables: Sequence[str] = ("1", "2", "3"),
    *,
    seeds: int = 5,
    profile: str | Profile = "paper",
    out: str | Path = "results",
    workers: int | None = None,
    executor: str = "local",
    address: str | None = None,
    only: str | None = None,
    root: str | None = None,
    progress: bool = True,
    echo: Callable[[str], Any] = print,
) -> Path:
    """Run every missing (cell, seed) of the tables, then assemble ``<out>/results.nc``.

    Parameters
    ----------
    tables : sequence of "1", "2", "3"
    seeds : int
        Training seeds 0 .. seeds-1 per cell (the paper protocol asks for at least 5).
    profile : "smoke", "demo", "paper" or a Profile
    out : path
        Output folder: ``cells/`` (one file per finished cell and seed) and ``results.nc``.
    workers : int, optional
        Worker processes for the local executor (default: the number of CPU cores).
    executor : "local" or "ray"
        "ray" sends the cells to a Ray cluster (``address``; ``pip install deconf[ray]``).
    only : str, optional
        Run only cells whose key contains one of these comma-separated substrings (e.g. "ppca,expert").
    """
    from tqdm.auto import tqdm

    prof = PROFILES[profile] if isinstance(profile, str) else profile
    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    cells = sweep_cells(tables, only)
    todo = [(c, s) for c in cells for s in range(seeds) if not cell_path(out, c, s).exists()]
    done = len(cells) * seeds - len(todo)
    echo(f"{len(cells)} configurations x {seeds} seeds: {done} cells already done, {len(todo)} to run ({prof.name} profile)")
    _demos(prof, root)  # generate (or load) the demonstrations once, before the workers read the cache
    bar = tqdm(total=len(todo), desc="cells", disable=not progress)
    if executor == "ray":
        _run_ray(todo, prof, out, root, address, bar, progress)
    elif executor == "local":
        workers = workers or os.cpu_count() or 1
        if workers == 1:
            for c, s in todo:
                line = run_one(asdict(c), s, prof, str(out), root)
                if progress:
                    bar.write(line)
                bar.update()
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futs = [pool.submit(run_one, asdict(c), s, prof, str(out), root) for c, s in todo]
                for f in as_completed(futs):
                    line = f.result()
                    if progress:
                        bar.write(line)  # one line per finished cell above the overall bar
                    bar.update()
    else:
        raise ValueError(f"executor must be 'local' or 'ray'; got {executor!r}")
    bar.close()
    path = assemble(out, cells, seeds, tables=tables, profile=prof)
    echo(f"results: {path}")
    return path


def _run_ray(todo, prof: Profile, out: Path, root: str | None, address: str | None, bar, progress: bool) -> None:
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
        remote = ray.remote(num_cpus=1)(run_one)
        refs = [remote.remote(asdict(c), s, prof, str(out.resolve()), root) for c, s in todo]
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            for line in ray.get(ready):
                if progress:
                    bar.write(line)
            bar.update(len(ready))
    finally:
        if started:
            ray.shutdown()


def _strings_as_objects(ds: xr.Dataset) -> xr.Dataset:
    """Fixed-width numpy strings would be cut to the first config's width by concat; use Python strings."""
    return ds.assign({n: v.astype(object) for n, v in ds.data_vars.items() if v.dtype.kind == "U"})


def assemble(out: Path, cells: Sequence[CellConfig], seeds: int, *, tables: Sequence[str], profile: Profile) -> Path:
    """Stack the per-cell files into ``results.nc`` with dims (config, seed, episode, iteration)."""
    import importlib.metadata as md

    per_config = []
    for c in cells:
        parts = [_strings_as_objects(xr.open_dataset(cell_path(out, c, s), engine="h5netcdf").load())
                 for s in range(seeds)]
        ds = xr.concat(parts, dim="seed", combine_attrs="drop_conflicts")
        per_config.append(ds.assign_coords(seed=np.arange(seeds)))
    res = xr.concat(per_config, dim="config", combine_attrs="drop")
    in_table = {c.key: ",".join(t for t in tables if c.key in {x.key for x in table_cells(t)}) for c in cells}
    res = res.assign_coords(
        config=[c.key for c in cells],
        label=("config", [c.label for c in cells]),
        deconfounder=("config", [c.deconfounder for c in cells]),
        latent_dim=("config", [c.latent_dim for c in cells]),
        mask_learning=("config", [int(c.mask_learning) for c in cells]),
        drop_dims=("config", [",".join(map(str, c.drop_dims)) if c.deconfounder not in ("expert", "oracle") else "" for c in cells]),
        tables=("config", [in_table[c.key] for c in cells]),
    )
    versions = {}
    for pkg in ("deconf", "torch", "pyro-ppl", "gymnasium", "mujoco", "numpy"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    import json

    res.attrs = {
        "title": "deconf: Hopper-v5 experiments (de Haan et al. 2019, Tables 1-3 and Figure 3)",
        "profile": json.dumps(profile.to_dict(), default=str),
        "protocol": json.dumps(protocol_record(profile, tables), default=str),
        "tables": ",".join(tables),
        "seeds": seeds,
        "versions": json.dumps(versions),
        "python": sys.version.split()[0],
    }
    path = out / "results.nc"
    _write_atomic(res, path)
    return path
