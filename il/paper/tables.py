"""The tables of a results file (``deconf report results.nc``) and of the demo, as markdown and as numbers.

A row's return is the mean over seeds of each seed's mean over its evaluation episodes, with a percentile-bootstrap
interval over the seeds (:func:`summarize`); :func:`markdown_tables` writes every table of the file with its paired
differences (:func:`paired_differences`), :func:`markdown_summary` Tables 1-3 side by side, :func:`markdown_cost`
where the worker time went and :func:`markdown_power` the rows that need more seeds. :func:`demo_table` is the
demo's table. The figures drawn from the same numbers are in :mod:`deconf.il.paper.figures`.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import xarray as xr

from deconf.il.paper.protocol import PAPER, SEQUENCE_MODELS, STATIC_MODELS, Table


def _tables_of(res: xr.Dataset) -> dict[str, Table]:
    """The tables of the file's task (:func:`~deconf.il.paper.protocol.task_tables`; files without a task: Hopper)."""
    from deconf.il.paper.protocol import task_tables

    return task_tables(str(res.attrs.get("task", "hopper")))


def _title(res: xr.Dataset, t: str) -> str:
    tabs = _tables_of(res)
    return tabs[t].title if t in tabs else "Table " + t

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


def _coord(res: xr.Dataset, name: str, default: Any) -> np.ndarray:
    """A per-config coordinate, or ``default`` for files written before it existed."""
    return res[name].values if name in res.coords else np.full(res.sizes["config"], default)


def _seed_means(res: xr.Dataset, var: str = "returns") -> xr.DataArray:
    if var not in res:
        return res["returns"].mean("episode") * np.nan
    return res[var].mean("episode", skipna=False)  # a seed with a missing episode is not a seed mean


def _interval(seed_means: xr.DataArray, episodes: xr.DataArray | None, config: str) -> tuple[float, float]:
    """95% bootstrap interval over seeds; for a row with a single seed done, a t interval over its episodes
    (a partial sweep; the table marks it)."""
    v = seed_means.sel(config=config).values
    if np.isfinite(v).sum() != 1 or episodes is None:
        return bootstrap_ci(v)
    from scipy import stats

    e = episodes.sel(config=config).values[np.isfinite(v)][0]
    e = e[np.isfinite(e)]
    if len(e) < 2:
        return (float("nan"),) * 2
    h = float(stats.t.ppf(0.975, len(e) - 1) * e.std(ddof=1) / np.sqrt(len(e)))
    return float(e.mean() - h), float(e.mean() + h)


def summarize(res: xr.Dataset) -> xr.Dataset:
    """Per config: mean return over seeds (each seed averaged over its episodes), a bootstrap CI over seeds, the
    refit's mean and CI, the number of seeds done, and the factor-model and budget numbers (means over seeds)."""
    seed_means, refit = _seed_means(res), _seed_means(res, "refit_returns")
    lo, hi = zip(*(_interval(seed_means, res["returns"], c) for c in res.config.values))
    rlo, rhi = zip(*(_interval(refit, res["refit_returns"] if "refit_returns" in res else None, c)
                     for c in res.config.values))
    nan = seed_means.mean("seed") * np.nan
    extra = {v: res[v].mean("seed") if v in res else nan for v in ("r2_xz", "expert_queries", "episodes_used")}
    return xr.Dataset(
        {
            "mean": seed_means.mean("seed"),
            "ci_low": ("config", np.array(lo)),
            "ci_high": ("config", np.array(hi)),
            "n_seeds": np.isfinite(seed_means).sum("seed"),
            "seed_sd": seed_means.std("seed", ddof=1) if res.sizes["seed"] > 1 else nan,
            "refit_mean": refit.mean("seed"),
            "refit_ci_low": ("config", np.array(rlo)),
            "refit_ci_high": ("config", np.array(rhi)),
            "pvalue": res["pvalue"].mean("seed"),
            "calibration": res["calibration"].mean("seed"),
            "r2_z": res["r2_z"].mean("seed"),
            "r2_x": res["r2_x"].mean("seed"),
            **extra,  # files written before the sequence models / remedies lack these
        },
        coords={k: res[k] for k in ("label", "tables")},
    )


def _fmt(v: float, nd: int = 1) -> str:
    return "" if not np.isfinite(v) else f"{v:.{nd}f}"


def _masks(res: xr.Dataset, config: str, var: str = "mask") -> str:
    if var not in res:
        return ""
    masks = [str(m) for m in res[var].sel(config=config).values if str(m)]
    if not masks:
        return ""
    names = str(next(v for v in res["inputs"].sel(config=config).values if str(v))).split(",")
    vals, counts = np.unique(masks, return_counts=True)
    best = vals[np.argmax(counts)]
    kept = _groups([n for n, b in zip(names, best) if b == "1"]) if len(names) > 3 else ""
    return f"{kept or '(none)'} ({counts.max()}/{len(masks)})"


