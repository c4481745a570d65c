"""The deconfounder's effects on simulated data with known truth: RMSE and coverage over 20 datasets.

Runs :func:`deconf.effects.simulation_study` one dataset at a time; each job (part, dataset) is written to
``OUT/parts/<part>-<dataset>.nc`` when it finishes, so a run resumes where it stopped and several processes share the
jobs (a job being run is marked by a ``.lock`` file). When every job is done, the parts are merged into
``OUT/results.nc``, ``OUT/results.json`` and the markdown tables ``OUT/RESULTS.md``
(:func:`deconf.effects.study_table`).

Parts (n = 5000 rows, m = 50 causes, k = 2; :data:`PARTS`):

- ``identified``: binomial causes through a logit link (Wang & Blei's GWAS simulation), 20 datasets, substitutes
  from the VAE (of the project's models the one that fits these causes) and exact PPCA; the check on datasets 0-1;
- ``counterexample``: linear-Gaussian causes (D'Amour 2019), 20 datasets, exact PPCA;
- ``counterexample_vae``: the same datasets 0-2 with the VAE (a flexible model escapes the collinearity through
  its approximation error alone);
- ``single_cause``: the identified setting plus a confounder of cause 0 alone, datasets 0-2, the VAE.

Usage: ``python benchmarks/effects_simulation.py [--out results/effects] [--parts identified,...] [--fast]``
(``--fast``: 2 datasets of n = 1500, m = 20 per part and a short VAE fit, into ``OUT/fast``). Start it twice to
use two cores; the process that finishes the last job writes the merged files (or run it with ``--assemble``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

#: part -> simulation_study keyword arguments (on top of n, m, k and the VAE settings) and its datasets
PARTS: dict[str, dict] = {
    "identified": {"settings": ("identified",), "datasets": 20, "substitutes": ("vae", "ppca"), "n_checked": 2},
    "counterexample": {"settings": ("counterexample",), "datasets": 20, "substitutes": ("ppca",), "n_checked": 0},
    "counterexample_vae": {"settings": ("counterexample",), "datasets": 3, "substitutes": ("vae",), "n_checked": 0},
    "single_cause": {"settings": ("single_cause",), "datasets": 3, "substitutes": ("vae",), "n_checked": 0},
}
FULL = {"n": 5000, "m": 50, "k": 2, "model_kwargs": {"vae": {"progress": False}}}
FAST = {"n": 1500, "m": 20, "k": 2, "model_kwargs": {"vae": {"max_steps": 800, "progress": False}}}


def jobs(parts: list[str], fast: bool) -> list[tuple[str, int]]:
    """(part, dataset) pairs, dataset by dataset across the parts (so every part has results early)."""
    most = max(PARTS[p]["datasets"] for p in parts)
    count = {p: min(PARTS[p]["datasets"], 2) if fast else PARTS[p]["datasets"] for p in parts}
    return [(p, d) for d in range(most) for p in parts if d < count[p]]


def run_job(part: str, d: int, out: Path, fast: bool = False) -> Path | None:
    """Run one dataset of one part unless it is done or taken; returns its file (None when taken)."""
    from deconf.effects import simulation_study

    folder = out / "parts"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{part}-{d}.nc"
    lock = path.with_suffix(".lock")
    if path.exists():
        return path
    try:
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return None
    try:
        spec = {k: v for k, v in PARTS[part].items() if k != "datasets"}
        t0 = time.perf_counter()
        ds = simulation_study(**spec, **(FAST if fast else FULL), datasets=[d], seed=0, progress=True)
        ds.attrs = {"part": part, "seconds": time.perf_counter() - t0}
        tmp = path.with_name(path.name + ".tmp")
        ds.to_netcdf(tmp)
        os.replace(tmp, path)
        print(f"{part} dataset {d}: {ds.attrs['seconds']:.0f} s -> {path}", flush=True)
    finally:
        lock.unlink(missing_ok=True)
    return path


def merge_parts(parts: list[Any]) -> Any:
    """The parts (datasets loaded from netCDF) as one dataset. Their encodings are dropped first: a loaded part's
    string width (e.g. '<U10' for "identified") would otherwise truncate the other parts' longer names on write."""
    import xarray as xr

    for d in parts:
        for v in d.variables.values():
            v.encoding = {}
    return xr.merge(parts, compat="no_conflicts", join="outer")


