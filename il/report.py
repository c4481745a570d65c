"""Tables and figures rendered from a results file alone (``deconf report results.nc``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from deconf.il.sweep import TABLE_DROPS

#: the paper's numbers that the issue quotes (de Haan et al. 2019; one evaluation episode each)
PAPER = {
    ("1", "drop2-vae1-mask"): 1540.6,
    ("2", "drop1-vae1-mask"): 1666.7,
    ("3", "drop2_3-ppca2-mask"): 1363.8,
}
TITLES = {"1": "Table 1: 3rd state dim dropped", "2": "Table 2: 2nd state dim dropped",
          "3": "Table 3: 3rd and 4th state dims dropped, mask learning"}


def bootstrap_ci(values: np.ndarray, *, level: float = 0.95, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (s,), resampling seeds."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 2:
        return (float(v.mean()) if len(v) else np.nan,) * 2
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), size=(n_boot, len(v)))].mean(1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def summarize(res: xr.Dataset) -> xr.Dataset:
    """Per config: mean return over seeds (each seed averaged over its episodes) and a bootstrap CI."""
    seed_means = res["returns"].mean("episode")
    lo, hi = zip(*(bootstrap_ci(seed_means.sel(config=c).values) for c in res.config.values))
    return xr.Dataset(
        {
            "mean": seed_means.mean("seed"),
            "ci_low": ("config", np.array(lo)),
            "ci_high": ("config", np.array(hi)),
            "seed_sd": seed_means.std("seed", ddof=1) if res.sizes["seed"] > 1 else seed_means.mean("seed") * np.nan,
            "pvalue": res["pvalue"].mean("seed"),
            "calibration": res["calibration"].mean("seed"),
            "r2_z": res["r2_z"].mean("seed"),
            "r2_x": res["r2_x"].mean("seed"),
            # files written before the sequence models have no R^2 of [x, z]
            "r2_xz": res["r2_xz"].mean("seed") if "r2_xz" in res else res["r2_x"].mean("seed") * np.nan,
        },
        coords={k: res[k] for k in ("label", "tables")},
    )


def _fmt(v: float, nd: int = 1) -> str:
    return "" if not np.isfinite(v) else f"{v:.{nd}f}"


def _masks(res: xr.Dataset, config: str) -> str:
    masks = [str(m) for m in res["mask"].sel(config=config).values if str(m)]
    if not masks:
        return ""
    names = str(res["inputs"].sel(config=config).values[0]).split(",")
    vals, counts = np.unique(masks, return_counts=True)
    best = vals[np.argmax(counts)]
    kept = [n for n, b in zip(names, best) if b == "1"]
    return f"{', '.join(kept) or '(none)'} ({counts.max()}/{len(masks)})"


def markdown_tables(res: xr.Dataset) -> str:
    """Markdown for every table in the results file."""
    summ = summarize(res)
    n_seeds, n_ep = res.sizes["seed"], res.sizes["episode"]
    out = [f"Each cell: {n_seeds} training seeds x {n_ep} evaluation episodes; mean over seeds and a 95% "
           "percentile-bootstrap interval over the seeds' mean returns. p: the factor model's held-out "
           "predictive-check p-value and KS: the KS distance of its per-row p-values from uniform (means over seeds; "
           "about 0.02 for a well-specified model). R2: held-out R^2 with which z (or x alone) linearly "
           "predicts the dropped dims, R2(x,z) that of [x, z]. Mask: the most common learned mask (kept inputs).", ""]
    for t in str(res.attrs.get("tables", "1,2,3")).split(","):
        rows = [c for c in res.config.values if t in str(summ["tables"].sel(config=c).values).split(",")]
        if not rows:
            continue
        out += [f"### {TITLES.get(t, 'Table ' + t)}", "",
                "| configuration | return | 95% CI | paper | p | KS | R2(z) | R2(x) | R2(x,z) | mask |",
                "|---|---:|---|---:|---:|---:|---:|---:|---:|---|"]
        for c in rows:
            s = summ.sel(config=c)
            paper = PAPER.get((t, str(c)))
            out.append(
                f"| {s.label.item()} | {_fmt(float(s['mean']))} | [{_fmt(float(s.ci_low))}, {_fmt(float(s.ci_high))}] "
                f"| {'' if paper is None else paper} | {_fmt(float(s.pvalue), 2)} | {_fmt(float(s.calibration), 2)} "
                f"| {_fmt(float(s.r2_z), 2)} "
                f"| {_fmt(float(s.r2_x), 2)} | {_fmt(float(s.r2_xz), 2)} | {_masks(res, c)} |"
            )
        out.append("")
    return "\n".join(out)


def plot_curves(res: xr.Dataset, path: str | Path) -> Path:
    """Figure 3: return of the current mask vs mask-learning iteration, one curve per deconfounder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = [t for t in str(res.attrs.get("tables", "1,2,3")).split(",") if t in TABLE_DROPS]
    fig, axes = plt.subplots(1, len(tables), figsize=(4.5 * len(tables), 3.4), squeeze=False)
    for ax, t in zip(axes[0], tables):
        for c in res.config.values:
            if not int(res.mask_learning.sel(config=c)) or t not in str(res.tables.sel(config=c).values).split(","):
                continue
            curve = res["curve"].sel(config=c)  # (seed, iteration)
            if not np.isfinite(curve).any():
                continue
            it = np.arange(1, curve.sizes["iteration"] + 1)
            m = curve.mean("seed").values
            sd = curve.std("seed").values if curve.sizes["seed"] > 1 else np.zeros_like(m)
            ax.plot(it, m, label=str(res.label.sel(config=c).values).split(",")[0])
            ax.fill_between(it, m - sd, m + sd, alpha=0.15)
        ax.set_title(TITLES.get(t, t).split(":")[1].strip() if ":" in TITLES.get(t, "") else t, fontsize=9)
        ax.set_xlabel("mask-learning iteration")
        ax.set_ylabel("return of current mask")
        ax.legend(fontsize=7)
    fig.suptitle("Figure 3: mask intervention on Hopper-v5 (mean +- sd over seeds)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_returns(res: xr.Dataset, path: str | Path) -> Path:
    """Mean return and bootstrap interval per configuration, one panel per table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summ = summarize(res)
    tables = [t for t in str(res.attrs.get("tables", "1,2,3")).split(",") if t in TABLE_DROPS]
    fig, axes = plt.subplots(len(tables), 1, figsize=(7, 3 + 0.28 * res.sizes["config"]), squeeze=False)
    for ax, t in zip(axes[:, 0], tables):
        rows = [c for c in res.config.values if t in str(summ.tables.sel(config=c).values).split(",")]
        y = np.arange(len(rows))
        m = np.array([float(summ["mean"].sel(config=c)) for c in rows])
        lo = np.array([float(summ.ci_low.sel(config=c)) for c in rows])
        hi = np.array([float(summ.ci_high.sel(config=c)) for c in rows])
        ax.errorbar(m, y, xerr=[m - lo, hi - m], fmt="o", capsize=3)
        ax.set_yticks(y, [str(summ.label.sel(config=c).values) for c in rows], fontsize=7)
        ax.invert_yaxis()
        ax.set_title(TITLES.get(t, t), fontsize=9)
        ax.set_xlabel("return")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


#: what :func:`open_results` requires of a results file (written by :func:`deconf.il.sweep.assemble`)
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
    md = markdown_tables(res)
    curves = plot_curves(res, out / "figure3_mask_learning.png")
    bars = plot_returns(res, out / "returns.png")
    (out / "RESULTS.md").write_text(f"# Results ({results.name})\n\n{md}\n\n![Figure 3]({curves.name})\n\n![returns]({bars.name})\n")
    return {"markdown": md, "files": [str(out / "RESULTS.md"), str(curves), str(bars)]}