def table_rows(res: xr.Dataset, table: str) -> list[str]:
    """Config keys of one table, in the file's order."""
    return [str(c) for c in res.config.values if table in str(res.tables.sel(config=c).values).split(",")]


def markdown_tables(res: xr.Dataset, source: Any = None) -> str:
    """Markdown for every table in the results file, each followed by its paired differences; ``source`` (the
    results file's path): a table with a ``reference`` (Table 6) also shows the committed rows it names beside its
    own (:func:`markdown_beside`)."""
    TABLES = _tables_of(res)
    summ = summarize(res)
    n_seeds, n_ep = res.sizes["seed"], res.sizes["episode"]
    out = [f"Each cell: up to {n_seeds} training seeds x {n_ep} evaluation episodes (the seeds column counts those "
           "done); mean over seeds and a 95% percentile-bootstrap interval over the seeds' mean returns (a row with "
           "one seed done: a t interval over its episodes, which says nothing about the spread across training "
           "seeds). refit: a plain "
           "BC refitted on exactly the inputs of the refit graph (the search's, or all inputs where the guard chose "
           "them). p: the factor model's held-out predictive-check "
           "p-value and KS: the KS distance of its per-row p-values from uniform (means over seeds; about 0.02 for a "
           "well-specified model). R2(z), R2(x,z): held-out R^2 with which z, and [x, z], linearly predict the "
           "dropped dims (x alone: R2(x) under each table). Mask: the most common chosen graph (kept input groups); "
           "refit graph: the graph of the refit, after the guard compared the refit at the search's graph with the "
           "refit on all inputs. "
           "Budget: environment episodes (policy execution) or expert labels (expert query, DAgger) per seed.", ""]
    for t in str(res.attrs.get("tables", "1,2,3")).split(","):
        rows = table_rows(res, t)
        if not rows:
            continue
        has_paper = any((t, r) in PAPER for r in rows)
        q = TABLES[t].question if t in TABLES else ""
        out += [f"### {_title(res, t)}", ""] + ([f"*{q}*", ""] if q else [])
        out += ["| configuration | return | 95% CI | refit [95% CI] | seeds |" + (" paper |" if has_paper else "")
                + " p | KS | R2(z) | R2(x,z) | mask | refit graph | budget |",
                "|---|---:|---|---|---:|" + ("---:|" if has_paper else "") + "---:|---:|---:|---:|---|---|---:|"]
        for c in rows:
            s = summ.sel(config=c)
            paper = PAPER.get((t, c))
            refit = "" if not np.isfinite(float(s.refit_mean)) else (
                f"{_fmt(float(s.refit_mean))} [{_fmt(float(s.refit_ci_low))}, {_fmt(float(s.refit_ci_high))}]")
            q_, e_ = float(s.expert_queries), float(s.episodes_used)
            budget = f"{q_:.0f} labels" if np.isfinite(q_) and q_ > 0 else (f"{e_:.0f} ep." if np.isfinite(e_) and e_ > 0 else "")
            if int(s.n_seeds) == 0:
                out.append(f"| {s.label.item()} | not run yet |  |  | 0 |" + (" |" if has_paper else "") + " | | | | | | |")
                continue
            out.append(
                f"| {s.label.item()} | {_fmt(float(s['mean']))} | [{_fmt(float(s.ci_low))}, {_fmt(float(s.ci_high))}] "
                f"| {refit} | {int(s.n_seeds)} |" + (f" {'' if paper is None else paper} |" if has_paper else "")
                + f" {_fmt(float(s.pvalue), 2)} | {_fmt(float(s.calibration), 2)} | {_fmt(float(s.r2_z), 2)} "
                f"| {_fmt(float(s.r2_xz), 2)} | {_masks(res, c)} | {_masks(res, c, 'refit_mask')} | {budget} |"
            )
        r2x = [float(summ.r2_x.sel(config=c)) for c in rows if np.isfinite(float(summ.r2_x.sel(config=c)))]
        out += ["", f"R2(x), the kept state alone: {np.mean(r2x):.2f}." if r2x else ""]
        diffs = paired_differences(res, t)
        if diffs:
            out += ["", "Paired differences (same training seeds, same evaluation episodes, same host; mean over "
                    "seeds, 95% bootstrap CI):", "", "| comparison | difference | 95% CI | seeds |", "|---|---:|---|---:|"]
            out += [f"| {d['comparison']} | " + (f"{d['mean']:+.1f}" if d["n"] else "n/a") + " | "
                    + (f"[{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]" if d["n"] > 1
                       else "(one seed: no interval)" if d["n"] == 1 else "(no seed pairs cells of one host)")
                    + f" | {d['n']}" + (f" ({d['other_host']} left out: other host)" if d["other_host"] else "")
                    + " |" for d in diffs]
        if t in TABLES and TABLES[t].reference:
            out += ["", markdown_beside(res, t, source)]
        out.append("")
    return "\n".join(out)


