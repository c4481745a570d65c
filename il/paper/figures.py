"""The figures of a results file and of the demo, drawn with matplotlib from the numbers of
:mod:`deconf.il.paper.tables`.

The plotting functions draw into given axes (or a new :class:`matplotlib.figure.Figure`) and return the axes;
only :func:`save_figure` writes a file. Nothing here touches matplotlib's global state (no backend switch, no
pyplot).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from deconf.il.hidden_dims import HiddenDims
from deconf.il.paper.protocol import MODEL_VARIANTS, SEQUENCE_MODELS, STATIC_MODELS
from deconf.il.paper.tables import (
    _attr, _paired, _report_tables, _tables_of, _title, demo_verdict, summarize, table_rows,
)


def _new_axes(nrows: int, ncols: int, figsize: tuple[float, float]) -> np.ndarray:
    from matplotlib.figure import Figure

    return Figure(figsize=figsize).subplots(nrows, ncols, squeeze=False)


def plot_curves(res: xr.Dataset, axes: Any = None) -> np.ndarray:
    """Figure 3: return of the current mask vs mask-learning iteration, one curve per mask-learning row; panels:
    one per (table, mode) with mask learning. ``axes``: as many (default: a new figure, one row per table and a
    column per mode, unused cells hidden); returns the panels' axes."""
    modes, demos, drops = _attr(res, "mask_mode", "policy"), _attr(res, "demos", 0), _attr(res, "drop_dims", "")
    default_demos = _default_demos(res)
    panels = [(t, m) for t in _report_tables(res) for m in ("policy", "expert")
              if any(int(res.mask_learning.sel(config=c)) and (modes[c] or "policy") == m for c in table_rows(res, t))]
    panels = panels or [(t, "policy") for t in _report_tables(res)[:1]]
    new = axes is None
    if new:
        from matplotlib.ticker import MaxNLocator

        rows = list(dict.fromkeys(t for t, _ in panels))
        cols = list(dict.fromkeys(m for _, m in panels))
        grid = _new_axes(len(rows), len(cols), (5.0 * len(cols), 3.2 * len(rows)))
        for ax in grid.ravel():
            ax.set_visible(False)
        axes = np.array([grid[rows.index(t), cols.index(m)] for t, m in panels])
        for ax in axes:
            ax.set_visible(True)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    else:
        axes = np.atleast_1d(axes).ravel()
    for ax, (t, mode) in zip(axes, panels):
        for c in table_rows(res, t):
            if not int(res.mask_learning.sel(config=c)) or (modes[c] or "policy") != mode:
                continue
            curve = res["curve"].sel(config=c)  # (seed, iteration)
            keep = np.isfinite(curve).any("seed").values
            if not keep.any():
                continue
            it = np.arange(1, curve.sizes["iteration"] + 1)[keep]
            m = curve.mean("seed").values[keep]
            sd = curve.std("seed").values[keep] if curve.sizes["seed"] > 1 else np.zeros_like(m)
            name = str(res.label.sel(config=c).values).split(",")[0]
            if t == "4":  # the setting and the demonstrations count tell this table's curves apart
                if str(drops[c]) and not name.startswith("full state"):
                    name = f"{_dims_name(drops[c])} dropped, {name}"
                name += f", {demos[c] or default_demos} demos"
            ax.plot(it, m, marker=".", label=name)
            ax.fill_between(it, m - sd, m + sd, alpha=0.15)
        title = _title(res, t).split(":", 1)[1].strip() if ":" in _title(res, t) else t
        ax.set_title(f"{title}\n{'policy execution' if mode == 'policy' else 'expert query'}", fontsize=8)
        ax.set_xlabel("mask-learning iteration")
        ax.set_ylabel("return of the current mode graph")  # both modes: the mask search's own evaluations
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    if new:
        fig = axes[0].figure
        env_id = json.loads(res.attrs.get("protocol", "{}")).get("task", {}).get("env_id", "Hopper-v5")
        fig.suptitle(f"Figure 3: mask intervention on {env_id} (mean +- sd over seeds)", fontsize=10)
        fig.tight_layout()
    return axes


