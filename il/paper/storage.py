"""A sweep's folder on disk, and the one Dataset its cell files stack into.

``<out>/cells/<key>__seed<s>.nc`` holds one finished (cell, seed) (:func:`cell_path`, :func:`result_to_dataset`),
``fits/`` the factor-model fits the cells of one substitute share (:func:`fit_path`), ``choices/`` the k chosen per
dropped-dims setting (:func:`choices_path`) and ``results.nc`` the cells stacked (:func:`stack`,
:func:`assemble`). Every file is written atomically (:func:`write_atomic`), so an interrupted sweep leaves no
half-written file; :func:`restore_cells` writes the cell files back from a committed ``results.nc``.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np
import xarray as xr

from deconf.il.hidden_dims import HiddenDims
from deconf.il.paper.cell import CellResult
from deconf.il.paper.protocol import CellConfig, Choices, Profile, protocol_record, table_cells


@functools.cache
def host_id(task: str = "hopper") -> str:
    """What a cell's numbers depend on beyond its configuration: the machine (:func:`~deconf.il.paper.machine.machine_id`:
    CPU model, vector extensions, numerical libraries) and the expert's weights (e.g. ``"AMD EPYC; x86_64; flags
    3f9a0c1d; numpy 2.2.6; torch 2.13.0+cpu; mujoco 3.3.7; expert 1a2b3c4d5e6f"``).

    Training and simulation are deterministic on one machine but not across CPU models (vectorized kernels
    round differently, and Hopper's rollouts amplify the last bits), so paired comparisons pair cells of one host.
    """
    import hashlib

    from deconf.il.paper.machine import machine_id
    from deconf.il.tasks import get_task

    expert_path = get_task(task).expert_path
    expert = hashlib.sha256(expert_path.read_bytes()).hexdigest()[:12] if expert_path and expert_path.exists() else "none"
    return f"{machine_id()}; expert {expert}"


def choices_path(out: Path, drop: tuple[int, ...]) -> Path:
    return out / "choices" / f"{HiddenDims(drop).key}.json"


def fit_path(out: Path, cell: CellConfig, seed: int) -> Path:
    return out / "fits" / f"{cell.fit_key}__seed{seed}.safetensors"


def load_choices(out: Path, dims: Sequence[tuple[int, ...]]) -> dict[tuple[int, ...], Choices]:
    """The choices written by :func:`~deconf.il.paper.sweep.run_choose` for these dims (missing ones are left out)."""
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


def write_atomic(ds: xr.Dataset, path: Path) -> None:
    """Write ``ds`` to ``path`` (netCDF) through a temporary file and one rename, so no reader ever sees a
    half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)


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
            write_atomic(ds, target)
            written += 1
    return written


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
    write_atomic(res, path)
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