def reference_path(source: Any, table: Table) -> Any:
    """The committed results file a table's rows are shown beside (``table.reference``, relative to the folder
    that holds the folder of ``source``), or None when the table has none or ``source`` is not given."""
    from pathlib import Path

    if not table.reference or source is None:
        return None
    return Path(source).resolve().parent.parent / table.reference


def markdown_beside(res: xr.Dataset, table: str, source: Any = None) -> str:
    """The rows of ``table`` beside the committed rows its record names (``Table.beside`` of
    ``Table.reference``): mean [95% CI] (seeds), refit, and the final policy (the refit of a mask row, else the
    policy) as a share of the reference's oracle BC; then each row minus its counterpart there (the reference
    row of the same kind: same hidden dims, mask search, previous action and demonstrations, another factor
    model), paired by training seed (same BC seeds, same evaluation episodes), over seeds of one host, when both
    files are of one profile."""
    from deconf.il.paper.protocol import FACTOR_DECONFOUNDERS, CellKey

    tab = _tables_of(res)[table]
    path = reference_path(source, tab)
    if path is None or not path.is_file():
        where = f" ({path})" if path is not None else ""
        return (f"The committed rows of {tab.reference} ({', '.join(tab.beside)}) are not beside this folder{where}: "
                "their numbers are not shown here.")
    with xr.open_dataset(path, engine="h5netcdf") as f:
        ref = f.load()
    have = set(map(str, ref.config.values))
    keys = [k for k in tab.beside if k in have]
    ref = ref.sel(config=keys)
    name = f"{path.parent.name}/{path.name}"
    mine = table_rows(res, table)
    summ, rsumm = summarize(res.sel(config=mine)), summarize(ref)
    oracle = float(rsumm["mean"].sel(config="oracle")) if "oracle" in keys else float("nan")

    def line(s: xr.Dataset, where: str) -> str:
        refit = np.isfinite(float(s.refit_mean))
        final = float(s.refit_mean) if refit else float(s["mean"])
        return (f"| {where} | {s.label.item()} | {_fmt(float(s['mean']), 0)} [{_fmt(float(s.ci_low), 0)}, "
                f"{_fmt(float(s.ci_high), 0)}] | " + (f"{_fmt(float(s.refit_mean), 0)} [{_fmt(float(s.refit_ci_low), 0)}, "
                f"{_fmt(float(s.refit_ci_high), 0)}]" if refit else "") + f" | {int(s.n_seeds)} | "
                + (f"{100 * final / oracle:.0f}%" if np.isfinite(final) and np.isfinite(oracle) else "") + " |")

    out = [f"Beside the committed rows of {name} (the same setting, another run): mean return [95% CI] (seeds); "
           f"final: the refit of a mask row, else the policy, as a share of {name}'s oracle BC "
           f"({_fmt(oracle, 0)}).", "", "| run | configuration | return [95% CI] | refit [95% CI] | seeds | final / oracle |",
           "|---|---|---|---|---:|---:|"]
    out += [line(rsumm.sel(config=k), name) for k in keys]
    out += [line(summ.sel(config=c), "this run") for c in mine if int(summ.n_seeds.sel(config=c)) > 0]
    out += [f"| this run | {summ.label.sel(config=c).item()} | not run yet |  | 0 |  |" for c in mine
            if int(summ.n_seeds.sel(config=c)) == 0]

    def kind(key: str) -> tuple[Any, ...]:
        k = CellKey.parse(key)
        return (k.hidden, k.how, k.prev_action, k.demos)

    counterpart = {c: next((k for k in keys if CellKey.parse(k).deconfounder in FACTOR_DECONFOUNDERS
                            and kind(k) == kind(c)), None) for c in mine}
    hosts = lambda ds, c: ds["host"].sel(config=c).values.astype(str) if "host" in ds else np.full(ds.sizes["seed"], "")
    profiles = [json.loads(ds.attrs.get("profile", "{}")).get("name") for ds in (res, ref)]
    if profiles[0] != profiles[1]:
        return "\n".join(out + ["", f"No paired differences: this run's profile is {profiles[0]!r}, {name}'s "
                                 f"{profiles[1]!r}."])
    diffs = []
    for c, k in counterpart.items():
        if k is None:
            continue
        n = min(res.sizes["seed"], ref.sizes["seed"])
        same = (hosts(res, c)[:n] == hosts(ref, k)[:n])
        for var, what in (("returns", ""), ("refit_returns", ", refit")):
            a = _seed_means(res, var).sel(config=c).values[:n]
            b = _seed_means(ref, var).sel(config=k).values[:n]
            d = (a - b)[np.isfinite(a - b) & same]
            if len(d):
                lo, hi = bootstrap_ci(d)
                diffs.append(f"| {summ.label.sel(config=c).item()}{what} - {rsumm.label.sel(config=k).item()}{what} "
                             f"({name}) | {d.mean():+.1f} | " + (f"[{lo:+.1f}, {hi:+.1f}]" if len(d) > 1 else
                                                                  "(one seed: no interval)") + f" | {len(d)} |")
    if diffs:
        out += ["", f"Paired by training seed with {name} (same BC seeds and evaluation episodes, cells of one host; "
                "mean over seeds, 95% bootstrap CI):", "", "| comparison | difference | 95% CI | seeds |",
                "|---|---:|---|---:|", *diffs]
    return "\n".join(out)


