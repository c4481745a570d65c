"""Recompute the held-out check columns (``pvalue``, ``calibration``) of a results file's sequence-model cells with
today's check, leaving every other number as it is.

The sequence models' held-out check now holds out a time-aligned mask by default (the same entries of every
episode at a time index, so the Kalman covariances are shared; see the sequence models' guide), where the committed
``results/v2`` cells were checked with an i.i.d. mask. The check is a diagnostic: z, and so every return, does not
depend on it. This script refits each (sequence model, dims, k, demonstrations, seed) that has check columns, on
the same host, checks it, and verifies that the refit is the committed fit (its held-out R^2 of the hidden dims,
``r2_z``, a function of z, must match bit for bit; a cell whose host differs is skipped). Finished fits are kept in
``<results folder>/rerun_checks.json``, so an interrupted run resumes; ``results.nc`` is rewritten (atomically) at
the end with the new columns and an ``attrs["check_rerun"]`` note.

    python benchmarks/rerun_checks.py results/v2/results.nc            # all sequence-model fits with a check
    python benchmarks/rerun_checks.py results/v2/results.nc --only drop2-lgssm16
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np


def _fits(res: Any, only: str | None) -> list[tuple[str, int, list[str]]]:
    """(fit key, seed, the configs sharing it) for every sequence-model fit with finite check columns."""
    from deconf.il.paper.protocol import SEQUENCE_MODELS, CellKey

    out: dict[tuple[str, int], list[str]] = {}
    for config in map(str, res["config"].values):
        key = CellKey.parse(config)
        if key.deconfounder not in SEQUENCE_MODELS:
            continue
        fit = str(replace(key, how="", prev_action=True))  # as CellConfig.fit_key names the shared fit
        if only and not any(s.strip() and s.strip() in fit for s in only.split(",")):
            continue
        for s in map(int, res["seed"].values):
            if np.isfinite(float(res["pvalue"].sel(config=config, seed=s))):
                out.setdefault((fit, s), []).append(config)
    return [(f, s, cs) for (f, s), cs in sorted(out.items())]


def rerun(path: str | Path, only: str | None = None, echo: Any = print, root: str | None = None) -> Path:
    """Recompute the check columns of ``path`` (a study results file) and rewrite it; returns the path. ``root``:
    where the demonstrations are cached (default: the study's cache)."""
    import torch

    from deconf.il.paper.cell import fit_substitute, substitute_r2
    from deconf.il.paper.protocol import PROFILES, CellConfig, CellKey
    from deconf.il.paper.report import open_results
    from deconf.il.paper.storage import host_id, write_atomic
    from deconf.il.paper.sweep import _demos

    torch.set_num_threads(1)
    path = Path(path)
    res = open_results(path).load()
    prof = PROFILES[json.loads(res.attrs["profile"])["name"]]
    here = host_id(prof.task)
    state = path.with_name("rerun_checks.json")
    done: dict[str, Any] = json.loads(state.read_text()) if state.exists() else {}
    todo = _fits(res, only)
    echo(f"{len(todo)} fits with check columns in {path}; {sum(f'{f}__seed{s}' in done for f, s, _ in todo)} done")
    for fit, seed, configs in todo:
        name = f"{fit}__seed{seed}"
        if name in done:
            continue
        hosts = {str(res["host"].sel(config=c, seed=seed).values) for c in configs}
        if hosts != {here}:
            echo(f"{name}: skipped, written on {sorted(hosts)}, this host is {here!r}")
            continue
        key = CellKey.parse(fit)
        cell = CellConfig(key.hidden, key.deconfounder, key.latent_dim, demos=key.demos)
        demos, _ = _demos(prof, root, cell.demos)
        t0 = time.perf_counter()
        sub, check = fit_substitute(cell, demos, prof, seed=seed)
        r2 = substitute_r2(sub, demos, cell.hidden)["r2_z"]
        stored = float(res["r2_z"].sel(config=configs[0], seed=seed))
        if r2 != stored:
            raise RuntimeError(f"{name}: the refit is not the committed fit (r2_z {r2!r} against {stored!r}); "
                               "its check columns are left as they are")
        done[name] = {**check, "configs": configs, "seconds": time.perf_counter() - t0,
                      "old": {"pvalue": float(res["pvalue"].sel(config=configs[0], seed=seed)),
                              "calibration": float(res["calibration"].sel(config=configs[0], seed=seed))}}
        tmp = state.with_suffix(".tmp")
        tmp.write_text(json.dumps(done, indent=1))
        tmp.replace(state)
        echo(f"{name}: p {done[name]['old']['pvalue']:.3f} -> {check['pvalue']:.3f}, KS "
             f"{done[name]['old']['calibration']:.3f} -> {check['calibration']:.3f} ({done[name]['seconds']:.0f} s)")
    for name, entry in done.items():
        seed = int(name.rsplit("__seed", 1)[1])
        for c in entry["configs"]:
            for var in ("pvalue", "calibration"):
                res[var].loc[{"config": c, "seed": seed}] = entry[var]
    res.attrs["check_rerun"] = (f"pvalue and calibration of {len(done)} sequence-model fits recomputed with the "
                                "time-aligned held-out mask (benchmarks/rerun_checks.py; returns and z unchanged)")
    write_atomic(res, path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--only", default=None, help="comma-separated substrings of the fits to redo")
    args = ap.parse_args()
    rerun(args.results, args.only)


if __name__ == "__main__":
    main()
