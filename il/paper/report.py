"""The report of a results file (``deconf report results.nc``): :func:`open_results` loads and checks the file,
:func:`write_report` renders RESULTS.md with the tables (:mod:`deconf.il.paper.tables`) and the PNG figures
(:mod:`deconf.il.paper.figures`).

The names of those two modules are importable from here as well (``from deconf.il.paper.report import
markdown_tables, plot_curves``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from deconf.il.paper.figures import (  # noqa: F401 - re-exported: the report's figures
    DEMO_SHORT, plot_curves, plot_demo, plot_demo_counts, plot_r2, plot_returns, save_figure,
)
from deconf.il.paper.tables import (  # noqa: F401 - re-exported: the report's tables
    DEMO_REMEDIES, _attr, _report_tables, _title, bootstrap_ci, demo_sentence, demo_table, demo_verdict,
    markdown_beside, markdown_cost, markdown_power, markdown_summary, markdown_tables, paired_differences, power_table, summarize,
    table_rows,
)


#: what :func:`open_results` requires of a results file (written by :func:`deconf.il.paper.storage.assemble`)
REQUIRED = ("returns", "curve", "pvalue", "calibration", "r2_z", "r2_x", "mask", "inputs", "label", "tables",
            "mask_learning")


def open_results(results: str | Path) -> xr.Dataset:
    """Load a results.nc file; ``ValueError`` naming the file if it is unreadable or not a results file."""
    results = Path(results)
    if not results.is_file():
        raise FileNotFoundError(f"{results}: no such file")
    try:
        res = xr.open_dataset(results, engine="h5netcdf").load()
    except Exception as e:  # noqa: BLE001 - h5py/netCDF errors never name the file
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{results} is not a readable netCDF file ({first})") from None
    missing = [v for v in REQUIRED if v not in res.variables]
    if missing or "config" not in res.dims:
        raise ValueError(
            f"{results} is not a results file written by `deconf experiment` (it lacks {', '.join(missing) or 'config'}"
            f"; it has {', '.join(map(str, res.data_vars)) or 'no variables'})"
        )
    return res


def write_report(results: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Render RESULTS.md and PNG figures from ``results`` (a results.nc file) into ``out_dir`` (default: the
    results file's folder)."""
    results = Path(results)
    res = open_results(results)
    out = Path(out_dir) if out_dir is not None else results.parent
    out.mkdir(parents=True, exist_ok=True)
    md = markdown_tables(res, results)
    figs = [("Figure 3: mask learning", save_figure(plot_curves(res), out / "figure3_mask_learning.png"))]
    for t in _report_tables(res):
        figs.append((_title(res, t), save_figure(plot_returns(res, table=t), out / f"returns_table{t}.png")))
    if any(_attr(res, "drop_dims", "").values()) and np.isfinite(summarize(res).r2_xz).any():
        figs.append(("R2 of the dropped dims", save_figure(plot_r2(res), out / "r2.png")))
    if "4" in _report_tables(res):
        figs.append(("demonstrations count", save_figure(plot_demo_counts(res), out / "demo_counts.png")))
    images = "\n\n".join(f"![{name}]({path.name})" for name, path in figs)

    choices = {f.stem: json.loads(f.read_text()).get("seconds", np.nan)
               for f in sorted((results.parent / "choices").glob("*.json"))}
    cost = markdown_cost(res, choices) if "seconds" in res else ""
    summary = markdown_summary(res)
    if summary:
        summary = ("## Summary: Tables 1-3 side by side\n\nMean return over seeds [95% bootstrap CI] (seeds done); "
                   "mask rows: the graph-conditioned policy at its chosen graph / the plain BC refitted on the "
                   f"refit graph's inputs.\n\n{summary}\n\n## The tables\n\n")
    power = markdown_power(res)
    power = f"## Power\n\n{power}\n\n" if power else ""
    (out / "RESULTS.md").write_text(f"# Results ({results.name})\n\n{summary}{md}\n\n{power}## Cost\n\n{cost}\n\n"
                                    f"{images}\n")
    return {"markdown": md, "files": [str(out / "RESULTS.md")] + [str(p) for _, p in figs]}