def markdown_summary(res: xr.Dataset) -> str:
    """Tables 1-3 side by side, one line per role (plain BC, each z at its chosen k, the controls, mask learning
    on plain / best static / best sequence z, DAgger): mean over seeds [95% CI] and the seeds done; mask rows give
    the conditioned policy and its refit. The README's summary table."""

    from deconf.il.paper.protocol import Choices

    TABLES = _tables_of(res)
    record = json.loads(res.attrs.get("protocol", "{}"))
    choices = {tuple(int(d) for d in k.split(",")): Choices.from_dict(v) for k, v in record.get("choices", {}).items()}
    tables = [t for t in ("1", "2", "3") if t in TABLES and TABLES[t].drop_dims in choices and table_rows(res, t)]
    if not tables:
        return ""
    summ = summarize(res)
    have = set(str(c) for c in res.config.values)

    def cell(key: str, refit: bool = False) -> str:
        if key not in have:
            return ""
        s = summ.sel(config=key)
        if int(s.n_seeds) == 0:
            return "not run"
        out = f"{float(s['mean']):.0f} [{float(s.ci_low):.0f}, {float(s.ci_high):.0f}]"
        if refit and np.isfinite(float(s.refit_mean)):
            out += f" / {float(s.refit_mean):.0f} [{float(s.refit_ci_low):.0f}, {float(s.refit_ci_high):.0f}]"
        return out + f" ({int(s.n_seeds)})"

    def drop(t: str) -> str:
        return TABLES[t].drop_dims.key

    roles: list[tuple[str, Any, bool]] = [("expert", lambda t: "expert", False),
                                          ("oracle BC (full clean state)", lambda t: "oracle", False),
                                          ("plain BC", lambda t: f"{drop(t)}-none", False),
                                          ("plain BC without the previous action", lambda t: f"{drop(t)}-none-noprev",
                                           False),
                                          ("history control", lambda t: f"{drop(t)}-history", False)]
    for m in (*STATIC_MODELS, *SEQUENCE_MODELS):
        roles.append((f"{m.upper()} z (chosen k)",
                      lambda t, m=m: f"{drop(t)}-{m}{choices[TABLES[t].drop_dims].latent_dim.get(m, 0)}", False))
    roles.append(("random projection (k=1)", lambda t: f"{drop(t)}-random1", False))
    def random_at_sequence_k(t: str) -> str:
        ch = choices[TABLES[t].drop_dims]
        return f"{drop(t)}-random{ch.latent_dim[ch.best_sequence]}"

    roles.append(("random projection (k of the best sequence model)", random_at_sequence_k, False))
    for which in ("none", "best_static", "best_sequence"):
        for mode, suffix in (("policy execution", "mask"), ("expert query", "maskexp")):
            def key(t: str, which: str = which, suffix: str = suffix) -> str:
                ch = choices[TABLES[t].drop_dims]
                if which == "none":
                    return f"{drop(t)}-none-{suffix}"
                m = getattr(ch, which)
                return f"{drop(t)}-{m}{ch.latent_dim[m]}-{suffix}"
            what = {"none": "mask", "best_static": "best static z + mask", "best_sequence": "best sequence z + mask"}
            roles.append((f"{what[which]}, {mode}: conditioned / refit", key, True))
    roles.append(("DAgger (expert-query budget)", lambda t: f"{drop(t)}-none-dagger", False))
    head = [_title(res, t).split(": ", 1)[-1] for t in tables]
    out = ["| row | " + " | ".join(head) + " |", "|---|" + "---:|" * len(tables)]
    for name, key, refit in roles:
        out.append(f"| {name} | " + " | ".join(cell(key(t), refit) for t in tables) + " |")
    best = {t: (lambda ch: f"{ch.best_static.upper()} k={ch.latent_dim[ch.best_static]}, "
                           f"{ch.best_sequence.upper()} k={ch.latent_dim[ch.best_sequence]}")(choices[TABLES[t].drop_dims])
            for t in tables}
    out.append("| (best static, best sequence model) | " + " | ".join(best[t] for t in tables) + " |")
    return "\n".join(out)