def plot_returns(res: xr.Dataset, axes: Any = None, *, table: str | None = None) -> np.ndarray:
    """Mean return and bootstrap interval per configuration (refits as open markers), one panel per table, or
    only ``table``; ``axes``: one per panel (default a new figure); returns the axes."""
    summ = summarize(res)
    tables = [table] if table is not None else _report_tables(res)
    n_rows = max(len(table_rows(res, t)) for t in tables)
    new = axes is None
    axes = _new_axes(len(tables), 1, (7.5, 1.5 + 0.27 * n_rows * len(tables)))[:, 0] if new else np.atleast_1d(axes).ravel()
    expert = [float(summ["mean"].sel(config="expert"))] if "expert" in res.config.values else []
    for ax, t in zip(axes, tables):
        rows = table_rows(res, t)
        y = np.arange(len(rows))
        for var, lo_, hi_, fmt, lab in (("mean", "ci_low", "ci_high", "o", "policy"),
                                        ("refit_mean", "refit_ci_low", "refit_ci_high", "s", "refit on the kept inputs")):
            m = np.array([float(summ[var].sel(config=c)) for c in rows])
            if not np.isfinite(m).any():
                continue
            lo = np.array([float(summ[lo_].sel(config=c)) for c in rows])
            hi = np.array([float(summ[hi_].sel(config=c)) for c in rows])
            off = 0.0 if var == "mean" else 0.25
            ax.errorbar(m, y + off, xerr=[np.nan_to_num(m - lo), np.nan_to_num(hi - m)], fmt=fmt, capsize=2, ms=4,
                        mfc="none" if var != "mean" else None, label=lab)
        if expert:
            ax.axvline(expert[0], color="0.6", lw=0.8, ls="--")
        ax.set_yticks(y, [str(summ.label.sel(config=c).values) for c in rows], fontsize=6)
        ax.invert_yaxis()
        ax.set_title(_title(res, t), fontsize=9)
        ax.set_xlabel("return (mean over seeds, 95% bootstrap CI" + ("; dashed: expert)" if expert else ")"))
        ax.legend(fontsize=6, loc="best")
    if new:
        axes[0].figure.tight_layout()
    return axes


def _default_demos(res: xr.Dataset) -> int:
    """The profile's demonstration count, which a cell with ``demos == 0`` used (0 if the file does not say)."""
    return int(json.loads(res.attrs.get("profile", "{}")).get("demo_episodes", 0))


def _dims_name(drop_dims: str) -> str:
    """A results file's ``drop_dims`` ("2", "2,3"; 0-based) as the tables name them: "3rd", "3rd+4th"."""
    return HiddenDims.parse(drop_dims).label


def plot_r2(res: xr.Dataset, ax: Any = None) -> Any:
    """Held-out R^2 of the dropped dims from [x, z] per model (static vs sequence) and dropped-dims setting, with
    the kept state alone (x) and the history control for reference; returns the axes."""
    summ = summarize(res)
    dec, mask, drop = _attr(res, "deconfounder", ""), _attr(res, "mask_learning", 0), _attr(res, "drop_dims", "")
    k = _attr(res, "latent_dim", 0)
    order = ["history", *STATIC_MODELS, *SEQUENCE_MODELS, *MODEL_VARIANTS, "random"]
    TABLES = _tables_of(res)
    table_order = [",".join(map(str, TABLES[t].drop_dims)) for t in sorted(TABLES) if TABLES[t].drop_dims is not None]
    settings = sorted({drop[c] for c in dec if drop[c] and dec[c] in order},
                      key=lambda d: (table_order.index(d) if d in table_order else len(table_order), d))
    new = ax is None
    if new:
        ax = _new_axes(1, 1, (7.5, 3.4))[0, 0]
    width = 0.8 / max(len(order), 1)
    for i, m in enumerate(order):
        vals = []
        for d in settings:
            cand = [c for c in dec if dec[c] == m and drop[c] == d and not mask[c]]
            cand.sort(key=lambda c: -k[c])  # the chosen (largest) k of the row set
            vals.append(float(summ.r2_xz.sel(config=cand[0])) if cand else np.nan)
        color = "C1" if m in (*SEQUENCE_MODELS, *MODEL_VARIANTS) else ("0.5" if m in ("history", "random") else "C0")
        ax.bar(np.arange(len(settings)) + (i - len(order) / 2) * width, vals, width, color=color, edgecolor="k", lw=0.3)
        for j, v in enumerate(vals):
            if np.isfinite(v):
                ax.text(j + (i - len(order) / 2) * width, v + 0.01, m, rotation=90, fontsize=5, ha="center", va="bottom")
    for j, d in enumerate(settings):
        x_only = [float(summ.r2_x.sel(config=c)) for c in dec if drop[c] == d and np.isfinite(float(summ.r2_x.sel(config=c)))]
        if x_only:
            ax.hlines(np.mean(x_only), j - 0.45, j + 0.45, color="k", ls=":", lw=1)
    ax.set_xticks(np.arange(len(settings)), [f"{_dims_name(d)} state dim{'s' * (',' in d)} dropped" for d in settings])
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("held-out R2 of the dropped dims from [x, z]")
    ax.set_title("Can z recover the hidden dims? blue: static, orange: sequence, grey: controls; dotted: x alone",
                 fontsize=8)
    if new:
        ax.figure.tight_layout()
    return ax