def assemble(out: Path, fast: bool = False) -> str | None:
    """Merge the finished jobs into results.nc, results.json and RESULTS.md; None while a job is missing."""
    import numpy as np
    import xarray as xr

    from deconf.effects import study_table

    todo = jobs(list(PARTS), fast)
    paths = [out / "parts" / f"{p}-{d}.nc" for p, d in todo]
    if not all(p.exists() for p in paths):
        return None
    parts = [xr.load_dataset(p) for p in paths]
    seconds: dict[str, float] = {}
    for d in parts:
        seconds[d.attrs["part"]] = round(seconds.get(d.attrs["part"], 0.0) + float(d.attrs["seconds"]), 1)
        d.attrs = {}
    ds = merge_parts(parts)
    order = ["naive", "oracle", "exact", "vae", "vae draws", "ppca", "ppca draws"]
    ds = ds.sel(setting=[s for s in ("identified", "counterexample", "single_cause") if s in ds["setting"].values],
                estimator=[e for e in order if e in ds["estimator"].values])
    size = FAST if fast else FULL
    ds.attrs.update({"n": int(size["n"]), "m": int(size["m"]), "k": int(size["k"]),
                     "parts": json.dumps({k: {kk: list(v) if isinstance(v, tuple) else v for kk, v in p.items()}
                                          for k, p in PARTS.items()}),
                     "seconds": json.dumps(seconds)})
    tmp = out / "results.nc.tmp"
    ds.to_netcdf(tmp)
    os.replace(tmp, out / "results.nc")
    table = study_table(ds)
    summary = {}
    for s in ds["setting"].values:
        for o in ds["outcome"].values:
            for e in ds["estimator"].values:
                c = ds.sel(setting=s, outcome=o, estimator=e)
                if not np.isfinite(c["refused"].values).any():
                    continue
                summary[f"{s}/{o}/{e}"] = {
                    "rmse": _nan(np.nanmean(c["rmse"].values)), "coverage": _nan(np.nanmean(c["coverage"].values)),
                    "refused": int(np.nansum(c["refused"].values)),
                    "datasets": int(np.isfinite(c["refused"].values).sum()),
                }
    datasets = {p: int(PARTS[p]["datasets"]) for p in PARTS}
    (out / "results.json").write_text(json.dumps({"summary": summary, "datasets": datasets, "seconds": seconds},
                                                 indent=1) + "\n")
    text = (
        "# The deconfounder's effects on simulated data\n\n"
        f"`python benchmarks/effects_simulation.py` (n = {size['n']}, m = {size['m']} causes, k = {size['k']}; "
        "dataset d of each setting has seed d; the datasets per part and the wall time per part (CPU shared with "
        "other jobs) are in results.json). "
        "RMSE over the m effects, mean ± standard error over datasets; coverage: the mean fraction of true "
        "effects inside the 95% intervals; refused: designs refused as collinear; check passed: calibration "
        "p-value >= 0.05 (the check runs on the first datasets only). Estimators: naive (causes only), oracle "
        "(the true Z as covariate), exact (E[Z | causes] under the true factor model, by quadrature), vae / ppca "
        "(deconf.estimate_effects with that factor model), '... draws' (the average over posterior draws of Z "
        "of the coefficients, Wang & Blei's estimator).\n\n" + table + "\n"
    )
    (out / "RESULTS.md").write_text(text)
    return text


def _nan(v: float) -> float | None:
    import math

    return None if not math.isfinite(v) else round(float(v), 5)


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("results/effects"))
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated parts of {', '.join(PARTS)}")
    p.add_argument("--fast", action="store_true", help="2 small datasets per part (a smoke run), into OUT/fast")
    p.add_argument("--assemble", action="store_true", help="only merge the finished jobs")
    args = p.parse_args(argv)
    parts = [q.strip() for q in args.parts.split(",") if q.strip()]
    unknown = [q for q in parts if q not in PARTS]
    if unknown:
        p.error(f"unknown parts {unknown}; parts: {', '.join(PARTS)}")
    import torch

    torch.set_num_threads(1)
    out = args.out / "fast" if args.fast else args.out
    out.mkdir(parents=True, exist_ok=True)
    if not args.assemble:
        for part, d in jobs(parts, args.fast):
            run_job(part, d, out, fast=args.fast)
    text = assemble(out, fast=args.fast)
    missing = [f"{q}-{d}" for q, d in jobs(list(PARTS), args.fast) if not (out / "parts" / f"{q}-{d}.nc").exists()]
    print(text if text is not None else "jobs not finished yet (or running elsewhere): " + ", ".join(missing))


if __name__ == "__main__":
    main(sys.argv[1:])