def markdown_cost(res: xr.Dataset, choices_seconds: dict[str, float] | None = None) -> str:
    """Where the time goes: wall seconds per cell (mean over the seeds done) by kind of row, and the total.

    A cell's seconds are its training and evaluation; the factor-model fit is counted once, in the cell that
    made it (``fit_seconds``; NaN in cells written before it was recorded). BC fits shared by the cells of one
    job (plain BC, the guard's refit on all inputs, the graph-conditioned policy of both mask modes) are counted in
    the first cell that trained them, so with shared fits a mask cell's seconds are its search, refit and
    evaluation, and the sum over cells stays the worker time. ``choices_seconds``: the one-off
    compare runs per dropped-dims setting (``choices/*.json``)."""
    sec = res["seconds"]
    fit = res["fit_seconds"] if "fit_seconds" in res else sec * np.nan
    dec, mask, dag = _attr(res, "deconfounder", ""), _attr(res, "mask_learning", 0), _attr(res, "dagger", 0)
    modes = _attr(res, "mask_mode", "policy")

    def kind(c: str) -> str:
        if dag[c]:
            return "DAgger"
        refit = "refit_returns" in res and bool(np.isfinite(res["refit_returns"].sel(config=c)).any())
        m = (f"mask learning ({'expert query' if modes[c] == 'expert' else 'policy execution'})"
             + (" + refit" if refit else "")) if mask[c] else ""
        d = {"none": "plain BC", "expert": "expert", "oracle": "oracle BC", "history": "history control",
             "random": "random control", "lgssmint": "integrator LGSSM z", "lgssmctl": "LGSSM (action input) z",
             "physics": "physics control z"}.get(dec[c], f"{dec[c].upper()} z")
        return f"{d}, {m}" if m else d

    groups: dict[str, list[str]] = {}
    for c in map(str, res.config.values):
        groups.setdefault(kind(c), []).append(c)
    done = int(np.isfinite(sec).sum())
    total = float(np.nansum(sec.values)) + float(np.nansum(fit.values))
    out = [f"{done} cells done, {total / 3600:.1f} h of worker time in all (wall seconds of each cell, two workers "
           "sharing 2 cores); mean per cell by kind, and the factor-model fits (mean per fit made, over the cells "
           "that recorded it):", "", "| kind | configurations | cells done | s per cell | fits | s per fit | share |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    rows = []
    for k, cs in groups.items():
        v, f = sec.sel(config=cs).values, fit.sel(config=cs).values
        made = f[np.isfinite(f) & (f > 0)]
        rows.append((k, len(cs), int(np.isfinite(v).sum()), float(np.nanmean(v)) if np.isfinite(v).any() else np.nan,
                     len(made), float(made.mean()) if len(made) else np.nan, float(np.nansum(v)) + float(made.sum())))
    for k, n, d, m, nf, mf, tot in sorted(rows, key=lambda r: -r[-1]):
        out.append(f"| {k} | {n} | {d} | {_fmt(m, 0)} | {nf or ''} | {_fmt(mf, 0)} | "
                   f"{100 * tot / total if total else 0:.0f}% |")
    if choices_seconds:
        out += ["", "k chosen by compare (once per dropped-dims setting): "
                + ", ".join(f"{k} {v / 60:.0f} min" for k, v in choices_seconds.items()) + "."]
    return "\n".join(out)


def power_table(res: xr.Dataset, frac: float = 0.1) -> list[dict[str, Any]]:
    """Rows whose 95% interval over seeds is wider than +-``frac`` of the expert's mean return (the power
    criterion), widest first: config, label, seeds done, the interval's half-width (of the refit, the final policy,
    for a mask row with a refit), the target half-width and
    the seeds the row would need if the half-width shrinks as 1/sqrt(seeds) (a planning estimate, not a
    guarantee; rows with fewer than 2 seeds are left out: their interval says nothing about the spread over seeds).
    Without an expert row (or its mean) the target is undefined and the list is empty."""
    if not 0 < frac < 1:
        raise ValueError(f"frac must be in (0, 1); got {frac!r}")
    summ = summarize(res)
    if "expert" not in set(map(str, res.config.values)) or not np.isfinite(float(summ["mean"].sel(config="expert"))):
        return []
    target = frac * float(summ["mean"].sel(config="expert"))
    rows = []
    for c in map(str, res.config.values):
        s = summ.sel(config=c)
        n = int(s.n_seeds)
        refit = bool(np.isfinite(float(s.refit_mean)))
        lo, hi = (s.refit_ci_low, s.refit_ci_high) if refit else (s.ci_low, s.ci_high)
        half = (float(hi) - float(lo)) / 2
        if n >= 2 and np.isfinite(half) and half > target:
            label = str(s.label.values) + (", refit" if refit else "")
            rows.append({"config": c, "label": label, "seeds": n, "half_width": half,
                         "target": target, "seeds_needed": int(np.ceil(n * (half / target) ** 2))})
    return sorted(rows, key=lambda r: -r["half_width"])


def markdown_power(res: xr.Dataset, frac: float = 0.1) -> str:
    """:func:`power_table` as markdown (empty string when every row meets the criterion or there is no expert).

    For a file with a power stage (``attrs["seed_targets"]``, :func:`~deconf.il.paper.planning.power_targets`): what
    the stage asked for, the rows it brought inside, and for each row still wider its half-width after the first
    stage's seeds."""
    rows = power_table(res, frac)
    targets = json.loads(res.attrs.get("seed_targets", "{}") or "{}")
    first = int(res.attrs.get("seeds", 0))
    out = []
    if targets and first:
        wide = {r["config"]: r for r in power_table(res.sel(seed=res["seed"] < first), frac)}
        inside = [k for k in targets if k not in {r["config"] for r in rows}]
        capped = sum(t == int(res.attrs.get("max_seeds", -1)) for t in targets.values())
        out += [f"Power stage: the {len(targets)} rows wider than +-{100 * frac:.0f}% after the first {first} seeds "
                f"were given {min(targets.values())}-{max(targets.values())} seeds ({capped} at the cap of "
                f"{res.attrs.get('max_seeds')}; {sum(t - first for t in targets.values())} more cells), targets from "
                f"the first {first} seeds only. Inside after it: {len(inside)} of them"
                + (f" ({', '.join(sorted(inside))})." if inside else "."), ""]
    if not rows:
        return "\n".join(out[:-1]) if out else ""
    staged = bool(out)
    out += [f"Rows whose 95% interval over seeds is wider than +-{100 * frac:.0f}% of the expert's return "
            f"(+-{rows[0]['target']:.0f}), widest first; seeds needed: if the half-width shrinks as 1/sqrt(seeds) "
            "(an estimate for planning).", "",
            "| row | seeds done | half-width |" + (f" after {first} seeds |" if staged else "") + " seeds needed |",
            "|---|---:|---:|" + ("---:|" if staged else "") + "---:|"]
    for r in rows:
        was = "" if not staged else f" {wide[r['config']]['half_width']:.0f} |" if r["config"] in wide else " |"
        out.append(f"| {r['config']}: {r['label']} | {r['seeds']} | {r['half_width']:.0f} |{was} {r['seeds_needed']} |")
    return "\n".join(out)


def _attr(res: xr.Dataset, name: str, default: Any) -> dict[str, Any]:
    return dict(zip(map(str, res.config.values), _coord(res, name, default)))


def paired_differences(res: xr.Dataset, table: str) -> list[dict[str, Any]]:
    """The table's key comparisons as paired differences over seeds (a seed pairs two cells: same seed, same
    evaluation episodes): every remedy vs plain BC, sequence z vs the history control, z vs the random control at
    the same k, and (where a mask search ran) its refit vs plain BC and the graph-conditioned policy vs the refit
    (a plain BC on the same chosen inputs: what training on random masks costs or buys).

    A seed pairs only cells of one host (``host``, :func:`~deconf.il.paper.storage.host_id`; cells from before it
    was recorded count as one unknown host): the numbers are not bit-stable across CPU models. ``other_host``
    counts the seeds left out for that reason."""
    rows = table_rows(res, table)
    if not rows:
        return []
    dec, k = _attr(res, "deconfounder", ""), _attr(res, "latent_dim", 0)
    mask, dag = _attr(res, "mask_learning", 0), _attr(res, "dagger", 0)
    drop, demos = _attr(res, "drop_dims", ""), _attr(res, "demos", 0)
    prev = _attr(res, "prev_action", 1)
    means = {r: _seed_means(res).sel(config=r).values for r in rows}
    refits = {r: _seed_means(res, "refit_returns").sel(config=r).values for r in rows}
    label = {r: str(res.label.sel(config=r).values) for r in rows}
    plain = {(drop[r], demos[r]): r for r in rows if dec[r] == "none" and not mask[r] and not dag[r] and prev[r]}
    noprev = {(drop[r], demos[r]): r for r in rows if dec[r] == "none" and not mask[r] and not dag[r] and not prev[r]}
    hist = {(drop[r], demos[r]): r for r in rows if dec[r] == "history" and not mask[r]}
    rand = {(drop[r], demos[r], k[r]): r for r in rows if dec[r] == "random" and not mask[r]}
    hosts = {r: (res["host"].sel(config=r).values.astype(str) if "host" in res else np.full(res.sizes["seed"], ""))
             for r in rows}
    out = []

    def add(name: str, a: np.ndarray, b: np.ndarray, rows: tuple[str, str]) -> None:
        d = a - b
        both = np.isfinite(d)
        same = both & (hosts[rows[0]] == hosts[rows[1]])
        d = d[same]
        if both.any():  # a comparison whose every seed pairs two hosts is still listed (n = 0)
            lo, hi = bootstrap_ci(d) if len(d) else (float("nan"), float("nan"))
            out.append({"comparison": name, "mean": float(d.mean()) if len(d) else float("nan"), "ci_low": lo,
                        "ci_high": hi, "n": int(len(d)), "other_host": int(both.sum() - same.sum())})

    for r in rows:
        base = plain.get((drop[r], demos[r]))
        nop = noprev.get((drop[r], demos[r]))
        if r == base and nop is not None:  # what the previous action costs plain BC
            add(f"{label[nop]} - plain BC", means[nop], means[base], (nop, base))
        if dec[r] == "expert" or r == base:
            continue
        if base is not None and (mask[r] or dag[r] or dec[r] not in ("none", "random", "oracle")):
            add(f"{label[r]} - plain BC", means[r], means[base], (r, base))
            if mask[r] and np.isfinite(refits[r]).any():
                add(f"{label[r]}, refit - plain BC", refits[r], means[base], (r, base))
        if nop is not None and mask[r] and np.isfinite(refits[r]).any():
            add(f"{label[r]}, refit - plain BC without the previous action", refits[r], means[nop], (r, nop))
        if mask[r] and np.isfinite(refits[r]).any():  # the conditioned policy against a plain BC at its graph
            add(f"{label[r]}: conditioned - refit", means[r], refits[r], (r, r))
        if dec[r] in SEQUENCE_MODELS and not mask[r] and (drop[r], demos[r]) in hist:
            h = hist[(drop[r], demos[r])]
            add(f"{label[r]} - history control", means[r], means[h], (r, h))
        if dec[r] in (*STATIC_MODELS, *SEQUENCE_MODELS) and not mask[r]:
            ctl = rand.get((drop[r], demos[r], k[r])) or rand.get((drop[r], demos[r], 1))
            if ctl is not None:
                add(f"{label[r]} - {label[ctl].split(',')[0]}", means[r], means[ctl], (r, ctl))
    return out


def _report_tables(res: xr.Dataset) -> list[str]:
    return [t for t in str(res.attrs.get("tables", "1,2,3")).split(",") if table_rows(res, t)]


# ---------------------------------------------------------------------------------------------- the demo
#: the demo's remedies for the hidden dim, compared with plain BC (``key`` of a row of :func:`demo_table`)
DEMO_REMEDIES = ("bc_z", "search", "refit")


def _paired(a: np.ndarray, b: np.ndarray, seeds_a: np.ndarray, seeds_b: np.ndarray) -> dict[str, Any]:
    """Mean of ``a - b`` with a 95% t-interval: paired by episode when both rows ran the same reset seeds,
    else Welch's unpaired interval."""
    from scipy import stats

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    paired = len(a) == len(b) and np.array_equal(seeds_a, seeds_b)
    if paired:
        d = a - b
        n = len(d)
        half = float(stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n)) if n > 1 else np.nan
        diff = float(d.mean())
    else:
        n = min(len(a), len(b))
        va, vb = a.var(ddof=1) / len(a) if len(a) > 1 else np.nan, b.var(ddof=1) / len(b) if len(b) > 1 else np.nan
        se = np.sqrt(va + vb)
        dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)) if n > 1 and se > 0 else max(n - 1, 1)
        half = float(stats.t.ppf(0.975, dof) * se) if n > 1 else np.nan
        diff = float(a.mean() - b.mean())
    return {"diff": diff, "lo": diff - half, "hi": diff + half, "n": n, "paired": paired}