def plot_demo_counts(res: xr.Dataset, ax: Any = None, *, table: str = "4") -> Any:
    """Return vs number of demonstrations for the rows of the demonstrations-count table (a mask row by its refit,
    the final policy); returns the axes."""
    summ = summarize(res)
    rows = table_rows(res, table)
    demos, drops = _attr(res, "demos", 0), _attr(res, "drop_dims", "")
    default_demos = _default_demos(res)
    new = ax is None
    if new:
        ax = _new_axes(1, 1, (6.5, 3.8))[0, 0]
    series: dict[str, list[str]] = {}
    for c in rows:
        if c == "expert":
            continue
        name = str(res.label.sel(config=c).values).split(f", {demos[c]} demos")[0]
        if str(drops[c]) and not name.startswith("full state") and "oracle" not in name:
            name = f"{_dims_name(drops[c])} dropped, {name}"
        series.setdefault(name, []).append(c)
    counts = sorted({demos[c] or default_demos for cs in series.values() for c in cs})
    for i, (name, cs) in enumerate(series.items()):
        cs = sorted(cs, key=lambda c: demos[c] or default_demos)
        n = np.array([demos[c] or default_demos for c in cs], dtype=float)
        refit = all(np.isfinite(float(summ.refit_mean.sel(config=c))) for c in cs)
        pre = "refit_" if refit else ""
        m = np.array([float(summ[f"{pre}mean"].sel(config=c)) for c in cs])
        lo = np.array([float(summ[f"{pre}ci_low"].sel(config=c)) for c in cs])
        hi = np.array([float(summ[f"{pre}ci_high"].sel(config=c)) for c in cs])
        shift = 1 + 0.02 * (i - (len(series) - 1) / 2)  # side by side on the log axis, so the intervals do not hide
        ax.errorbar(n * shift, m, yerr=[np.nan_to_num(m - lo), np.nan_to_num(hi - m)], marker="o", capsize=2,
                    label=name + (", refit" if refit else ""))
    if "expert" in rows:
        ax.axhline(float(summ["mean"].sel(config="expert")), color="0.6", ls="--", lw=0.8, label="expert")
    ax.set_xscale("log")
    if counts:
        ax.set_xticks(counts, [str(c) for c in counts])
        ax.minorticks_off()
    ax.set_xlabel("demonstration episodes")
    ax.set_ylabel("return (mean over seeds, 95% CI)")
    ax.set_title(_title(res, table), fontsize=9)
    ax.legend(fontsize=6)
    if new:
        ax.figure.tight_layout()
    return ax


def save_figure(axes: Any, path: str | Path, *, dpi: int = 120) -> Path:
    """Save the figure holding ``axes`` to ``path``."""
    path = Path(path)
    np.atleast_1d(axes).ravel()[0].figure.savefig(path, dpi=dpi)
    return path


# ---------------------------------------------------------------------------------------------- the demo
#: the demo figure's short row names, by row key
DEMO_SHORT = {"expert": "expert", "oracle": "BC, full state", "bc": "plain BC", "bc_z": "BC + z",
              "search": "BC, inputs chosen\nby expert queries", "refit": "BC retrained on\nthe chosen inputs"}


def plot_demo(rows: list[dict[str, Any]], axes: Any = None, *, title: str = "Hopper-v5, thigh angle hidden") -> Any:
    """The demo's figure: each row's return with its 95% interval (left), and each policy's difference to plain BC
    per episode with its paired 95% interval (right; green: the interval excludes 0 above, red: below).

    Returns the two axes (a new figure's when ``axes`` is None).
    """
    new = axes is None
    if new:
        axes = _new_axes(1, 2, (10, 3.8))[0]
    left, right = axes[0], axes[1]
    y = np.arange(len(rows))
    means = np.array([r["mean"] for r in rows])
    err = np.array([[r["mean"] - r["ci_low"] for r in rows], [r["ci_high"] - r["mean"] for r in rows]])
    left.errorbar(means, y, xerr=err, fmt="o", capsize=3, color="C0")
    expert = next((r for r in rows if r["key"] == "expert"), None)
    if expert is not None:
        left.axvline(expert["mean"], color="0.6", lw=0.8, ls="--")
    left.set_yticks(y, [DEMO_SHORT.get(r["key"], r["config"]) for r in rows], fontsize=7)
    left.invert_yaxis()
    left.set_xlabel("return per episode (mean, 95% interval; dashed: expert)", fontsize=8)
    left.set_title(title, fontsize=9)

    plain = next(r for r in rows if r["key"] == "bc")
    others = [r for r in rows if r["key"] not in ("expert", "bc")]
    diffs = [_paired(r["returns"], plain["returns"], r["episode_seeds"], plain["episode_seeds"]) for r in others]
    yy = np.arange(len(others))
    for j, d in enumerate(diffs):
        ok = np.isfinite(d["lo"])
        color = "C2" if ok and d["lo"] > 0 else "C3" if ok and d["hi"] < 0 else "0.4"
        xerr = [[d["diff"] - d["lo"]], [d["hi"] - d["diff"]]] if ok else None
        right.errorbar([d["diff"]], [j], xerr=xerr, fmt="o", capsize=3, color=color)
    right.axvline(0.0, color="0.3", lw=0.8)
    right.set_yticks(yy, [DEMO_SHORT.get(r["key"], r["config"]) for r in others], fontsize=7)
    right.invert_yaxis()
    right.set_xlabel("return minus plain BC's, per episode (paired 95% interval)", fontsize=8)
    v = demo_verdict(rows)
    right.set_title(f"best remedy vs plain BC: {v['diff']:+.0f} [{v['lo']:+.0f}, {v['hi']:+.0f}]", fontsize=9)
    if new:
        axes[0].figure.tight_layout()
    return axes
