"""Tables and figures rendered from a results file alone (``deconf report results.nc``).

The plotting functions draw into given axes (or a new :class:`matplotlib.figure.Figure`) and return the axes;
only :func:`write_report` saves files. Nothing here touches matplotlib's global state (no backend switch, no
pyplot).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from deconf.il.paper.protocol import PAPER, TABLE_DROPS, TITLES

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


def _report_tables(res: xr.Dataset) -> list[str]:
    return [t for t in str(res.attrs.get("tables", "1,2,3")).split(",") if t in TABLE_DROPS]


def _new_axes(nrows: int, ncols: int, figsize: tuple[float, float]) -> np.ndarray:
    from matplotlib.figure import Figure

    return Figure(figsize=figsize).subplots(nrows, ncols, squeeze=False)


def plot_curves(res: xr.Dataset, axes: Any = None) -> np.ndarray:
    """Figure 3: return of the current mask vs mask-learning iteration, one curve per deconfounder and one
    panel per table. ``axes``: one per table (default: a new figure); returns them as an array."""
    tables = _report_tables(res)
    new = axes is None
    axes = _new_axes(1, len(tables), (4.5 * len(tables), 3.4))[0] if new else np.atleast_1d(axes).ravel()
    for ax, t in zip(axes, tables):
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
    if new:
        fig = axes[0].figure
        fig.suptitle("Figure 3: mask intervention on Hopper-v5 (mean +- sd over seeds)", fontsize=10)
        fig.tight_layout()
    return axes


def plot_returns(res: xr.Dataset, axes: Any = None) -> np.ndarray:
    """Mean return and bootstrap interval per configuration, one panel per table (``axes``: one per table,
    default a new figure); returns the axes."""
    summ = summarize(res)
    tables = _report_tables(res)
    new = axes is None
    axes = _new_axes(len(tables), 1, (7, 3 + 0.28 * res.sizes["config"]))[:, 0] if new else np.atleast_1d(axes).ravel()
    for ax, t in zip(axes, tables):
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
    if new:
        axes[0].figure.tight_layout()
    return axes


def save_figure(axes: Any, path: str | Path, *, dpi: int = 120) -> Path:
    """Save the figure holding ``axes`` to ``path``."""
    path = Path(path)
    np.atleast_1d(axes).ravel()[0].figure.savefig(path, dpi=dpi)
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
    curves = save_figure(plot_curves(res), out / "figure3_mask_learning.png")
    bars = save_figure(plot_returns(res), out / "returns.png")
    (out / "RESULTS.md").write_text(f"# Results ({results.name})\n\n{md}\n\n![Figure 3]({curves.name})\n\n![returns]({bars.name})\n")
    return {"markdown": md, "files": [str(out / "RESULTS.md"), str(curves), str(bars)]}


# ---------------------------------------------------------------------------------------------- the demo
def demo_table(rows: list[dict[str, Any]], prof: Any, seed: int) -> str:
    """The demo's markdown table: one row per configuration (``rows`` from :func:`~deconf.il.paper.demo.run_demo`)."""
    lines = [
        f"Hopper-v5, 3rd state dim dropped, previous action appended (the expert and the oracle see the full state); "
        f"seed {seed}, {prof.eval_episodes} evaluation episodes per row, mean and 95% t-interval over episodes. "
        "R2: held-out R2 of the dropped dim from [x, z] (x alone: "
        f"{next((r['r2_x'] for r in rows if np.isfinite(r['r2_x'])), float('nan')):.2f}).",
        "",
        "| configuration | return | 95% interval | R2 | graph (kept inputs) | expert labels |",
        "|---|---:|---|---:|---|---:|",
    ]
    for r in rows:
        graph = ""
        if r["mask"]:
            names = r["inputs"].split(",")
            kept = [n for n, b in zip(names, r["mask"]) if b == "1"]
            graph = _groups(kept) or "(none)"
        r2 = f"{r['r2']:.2f}" if np.isfinite(r["r2"]) else ""
        q = str(r["queries"]) if r["queries"] else ""
        lines.append(f"| {r['config']} | {r['mean']:.1f} | [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {r2} | {graph} | {q} |")
    return "\n".join(lines)


def _groups(kept: list[str]) -> str:
    """Kept input names by group: ``x0..x10 (10), a_prev (3), z (8)`` -> ``state, z``."""
    parts = [("state", "x"), ("previous action", "a_prev"), ("z", "z")]
    return ", ".join(name for name, prefix in parts if any(k.startswith(prefix) for k in kept))


def plot_mask_curve(curve: np.ndarray | None, ax: Any = None, *, label: str = "mask search", eval_episodes: int = 1,
                    title: str = "Graph search") -> Any:
    """One mask-learning curve (T,) against the iteration; returns the axes (a new figure's when ``ax`` is None)."""
    new = ax is None
    if new:
        ax = _new_axes(1, 1, (5, 3.2))[0, 0]
    if curve is not None:
        ax.plot(np.arange(1, len(curve) + 1), curve, marker="o", label=label)
    ax.set_xlabel("mask-learning iteration")
    ax.set_ylabel(f"return of current mask ({eval_episodes} ep.)")
    ax.set_title(title)
    if curve is not None:
        ax.legend(loc="lower right")
    if new:
        ax.figure.tight_layout()
    return ax