def demo_verdict(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The demo's comparison: the best remedy (highest mean among :data:`DEMO_REMEDIES`) against plain BC.

    Returns the best remedy's row (``best``), plain BC's and the full-state BC's rows, and the difference in
    return per episode, best minus plain BC, with its 95% t-interval (``diff``, ``lo``, ``hi``; paired over the
    ``n`` shared evaluation episodes when ``paired``), and whether the best remedy's own interval lies above
    plain BC's (``clears``).
    """
    by = {r["key"]: r for r in rows}
    plain, oracle = by["bc"], by.get("oracle")
    best = max((by[k] for k in DEMO_REMEDIES if k in by), key=lambda r: r["mean"])
    out = _paired(best["returns"], plain["returns"], best["episode_seeds"], plain["episode_seeds"])
    return {**out, "best": best, "plain": plain, "oracle": oracle, "clears": bool(best["ci_low"] > plain["ci_high"])}


def _signed(v: float) -> str:
    return f"{v:+.0f}"


def demo_sentence(rows: list[dict[str, Any]], *, hidden: str = "the thigh angle") -> str:
    """One sentence of what the demo's table shows and how sure it is, computed from its numbers."""
    v = demo_verdict(rows)
    best, plain, oracle = v["best"], v["plain"], v["oracle"]
    cost = (f"without {hidden}, plain BC returns {plain['mean']:.0f} against {oracle['mean']:.0f} for BC on the "
            "full state; " if oracle is not None else "")
    if v["n"] < 2 or not np.isfinite(v["lo"]):
        return (f"**What this shows:** {cost}with one evaluation episode per row there is no interval, so this run "
                "shows that the pipeline works, not which row is better.")
    pairing = f"paired over the same {v['n']} episodes" if v["paired"] else f"{v['n']} episodes each, unpaired"
    head = (f"**What this shows:** {cost}the best remedy here, {best['config']}, scores {_signed(v['diff'])} per "
            f"episode against plain BC (95% interval [{_signed(v['lo'])}, {_signed(v['hi'])}], {pairing})")
    if v["lo"] > 0:
        tail = (", so on this training seed it beats plain BC" +
                (", and its own interval clears plain BC's." if v["clears"] else
                 ", though the two rows' own intervals overlap (the pairing is what separates them)."))
    elif v["hi"] < 0:
        tail = ", so on this training seed no remedy beats plain BC."
    else:
        tail = (", an interval that includes 0: this run cannot tell it from plain BC (one training seed; the "
                "committed study, results/v2, runs 10 or more per row).")
    return head + tail


def demo_table(rows: list[dict[str, Any]], prof: Any, seed: int, *, hidden: str = "the thigh angle",
               hidden_dims: str = "state dim 3 of 11", env_id: str = "Hopper-v5") -> str:
    """The demo's markdown table, one row per policy (``rows`` from :func:`~deconf.il.paper.demo.run_demo`), ending
    with one sentence of what it shows (:func:`demo_sentence`).

    R\u00b2 is printed only on rows whose policy reads z (it measures z: how well [kept state, z] recovers the hidden
    dim).
    """
    r2_x = next((r["r2_x"] for r in rows if np.isfinite(r.get("r2_x", np.nan))), float("nan"))
    lines = [
        f"{env_id} with {hidden} ({hidden_dims}) hidden from the learner, which also gets its previous action as "
        f"an input; the expert and the full-state BC see everything. One training seed ({seed}); every row is "
        f"evaluated on the same {prof.eval_episodes} episodes: mean return and 95% t-interval. "
        f"R\u00b2 (rows that read z): held-out R\u00b2 of {hidden} from [kept state, z] (from the kept state alone: "
        f"{r2_x:.2f}).",
        "",
        "| policy | return | 95% interval | R\u00b2 of the hidden dim | inputs it reads | expert labels |",
        "|---|---:|---|---:|---|---:|",
    ]
    for r in rows:
        inputs = _row_inputs(r)
        r2 = f"{r['r2']:.2f}" if "z" in inputs.split(", ") and np.isfinite(r["r2"]) else ""
        q = str(r["queries"]) if r["queries"] else ""
        lines.append(f"| {r['config']} | {r['mean']:.1f} | [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {r2} | {inputs} "
                     f"| {q} |")
    return "\n".join(lines + ["", demo_sentence(rows, hidden=hidden)])


def _row_inputs(row: dict[str, Any]) -> str:
    """What a demo row's policy reads: its kept input groups (by its mask, else all its inputs)."""
    if row["key"] in ("expert", "oracle"):
        return "full state"
    names = [n for n in row["inputs"].split(",") if n]
    kept = [n for n, b in zip(names, row["mask"]) if b == "1"] if row["mask"] else names
    return _groups(kept) or "(none)"


def _groups(kept: list[str]) -> str:
    """Kept input names by group: ``x0..x10 (10), a_prev (3), z (8)`` -> ``state, z``."""
    parts = [("state", "x"), ("previous action", "a_prev"), ("z", "z")]
    return ", ".join(name for name, prefix in parts if any(k.startswith(prefix) for k in kept))
