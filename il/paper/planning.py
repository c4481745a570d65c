"""Which cells a sweep runs: the rows of the tables (filtered by key substrings), the (cells, seed) jobs still
missing, the power stage's seed targets, and the rows a results file keeps.

A cell whose file is in ``<out>/cells/`` (:func:`~deconf.il.paper.storage.cell_path`) is done, so planning again
after an interruption leaves out what finished: that is how a sweep resumes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import xarray as xr

from deconf.il.paper.protocol import CellConfig, Choices, Profile, table_cells, tables_dims
from deconf.il.paper.storage import cell_path, load_choices
from deconf.il.paper.tables import power_table


def _substrings(text: str | None) -> list[str]:
    return [w.strip() for w in (text or "").split(",") if w.strip()]


def sweep_cells(tables: Iterable[str], only: str | None = None, *, choices: dict[tuple[int, ...], Choices] | None = None,
                profile: Profile | None = None, skip: str | None = None) -> list[CellConfig]:
    """Unique cells over tables (the expert and oracle run once), optionally filtered by key substrings: ``only``
    keeps the cells whose key contains one of its comma-separated substrings, ``skip`` then drops those whose key
    contains one of its own."""
    seen: dict[str, CellConfig] = {}
    for t in tables:
        for c in table_cells(t, choices, profile):
            seen.setdefault(c.key, c)
    cells = list(seen.values())
    if only is not None:
        cells = [c for c in cells if any(w in c.key for w in _substrings(only))]
    if skip is not None:
        cells = [c for c in cells if not any(w in c.key for w in _substrings(skip))]
    return cells


def planned_cells(tables: Iterable[str], out: str | Path, profile: Profile, only: str | None = None,
                  skip: str | None = None) -> list[CellConfig]:
    """The cells a sweep into ``out`` would run: with the k choices already in ``out``, else with k = 1 for every
    model as a placeholder (the real keys carry the k that compare chooses)."""
    from deconf.il.paper.protocol import HOPPER_MODEL_KWARGS

    dims = tables_dims(tables, profile.task)
    choices = load_choices(Path(out), dims)
    for d in dims:
        choices.setdefault(d, Choices({m: 1 for m in HOPPER_MODEL_KWARGS}, "ppca", "lgssm"))
    return sweep_cells(tables, only, choices=choices, profile=profile, skip=skip)


def plan(cells: Sequence[CellConfig], seeds: int, out: Path, order: Sequence[int] | None = None,
         targets: dict[str, int] | None = None) -> list[tuple[list[CellConfig], int]]:
    """The missing (cells, seed) jobs: cells sharing a fit, or the same inputs (plain BC and its mask-learning
    cells, which share BC fits through :func:`~deconf.il.paper.cell.shared_bc`), form one job; seed-major
    order, so an interrupted sweep has every row for the first seeds rather than every seed for the first rows.
    ``order`` (seeds in 0 .. seeds-1): run only these seeds, in this order (default: 0 .. seeds-1).
    ``targets`` (config key -> seeds, from :func:`power_targets`): after the first stage, seeds ``seeds`` ..
    target-1 of those rows (the power design's second stage), also seed-major."""
    from dataclasses import replace

    targets = targets or {}
    first = list(range(seeds)) if order is None else check_seed_order(order, seeds)
    jobs: list[tuple[list[CellConfig], int]] = []
    for s in [*first, *range(seeds, max([seeds, *targets.values()]))]:
        groups: dict[str, list[CellConfig]] = {}
        for c in cells:
            if (s < seeds or targets.get(c.key, 0) > s) and not cell_path(out, c, s).exists():
                # DAgger trains on aggregated data (no fit to share): its own job, for parallelism
                share = c.fit_key or (c.key if c.dagger else replace(c, mask_learning=False, mask_mode="policy").key)
                groups.setdefault(share, []).append(c)
        jobs += [(g, s) for g in groups.values()]
    return jobs


def power_targets(res: xr.Dataset, seeds: int, max_seeds: int, frac: float = 0.1) -> dict[str, int]:
    """The second stage of a two-stage (Stein-type) seeds design: for each row whose 95% interval over its first
    ``seeds`` seeds is wider than +-``frac`` of the expert's return
    (:func:`~deconf.il.paper.tables.power_table`), the seeds the 1/sqrt(seeds) rule asks for, at most
    ``max_seeds``. Computed from the first ``seeds`` seeds only and only for rows that have all of them, so the
    targets do not move as second-stage cells arrive: a resumed run, or a rerun from a clean checkout, plans the
    same cells."""
    if max_seeds < seeds:
        raise ValueError(f"max_seeds ({max_seeds}) must be at least seeds ({seeds})")
    first = res.sel(seed=res["seed"] < seeds)
    return {r["config"]: min(max_seeds, r["seeds_needed"]) for r in power_table(first, frac)
            if r["seeds"] == seeds and r["seeds_needed"] > seeds}


def check_seed_order(order: Sequence[int], seeds: int) -> list[int]:
    """``order`` as a list of distinct seeds in 0 .. seeds-1 (ValueError otherwise)."""
    if isinstance(order, (str, bytes)) or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in order):
        raise ValueError(f"run_seeds must be a sequence of integers; got {order!r}")
    out = [int(s) for s in order]
    if not out:
        raise ValueError("run_seeds is empty")
    bad = [s for s in out if not 0 <= s < seeds]
    if bad:
        raise ValueError(f"run_seeds {bad} are outside 0 .. {seeds - 1} (seeds={seeds})")
    if len(set(out)) < len(out):
        raise ValueError(f"run_seeds repeats a seed: {out}")
    return out


def _rows_to_keep(out: Path, every: Sequence[CellConfig], chosen: Sequence[CellConfig], seeds: int) -> list[CellConfig]:
    """The rows of a results file: the chosen ones and every other row with a finished cell, so a run filtered by
    ``only`` / ``skip`` never drops rows that ``results.nc`` (restored into ``cells/``) or an earlier run holds."""
    keys = {c.key for c in chosen}
    return [c for c in every if c.key in keys or any(cell_path(out, c, s).exists() for s in range(seeds))]
