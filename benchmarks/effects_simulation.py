"""The deconfounder's effects on simulated data with known truth (issue 29): RMSE and coverage over 20 datasets.

Runs :func:`deconf.effects.simulation_study` in parts, each written to ``OUT/<part>.nc`` as it finishes (a part
already there is not run again), then merges them into ``OUT/results.nc``, ``OUT/results.json`` and the markdown
tables ``OUT/RESULTS.md`` (:func:`deconf.effects.study_table`).

Parts (n = 5000 rows, m = 50 causes, k = 2; :data:`PARTS`):

- ``identified``: binomial causes through a logit link (Wang & Blei's GWAS simulation), 20 datasets, substitutes
  from the VAE (the project's model that fits these causes best) and exact PPCA; the check on the first 3;
- ``counterexample``: linear-Gaussian causes (D'Amour 2019), 20 datasets, exact PPCA;
- ``counterexample_vae``: the same datasets 0-4 with the VAE (a flexible model escapes the collinearity by
  its approximation error alone);
- ``single_cause``: the identified setting plus a confounder of cause 0 alone, 5 datasets, the VAE.

Usage: ``python benchmarks/effects_simulation.py [--out results/effects] [--parts identified,counterexample,...]
[--fast]`` (``--fast``: 2 datasets of n = 1500, m = 20, a short VAE fit; a minute or two). Run the parts in
two processes to use two cores, e.g. ``--parts identified`` beside ``--parts counterexample,counterexample_vae,
single_cause``; the last one to finish (or ``--assemble``) writes the merged files.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

#: part -> simulation_study keyword arguments (on top of n, m, k and the VAE settings)
PARTS: dict[str, dict] = {
    "identified": {"settings": ("identified",), "n_datasets": 20, "substitutes": ("vae", "ppca"), "n_checked": 3},
    "counterexample": {"settings": ("counterexample",), "n_datasets": 20, "substitutes": ("ppca",), "n_checked": 0},
    "counterexample_vae": {"settings": ("counterexample",), "n_datasets": 5, "substitutes": ("vae",),
                           "n_checked": 0},
    "single_cause": {"settings": ("single_cause",), "n_datasets": 5, "substitutes": ("vae",), "n_checked": 0},
}
FULL = {"n": 5000, "m": 50, "k": 2, "model_kwargs": {"vae": {"progress": False}}}
FAST = {"n": 1500, "m": 20, "k": 2, "model_kwargs": {"vae": {"max_steps": 800, "progress": False}}}


def run_part(name: str, out: Path, fast: bool = False) -> Path:
    """Run one part (unless ``OUT/<name>.nc`` exists) and return its file."""
    from deconf.effects import simulation_study

    path = out / f"{name}.nc"
    if path.exists():
        return path
    kwargs = {**PARTS[name], **(FAST if fast else FULL)}
    if fast:
        kwargs["n_datasets"] = min(kwargs["n_datasets"], 2)
        kwargs["n_checked"] = min(kwargs["n_checked"], 1)
    t0 = time.perf_counter()
    ds = simulation_study(**kwargs, seed=0, progress=True)
    ds.attrs["part"] = name
    ds.attrs["seconds"] = time.perf_counter() - t0
    tmp = path.with_name(path.name + ".tmp")
    ds.to_netcdf(tmp)
    os.replace(tmp, path)
    print(f"{name}: {ds.attrs['seconds']:.0f} s -> {path}", flush=True)
    return path


def assemble(out: Path) -> str | None:
    """Merge the finished parts into results.nc, results.json and RESULTS.md; None if a part is missing."""
    import numpy as np
    import xarray as xr

    from deconf.effects import study_table

    paths = [out / f"{p}.nc" for p in PARTS]
    if not all(p.exists() for p in paths):
        return None
    parts = [xr.load_dataset(p) for p in paths]
    seconds = {d.attrs["part"]: round(float(d.attrs["seconds"]), 1) for d in parts}
    for d in parts:
        d.attrs = {}
    ds = xr.merge(parts, compat="no_conflicts", join="outer")
    order = ["naive", "oracle", "exact", "vae", "vae draws", "ppca", "ppca draws"]
    ds = ds.sel(setting=[s for s in ("identified", "counterexample", "single_cause") if s in ds["setting"].values],
                estimator=[e for e in order if e in ds["estimator"].values])
    first = parts[0]
    ds.attrs.update({"n": int(FULL["n"]), "m": int(FULL["m"]), "k": int(FULL["k"]),
                     "parts": json.dumps({k: {kk: list(v) if isinstance(v, tuple) else v for kk, v in p.items()}
                                          for k, p in PARTS.items()}),
                     "seconds": json.dumps(seconds)})
    del first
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
    (out / "results.json").write_text(json.dumps({"summary": summary, "seconds": seconds}, indent=1) + "\n")
    text = (
        "# The deconfounder's effects on simulated data (issue 29)\n\n"
        f"`python benchmarks/effects_simulation.py` (n = {FULL['n']}, m = {FULL['m']} causes, k = {FULL['k']}; "
        "datasets 0.. of each setting with seed = dataset; wall time per part in results.json). "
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
    p.add_argument("--fast", action="store_true", help="2 small datasets per part (a smoke run)")
    p.add_argument("--assemble", action="store_true", help="only merge the finished parts")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.assemble:
        for name in [q.strip() for q in args.parts.split(",") if q.strip()]:
            if name not in PARTS:
                p.error(f"unknown part {name!r}; parts: {', '.join(PARTS)}")
            run_part(name, args.out, fast=args.fast)
    text = assemble(args.out)
    print(text if text is not None else "parts still missing: " + ", ".join(
        q for q in PARTS if not (args.out / f"{q}.nc").exists()))


if __name__ == "__main__":
    main(sys.argv[1:])
