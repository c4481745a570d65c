"""The experiment sweep: table layout, statistics, a smoke sweep, resume after SIGKILL, Ray parity, report."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from deconf.il.controls import RandomProjection
from deconf.il.evaluate import heldout_r2
from deconf.il.paper.protocol import PROFILES, CellConfig, Choices, protocol_record, table_cells
from deconf.il.expert import EXPERT_PATH
from deconf.il.paper.report import bootstrap_ci, write_report
from deconf.il.paper.sweep import cell_path, sweep_cells

needs_expert = pytest.mark.skipif(not EXPERT_PATH.exists(), reason="bundled expert weights missing")
SMOKE_ONLY = "drop2-none-mask"  # two configurations (mask learning by policy execution and by expert query)


CHOICES = {d: Choices({"ppca": 2, "vae": 1, "pf": 4, "def": 1, "lgssm": 8, "dmm": 16}, "ppca", "lgssm")
           for d in [(2,), (1,), (2, 3)]}


def test_tables_have_the_v2_rows():
    t1 = [c.key for c in table_cells("1", CHOICES)]
    for key in ("expert", "oracle", "drop2-none", "drop2-none-noprev", "drop2-history", "drop2-physics", "drop2-ppca2",
                "drop2-ppca1", "drop2-vae1",
                "drop2-pf4", "drop2-pf1", "drop2-def1", "drop2-lgssm8", "drop2-dmm16", "drop2-random1", "drop2-random8",
                "drop2-none-mask", "drop2-none-maskexp", "drop2-ppca2-mask", "drop2-ppca2-maskexp", "drop2-lgssm8-mask",
                "drop2-lgssm8-maskexp", "drop2-none-dagger"):
        assert key in t1, key
    assert len(t1) == len(set(t1)) == 23  # k=1 rows only where compare chose k > 1 (vae, def: chosen k is 1)
    assert {c.drop_dims for c in table_cells("3", CHOICES) if c.deconfounder not in ("expert", "oracle")} == {(2, 3)}
    t4 = [c.key for c in table_cells("4", CHOICES)]
    assert {"full-none-n5", "full-none-maskexp-n10", "drop2-lgssm8-maskexp-n5", "oracle-n10", "drop2-none", "oracle"} <= set(t4)
    assert [c.key for c in table_cells("5")] == ["expert", "full-none-n2", "oracle-n2", "full-none-mask-n2",
                                                 "full-none-maskexp-n2", "full-none-dagger-n2"]
    keys = [c.key for c in sweep_cells(["1", "2", "3", "4", "5"], choices=CHOICES)]
    assert len(keys) == len(set(keys)) and keys.count("expert") == 1 and keys.count("drop2-none") == 1
    with pytest.raises(ValueError, match="unknown table"):
        table_cells("9")
    # the other robots: the key table in two settings (thigh, torso), the Hopper rules unchanged
    walker = replace(PROFILES["paper"], task="walker2d")
    key = [c.key for c in table_cells("2", {(1,): CHOICES[(1,)]}, walker)]
    assert key == ["expert", "oracle", "drop1-none", "drop1-none-noprev", "drop1-history", "drop1-physics",
                   "drop1-ppca2", "drop1-vae1", "drop1-lgssm8", "drop1-dmm16", "drop1-random8", "drop1-none-mask",
                   "drop1-none-maskexp", "drop1-lgssm8-mask", "drop1-lgssm8-maskexp", "drop1-lgssmint32",
                   "drop1-lgssmint32-mask", "drop1-lgssmint32-maskexp", "drop1-none-dagger"]  # k = 16 + 16 kept
    with pytest.raises(ValueError, match="unknown table '3'"):
        table_cells("3", CHOICES, walker)
    with pytest.raises(ValueError, match="needs the k choices"):
        table_cells("1")
    with pytest.raises(ValueError, match="latent_dim"):
        CellConfig(deconfounder="ppca", latent_dim=0)
    # cells sharing a factor-model fit say so; the k=1 rows fit their own
    assert CellConfig((2,), "ppca", 2, True).fit_key == CellConfig((2,), "ppca", 2).fit_key == "drop2-ppca2"
    assert CellConfig((2,), "none").fit_key is None and CellConfig((2,), "lgssm", 8, demos=5).fit_key == "drop2-lgssm8-n5"


def test_the_study_models_come_from_the_registry_in_the_tables_order():
    from deconf.il.paper.protocol import DECONFOUNDERS, SEQUENCE_MODELS, STATIC_MODELS
    from deconf.models import MODELS

    assert STATIC_MODELS == ("ppca", "vae", "pf", "def") and SEQUENCE_MODELS == ("lgssm", "dmm")  # the v2 order
    assert (*STATIC_MODELS, *SEQUENCE_MODELS) == tuple(MODELS)
    assert all(MODELS[m].sequential for m in SEQUENCE_MODELS) and not any(MODELS[m].sequential for m in STATIC_MODELS)
    assert set(MODELS) <= set(DECONFOUNDERS)


def test_protocol_record_resolves_every_bc_setting():
    rec = protocol_record(PROFILES["paper"], ["1"], CHOICES)
    assert rec["bc"]["robust"] is True and rec["bc"]["members"] == 3 and rec["bc"]["output"] == "tanh"
    assert rec["bc"]["epochs"] == PROFILES["paper"].bc_epochs
    assert rec["choices"]["2"]["best_sequence"] == "lgssm" and "drop2-lgssm8-maskexp" in rec["tables"]["1"]["rows"]
    assert PROFILES["paper"].mask_settings("expert").iterations == 4
    assert PROFILES["paper"].mask_settings("policy").iterations == 8
    assert PROFILES["paper-v1"].mask_settings("expert").iterations == PROFILES["paper-v1"].mask.iterations


def test_bootstrap_interval_covers_the_mean_about_95_percent():
    rng = np.random.default_rng(0)
    hits = [lo <= 0 <= hi for lo, hi in (bootstrap_ci(rng.normal(size=30), n_boot=2000, seed=i) for i in range(300))]
    assert 0.88 < np.mean(hits) < 0.99


def test_heldout_r2_and_random_projection():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1000, 4))
    ids = np.repeat(np.arange(10), 100)
    assert heldout_r2(x, x[:, :1] * 2 + 1, ids) > 0.999
    assert heldout_r2(x, rng.normal(size=(1000, 1)), ids) < 0.05
    rp = RandomProjection(x, 2, seed=0)
    assert rp.transform(x[:5]).shape == (5, 2)
    np.testing.assert_array_equal(rp.transform(x), RandomProjection(x, 2, seed=0).transform(x))


def _sweep_cmd(out: Path, root: Path, seeds: int = 2) -> list[str]:
    code = (
        "from deconf.il.paper.sweep import run_sweep; "
        f"run_sweep(['1'], seeds={seeds}, profile='smoke', out={str(out)!r}, workers=1, only={SMOKE_ONLY!r}, "
        f"root={str(root)!r}, progress=False)"
    )
    return [sys.executable, "-c", code]


@needs_expert
def test_sweep_survives_sigkill_and_resumes_without_losing_cells(tmp_path):
    root = tmp_path / "datasets"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    clean = tmp_path / "clean"
    subprocess.run(_sweep_cmd(clean, root), check=True, env=env, capture_output=True)
    ref = xr.open_dataset(clean / "results.nc", engine="h5netcdf").load()

    out = tmp_path / "killed"
    proc = subprocess.Popen(_sweep_cmd(out, root), env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "cells").glob("*.nc")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in (out / "cells").glob("*.nc")}
    assert 1 <= len(finished) < 4, "the kill should land mid-sweep"
    assert not (out / "results.nc").exists()

    subprocess.run(_sweep_cmd(out, root), check=True, env=env, capture_output=True)
    for p, mtime in finished.items():
        assert p.stat().st_mtime_ns == mtime, f"{p.name} was recomputed"
    res = xr.open_dataset(out / "results.nc", engine="h5netcdf").load()
    assert res.sizes["config"] == 2 and res.sizes["seed"] == 2
    np.testing.assert_array_equal(res["returns"].values, ref["returns"].values)  # same seeds, same numbers
    np.testing.assert_array_equal(res["curve"].values, ref["curve"].values)
    assert not list((out / "cells").glob("*.tmp*"))


@needs_expert
def test_workers_end_when_the_sweep_is_killed(tmp_path):
    """SIGKILL of the sweep alone (not its process group, e.g. ``kill PID`` or a job scheduler) also ends its
    worker processes: no orphan keeps running cells beside a resumed sweep."""
    code = (
        "from deconf.il.paper.sweep import run_sweep; "
        f"run_sweep(['1'], seeds=3, profile='smoke', out={str(tmp_path / 'out')!r}, workers=2, only={SMOKE_ONLY!r}, "
        f"root={str(tmp_path / 'datasets')!r}, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not list((tmp_path / "out" / "cells").glob("*.nc")):
        time.sleep(0.05)
    assert proc.poll() is None, "the sweep ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30
    alive = True
    while alive and time.time() < deadline:
        try:
            os.killpg(proc.pid, 0)  # any process left in the sweep's group?
            time.sleep(0.2)
        except ProcessLookupError:
            alive = False
    if alive:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not alive, "worker processes outlived the killed sweep"


@needs_expert
def test_ray_executor_matches_local_executor(tmp_path):
    pytest.importorskip("ray")
    from deconf.il.paper.sweep import run_sweep

    root = tmp_path / "datasets"
    kw = dict(seeds=1, profile="smoke", only="drop2-none-maskexp", root=str(root), progress=False, echo=lambda s: None)
    local = run_sweep(["1"], out=tmp_path / "local", workers=1, **kw)
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    remote = run_sweep(["1"], out=tmp_path / "ray", executor="ray", **kw)
    a = xr.open_dataset(local, engine="h5netcdf").load()
    b = xr.open_dataset(remote, engine="h5netcdf").load()
    for var in ("returns", "curve", "mask", "pvalue", "r2_z"):
        np.testing.assert_array_equal(a[var].values, b[var].values)
    # a local instance's workers run at this process's niceness, not Ray's default 15 (starved beside other work)
    from deconf.il.paper.executors import _run_ray

    got = []
    _run_ray(lambda inc: os.nice(inc), [(0,)], [1], None, lambda value, w: got.append(value))
    assert got == [os.nice(0)] and "RAY_worker_niceness" not in os.environ


@needs_expert
def test_report_renders_from_results_file_alone(tmp_path):
    from deconf.il.paper.sweep import run_sweep

    path = run_sweep(["1"], seeds=2, profile="smoke", out=tmp_path / "r", workers=1, only=SMOKE_ONLY,
                     root=str(tmp_path / "datasets"), progress=False, echo=lambda s: None)
    res = xr.open_dataset(path, engine="h5netcdf")
    assert set(res["returns"].dims) == {"config", "seed", "episode"}
    assert res["curve"].dims == ("config", "seed", "iteration")
    assert "versions" in res.attrs and "profile" in res.attrs and "protocol" in res.attrs
    masked = res["mask_learning"].values == 1
    for m, rm in zip(res["mask"].values[masked].ravel(), res["refit_mask"].values[masked].ravel(), strict=True):
        assert rm in (m, "1" * len(m)), (m, rm)  # the guard keeps the search's graph or all inputs
    assert all(v == "" for v in res["refit_mask"].values[~masked].ravel())
    report_dir = tmp_path / "report"
    out = write_report(path, report_dir)
    md = (report_dir / "RESULTS.md").read_text()
    assert "no deconfounder, mask learning (expert query)" in md and "Table 1" in md and "refit" in md
    summary = md.split("## Summary", 1)[1].split("## The tables", 1)[0]  # Tables 1-3 side by side, by role
    assert "| plain BC | " in summary and "| mask, expert query: conditioned / refit | " in summary
    for f in out["files"]:
        assert Path(f).stat().st_size > 0
    assert cell_path(tmp_path / "r", table_cells("5")[0], 0).name == "expert__seed0.nc"


def test_assemble_keeps_strings_of_different_widths(tmp_path):
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.sweep import _write_atomic, assemble, result_to_dataset

    cells = [CellConfig(deconfounder="expert"), CellConfig((2,), "none", 0, True)]
    results = [CellResult(np.ones(2), np.arange(2), np.zeros(3)),
               CellResult(np.ones(2), np.arange(2), np.zeros(3), mask="1101", input_names="x0,x1,x3,a_prev0")]
    for c, r in zip(cells, results):
        _write_atomic(result_to_dataset(c, 0, r), cell_path(tmp_path, c, 0))
    res = xr.open_dataset(assemble(tmp_path, cells, 1, tables=["1"], profile=PROFILES["smoke"], choices=CHOICES),
                          engine="h5netcdf")
    assert str(res["mask"].sel(config="drop2-none-mask").values[0]) == "1101"
    assert str(res["inputs"].sel(config="drop2-none-mask").values[0]) == "x0,x1,x3,a_prev0"


def test_assemble_stacks_cells_written_before_a_variable_existed(tmp_path):
    """A cell file from before fit_seconds was recorded stacks with newer ones (NaN there), and the cost report
    counts the fit once, in the cell that made it."""
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.report import markdown_cost
    from deconf.il.paper.sweep import _write_atomic, assemble, result_to_dataset

    cells = [CellConfig((2,), "ppca", 2), CellConfig((2,), "ppca", 2, True)]
    r = CellResult(np.ones(2), np.arange(2), np.zeros(3), seconds=10.0)
    _write_atomic(result_to_dataset(cells[0], 0, r).drop_vars("fit_seconds"), cell_path(tmp_path, cells[0], 0))
    _write_atomic(result_to_dataset(cells[0], 1, r, fit_seconds=30.0), cell_path(tmp_path, cells[0], 1))
    for s in (0, 1):
        _write_atomic(result_to_dataset(cells[1], s, r), cell_path(tmp_path, cells[1], s))
    res = xr.open_dataset(assemble(tmp_path, cells, 2, tables=["1"], profile=PROFILES["smoke"], choices=CHOICES),
                          engine="h5netcdf").load()
    np.testing.assert_array_equal(res["fit_seconds"].values, [[np.nan, 30.0], [0.0, 0.0]])
    assert "| PPCA z | 1 | 2 | 10 | 1 | 30 |" in markdown_cost(res)


def test_assemble_reports_a_partial_sweep_with_missing_cells_as_nan(tmp_path):
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.report import markdown_tables, summarize
    from deconf.il.paper.sweep import _write_atomic, assemble, result_to_dataset

    cells = [CellConfig(deconfounder="expert"), CellConfig((2,), "none")]
    for s_ in (0, 1):
        _write_atomic(result_to_dataset(cells[0], s_, CellResult(np.full(2, 10.0 + s_), np.arange(2), np.zeros(3))),
                      cell_path(tmp_path, cells[0], s_))
    _write_atomic(result_to_dataset(cells[1], 0, CellResult(np.full(2, 5.0), np.arange(2), np.zeros(3))),
                  cell_path(tmp_path, cells[1], 0))
    with pytest.raises(FileNotFoundError, match="not done yet"):
        assemble(tmp_path, cells, 2, tables=["1"], profile=PROFILES["smoke"], choices=CHOICES)
    res = xr.open_dataset(assemble(tmp_path, cells, 2, tables=["1"], profile=PROFILES["smoke"], choices=CHOICES,
                                   allow_missing=True), engine="h5netcdf").load()
    assert res.attrs["missing_cells"] == 1
    summ = summarize(res)
    assert float(summ["mean"].sel(config="drop2-none")) == 5.0 and int(summ.n_seeds.sel(config="drop2-none")) == 1
    assert float(summ["mean"].sel(config="expert")) == 10.5 and int(summ.n_seeds.sel(config="expert")) == 2
    assert "| 1 |" in markdown_tables(res)


@pytest.fixture(scope="module")
def same_numerics_as_the_committed_cells():
    """Skip a bit-for-bit test of cells written before the host was recorded (the first round's, results/paper)
    on a machine whose float kernels differ from the one that wrote them.

    The fingerprint (``tests/v1_host_fingerprint.json``) is the bundled expert's own returns on 8 evaluation
    episodes as that host computed them, run as the cells run them (8 sub-envs in lock-step: the batch size changes
    the rounding), with no training in between: on that machine they reproduce to the last bit; on another CPU
    (seen: an AMD EPYC host, where they differ by up to 11) plain BC's training diverges from the first differing
    rounding, so no cell can match there and the test says why instead of failing.
    """
    import json

    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import load_expert

    ref = json.loads((Path(__file__).resolve().parent / "v1_host_fingerprint.json").read_text())
    want = np.asarray(ref["returns"])
    got = evaluate(load_expert(), lambda: make_env(), len(want), seed=int(ref["episode_seeds"][0]), num_envs=8).returns
    if not np.array_equal(got, want):
        pytest.skip("this machine's float kernels differ from the one that wrote the committed cells: the expert's "
                    f"returns on the reference episodes differ by up to {np.abs(got - want).max():.3g}")


@needs_expert
@pytest.mark.slow
@pytest.mark.parametrize("key", ["drop2-none", "drop1-random1"])
def test_first_rounds_committed_cells_reproduce_bit_for_bit(key, tmp_path, same_numerics_as_the_committed_cells):
    """Two cells of results/paper/results.nc (the paper-v1 protocol) rerun from this checkout give the same
    returns to the last bit (the redesign of issue 11 preserved behaviour)."""
    from deconf.il.paper.sweep import run_one

    committed = Path(__file__).resolve().parents[1] / "results" / "paper" / "results.nc"
    ref = xr.open_dataset(committed, engine="h5netcdf").load()
    cell = next(c for c in sweep_cells_v1() if c.key == key)
    run_one(asdict(cell), 0, PROFILES["paper-v1"], str(tmp_path), None)
    new = xr.open_dataset(cell_path(tmp_path, cell, 0), engine="h5netcdf").load()
    np.testing.assert_array_equal(new["returns"].values, ref["returns"].sel(config=key, seed=0).values)
    np.testing.assert_array_equal(new["episode_seed"].values, ref["episode_seed"].sel(config=key, seed=0).values)


def sweep_cells_v1() -> list[CellConfig]:
    return [CellConfig((2,), "none"), CellConfig((1,), "random", 1)]


@needs_expert
@pytest.mark.slow
@pytest.mark.parametrize(("key", "seed"), [("drop2-none", 0), pytest.param("drop1-none", 0, marks=pytest.mark.long),
                                           pytest.param("drop1-none", 19, marks=pytest.mark.long)])
def test_committed_v2_cells_reproduce_bit_for_bit(key, seed, tmp_path, request):
    """`deconf experiment --profile paper` reproduces the committed results: three of its cells (seed 0 of two rows,
    and the last seed of the power stage's plain-BC row with the 2nd dim dropped), rerun from this checkout, give the
    committed returns to the last bit, on a host like the one that wrote them (the cell's ``host``; for a cell from
    before the host was recorded, the expert fingerprint above)."""
    from deconf.il.paper.sweep import host_id, run_one

    committed = Path(__file__).resolve().parents[1] / "results" / "v2" / "results.nc"
    ref = xr.open_dataset(committed, engine="h5netcdf").load().sel(config=key, seed=seed)
    assert np.isfinite(ref["returns"].values).all(), f"{key} seed {seed} is not in the committed results"
    written_on = str(ref["host"].values) if "host" in ref else ""
    if not written_on:
        request.getfixturevalue("same_numerics_as_the_committed_cells")
    elif written_on != host_id():
        pytest.skip(f"the committed cell was written on {written_on!r}; this host is {host_id()!r}, whose float "
                    "kernels may round differently")
    cell = next(c for c in sweep_cells(["1", "2", "3"], choices=CHOICES, profile=PROFILES["paper"]) if c.key == key)
    run_one(asdict(cell), seed, PROFILES["paper"], str(tmp_path), None)
    new = xr.open_dataset(cell_path(tmp_path, cell, seed), engine="h5netcdf").load()
    np.testing.assert_array_equal(new["returns"].values, ref["returns"].values)
    np.testing.assert_array_equal(new["episode_seed"].values, ref["episode_seed"].values)


def test_a_sweep_resumes_from_the_results_file_alone(tmp_path):
    """A clean checkout has results.nc but no cell files: the sweep restores the finished cells from it (the
    file assembled from them is identical) and runs only what is missing."""
    import shutil

    from deconf.il.paper.sweep import restore_cells, run_sweep

    kw = dict(profile="smoke", workers=1, only=SMOKE_ONLY, root=str(tmp_path / "datasets"), progress=False)
    first = run_sweep(["1"], seeds=1, out=tmp_path / "a", echo=lambda s: None, **kw)
    clean = tmp_path / "b"
    clean.mkdir()
    shutil.copy(first, clean / "results.nc")
    shutil.copytree(tmp_path / "a" / "choices", clean / "choices")
    lines: list[str] = []
    second = run_sweep(["1"], seeds=2, out=clean, echo=lines.append, **kw)
    assert any("2 finished cells restored" in line for line in lines), lines
    assert any("2 cells already done, 2 to run" in line for line in lines), lines
    old = xr.open_dataset(first, engine="h5netcdf").load()
    new = xr.open_dataset(second, engine="h5netcdf").load()
    xr.testing.assert_identical(new.drop_attrs().sel(seed=[0]), old.drop_attrs())
    assert np.isfinite(new["returns"].sel(seed=1)).all()
    with pytest.raises(ValueError, match="written by the 'smoke' profile"):
        restore_cells(clean, [], PROFILES["paper"])


def test_a_profile_without_compare_settings_cannot_choose_k(tmp_path):
    from deconf.il.paper.sweep import run_sweep

    with pytest.raises(ValueError, match="no compare settings"):
        run_sweep(["1"], seeds=1, profile="paper-v1", out=tmp_path, progress=False, echo=lambda s: None)


def test_paired_differences_compare_mask_refits_with_bc_without_the_previous_action(tmp_path):
    """The mask rows' refit is compared with plain BC without the previous action (what dropping it should
    match), and that row with plain BC (what the previous action costs); the summary shows the row."""
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.report import markdown_summary, paired_differences
    from deconf.il.paper.sweep import _write_atomic, assemble, result_to_dataset

    plain, noprev = CellConfig((2,), "none"), CellConfig((2,), "none", prev_action=False)
    mask = CellConfig((2,), "none", 0, True)
    returns = {plain.key: [5.0, 7.0], noprev.key: [9.0, 8.0], mask.key: [6.0, 6.0]}
    for c in (plain, noprev, mask):
        for s in (0, 1):
            r = CellResult(np.full(2, returns[c.key][s]), np.arange(2), np.zeros(3),
                           refit_returns=np.full(2, 10.0 + s) if c is mask else None)
            _write_atomic(result_to_dataset(c, s, r), cell_path(tmp_path, c, s))
    res = xr.open_dataset(assemble(tmp_path, [plain, noprev, mask], 2, tables=["1"], profile=PROFILES["smoke"],
                                   choices=CHOICES), engine="h5netcdf").load()
    diffs = {d["comparison"]: d["mean"] for d in paired_differences(res, "1")}
    label = lambda c: str(res.label.sel(config=c.key).values)  # noqa: E731
    assert diffs[f"{label(noprev)} - plain BC"] == pytest.approx(2.5)  # (4 + 1) / 2
    assert diffs[f"{label(mask)}, refit - plain BC without the previous action"] == pytest.approx(2.0)  # (1 + 3) / 2
    assert diffs[f"{label(mask)}, refit - plain BC"] == pytest.approx(4.5)  # (5 + 4) / 2
    assert "| plain BC without the previous action | 8 [" in markdown_summary(res)


def test_power_table_lists_rows_wider_than_a_tenth_of_the_expert(tmp_path):
    """Issue 13's power criterion: a row whose interval over seeds is wider than +-10% of the expert's return is
    listed with the seeds it would need (1/sqrt scaling); a narrow row, a one-seed row and a file without an
    expert row are not; a mask row is judged by its refit (the final policy)."""
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.report import markdown_power, power_table
    from deconf.il.paper.sweep import _write_atomic, assemble, result_to_dataset

    expert, plain, noprev = CellConfig(deconfounder="expert"), CellConfig((2,), "none"), CellConfig((2,), "none", prev_action=False)
    mask, single = CellConfig((2,), "none", 0, True), CellConfig((2,), "history")
    returns = {expert.key: [100.0, 100.0], plain.key: [0.0, 100.0], noprev.key: [100.0, 101.0], mask.key: [0.0, 100.0]}
    for c, seeds in ((expert, 2), (plain, 2), (noprev, 2), (mask, 2), (single, 1)):
        for s in range(seeds):
            r = CellResult(np.full(2, returns.get(c.key, [0.0])[s]), np.arange(2), np.zeros(3),
                           refit_returns=np.full(2, 100.0 + s) if c is mask else None)
            _write_atomic(result_to_dataset(c, s, r), cell_path(tmp_path, c, s))
    cells = [expert, plain, noprev, mask, single]
    res = xr.open_dataset(assemble(tmp_path, cells, 2, tables=["1"], profile=PROFILES["smoke"], choices=CHOICES,
                                   allow_missing=True), engine="h5netcdf").load()
    rows = power_table(res)
    assert [r["config"] for r in rows] == [plain.key]  # the mask row's refit (100, 101) is narrow
    assert rows[0]["half_width"] == pytest.approx(50.0) and rows[0]["target"] == pytest.approx(10.0)
    assert rows[0]["seeds_needed"] == 50  # 2 x (50 / 10)^2
    assert f"| {plain.key}: " in markdown_power(res)
    assert [r["config"] for r in power_table(res, 0.004)] == [plain.key, noprev.key, mask.key]  # 0.5 > 0.4
    assert power_table(res.drop_sel(config=expert.key)) == [] and markdown_power(res, 0.9) == ""
    with pytest.raises(ValueError, match="frac"):
        power_table(res, 1.5)


@needs_expert
def test_check_seeds_skip_the_check_and_change_nothing_else(tmp_path):
    """A seed at or above ``check_seeds`` skips the held-out check: the same z (so the same cell), no check numbers."""
    from dataclasses import replace

    from deconf.il.paper.cell import fit_substitute
    from deconf.il.paper.sweep import _demos

    prof = PROFILES["smoke"]
    demos, _ = _demos(prof, str(tmp_path / "datasets"))
    cell = CellConfig((2,), "ppca", 2)
    checked, nums = fit_substitute(cell, demos, replace(prof, check_seeds=None), seed=1)
    skipped, none = fit_substitute(cell, demos, replace(prof, check_seeds=1), seed=1)
    assert set(nums) == {"pvalue", "calibration"} and none == {} and skipped.check is None
    np.testing.assert_array_equal(checked.z, skipped.z)
    _, below = fit_substitute(cell, demos, replace(prof, check_seeds=2), seed=1)
    assert set(below) == {"pvalue", "calibration"}
    assert PROFILES["paper"].check_seeds == 3


def test_paired_differences_pair_only_cells_of_one_host(tmp_path):
    """A seed whose two cells ran on different hosts is left out of a paired difference (and counted), cells
    from before the host was recorded ("") pair only with each other, and every new cell records this host."""
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.report import markdown_tables, paired_differences
    from deconf.il.paper.sweep import _write_atomic, assemble, host_id, result_to_dataset

    plain, mask = CellConfig((2,), "none"), CellConfig((2,), "none", 0, True)
    hosts = {plain.key: ["A", "A", "", "B"], mask.key: ["A", "B", "", "A"]}
    for c in (plain, mask):
        for s in range(4):
            r = CellResult(np.full(2, 100.0 * (s + 1) + (5.0 if c is mask else 0.0)), np.arange(2), np.zeros(3),
                           refit_returns=np.full(2, 1.0) if c is mask else None)
            ds = result_to_dataset(c, s, r)
            assert ds["host"].item() == host_id()
            _write_atomic(ds.assign(host=((), hosts[c.key][s])), cell_path(tmp_path, c, s))
    res = xr.open_dataset(assemble(tmp_path, [plain, mask], 4, tables=["1"], profile=PROFILES["smoke"],
                                   choices=CHOICES), engine="h5netcdf").load()
    label = str(res.label.sel(config=mask.key).values)
    d = {x["comparison"]: x for x in paired_differences(res, "1")}[f"{label} - plain BC"]
    assert (d["n"], d["other_host"], d["mean"]) == (2, 2, pytest.approx(5.0))  # seeds 0 (A, A) and 2 ("", "")
    assert "(2 left out: other host)" in markdown_tables(res)
    res["host"].loc[{"config": mask.key}] = "C"  # no seed on one host: the comparison stays, with n = 0
    d = {x["comparison"]: x for x in paired_differences(res, "1")}[f"{label} - plain BC"]
    assert (d["n"], d["other_host"]) == (0, 4) and np.isnan(d["mean"])
    assert "(no seed pairs cells of one host) | 0 (4 left out: other host) |" in markdown_tables(res)


def test_host_id_names_the_cpu_the_libraries_and_the_expert():
    from deconf.il.paper.sweep import host_id

    parts = host_id().split("; ")
    assert parts[0] and any(p.startswith("torch ") for p in parts) and parts[-1].startswith("expert ")


def test_plan_puts_cells_that_share_inputs_or_a_fit_in_one_job(tmp_path):
    """Plain BC with its mask cells (same inputs) share a job, so their BC fits are shared; a factor model's cells
    share one; DAgger (nothing to share) and other inputs run apart; seed-major order."""
    from deconf.il.paper.sweep import plan

    cells = [CellConfig((2,), "none"), CellConfig((2,), "none", 0, True),
             CellConfig((2,), "none", 0, True, mask_mode="expert"), CellConfig((2,), "none", dagger=True),
             CellConfig((2,), "none", prev_action=False), CellConfig((1,), "none"),
             CellConfig((2,), "ppca", 2), CellConfig((2,), "ppca", 2, True)]
    jobs = plan(cells, 2, tmp_path)
    assert [s for _, s in jobs] == [0] * 5 + [1] * 5
    assert [[c.key for c in g] for g, _ in jobs[:5]] == [
        ["drop2-none", "drop2-none-mask", "drop2-none-maskexp"], ["drop2-none-dagger"], ["drop2-none-noprev"],
        ["drop1-none"], ["drop2-ppca2", "drop2-ppca2-mask"]]


def test_plan_runs_only_the_given_seeds_in_their_order(tmp_path):
    """``order`` picks seeds and their order (e.g. the paper profile's cheaper seeds, without the held-out check,
    first); bad orders are refused before anything runs."""
    from deconf.il.paper.sweep import check_seed_order, plan, run_sweep

    cells = [CellConfig((2,), "none"), CellConfig((2,), "ppca", 2)]
    jobs = plan(cells, 10, tmp_path, [0, 3, 4, 1])
    assert [s for _, s in jobs] == [0, 0, 3, 3, 4, 4, 1, 1]
    assert [s for _, s in plan(cells, 10, tmp_path)] == [s for s in range(10) for _ in range(2)]
    assert check_seed_order((2, 0), 3) == [2, 0]
    for bad, match in (([3], "outside 0 .. 2"), ([0, 0], "repeats"), ([], "empty"), ([True], "integers"),
                       ("01", "integers"), ([0.5], "integers")):
        with pytest.raises(ValueError, match=match):
            check_seed_order(bad, 3)
    with pytest.raises(ValueError, match="outside"):
        run_sweep(["1"], seeds=2, run_seeds=[2], profile="smoke", out=tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_a_sweep_over_some_seeds_leaves_the_others_missing(tmp_path):
    from deconf.il.paper.sweep import run_sweep

    lines: list[str] = []
    path = run_sweep(["1"], seeds=2, run_seeds=[1], out=tmp_path / "a", profile="smoke", workers=1, only=SMOKE_ONLY,
                     root=str(tmp_path / "datasets"), progress=False, echo=lines.append)
    assert any("(seeds 1 of 2)" in line for line in lines), lines
    res = xr.open_dataset(path, engine="h5netcdf").load()
    assert np.isnan(res["returns"].sel(seed=0)).all() and np.isfinite(res["returns"].sel(seed=1)).all()


def test_cli_run_seeds_parses_ranges_and_refuses_bad_ones(capsys):
    from deconf.cli import _seed_list, main

    assert _seed_list("0,3-5,1") == [0, 3, 4, 5, 1]
    for bad in ("a", "3-1", "-1", "1-"):
        with pytest.raises(Exception, match="expected seeds like 0,3-9"):
            _seed_list(bad)
    assert main(["experiment", "--seeds", "3", "--run-seeds", "0,3", "--profile", "smoke"]) != 0
    assert "--run-seeds" in capsys.readouterr().err


def test_shared_bc_is_train_bc_bit_for_bit_and_keys_on_everything_it_reads():
    """The memo returns the very policy ``train_bc`` would train: same predictions bit for bit as a fresh fit,
    one fit for equal arguments (a refit on all columns is plain BC), new fits when data or settings differ."""
    import torch

    from deconf.il.bc import train_bc
    from deconf.il.paper import cell as cellmod

    cellmod._BC_MEMO.clear()
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(200, 4)), rng.normal(size=(200, 2))
    kw = {"epochs": 2, "seed": 3, "robust": True, "progress": False}
    p = cellmod.shared_bc(x, y, **kw)
    np.testing.assert_array_equal(p.predict(x), train_bc(x, y, **kw).predict(x))
    assert cellmod.shared_bc(x, y, **{**kw, "progress": True}) is p
    assert cellmod.shared_bc(x, y, columns=[0, 1, 2, 3], **kw) is p
    others = [cellmod.shared_bc(x, y, **{**kw, "seed": 4}), cellmod.shared_bc(x, y, columns=[0, 2], **kw),
              cellmod.shared_bc(x + 1e-9, y, **kw), cellmod.shared_bc(x, y, graph_conditioned=True, **kw)]
    assert all(o is not p for o in others) and len({id(o) for o in others}) == 4
    assert cellmod.shared_bc(x, y, **{**kw, "seed": np.int64(3)}) is p  # defaults and numpy scalars normalized
    plain_kw = {"epochs": 2, "seed": 3, "progress": False}
    assert cellmod.shared_bc(x, y, **plain_kw) is cellmod.shared_bc(x, y, robust=False, **plain_kw)
    # array-valued settings are keyed by their bytes (a tensor's repr would elide the middle of a long one)
    ids = torch.zeros(2000)
    changed = ids.clone()
    changed[1000] = 1.0
    assert cellmod._bc_key(x, y, {"episode_ids": ids}) != cellmod._bc_key(x, y, {"episode_ids": changed})
    assert cellmod._bc_key(x, y, {"episode_ids": np.array([object()] * 200)}) is None  # not plain data: no memo
    cellmod._BC_MEMO.clear()


def test_shared_bc_store_reloads_a_fit_bit_for_bit_in_another_process_and_refits_a_damaged_file(tmp_path):
    """With ``store``, a fit is saved once and a process with an empty memo loads it instead of training (the same
    predictions bit for bit); a damaged file is refitted and rewritten; other settings get their own file."""
    from deconf.il import bc as bcmod
    from deconf.il.paper import cell as cellmod

    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(120, 4)), rng.normal(size=(120, 2))
    kw = {"epochs": 2, "seed": 0, "robust": True, "progress": False}
    cellmod._BC_MEMO.clear()
    first = cellmod.shared_bc(x, y, store=tmp_path, **kw)
    files = sorted(tmp_path.glob("*.safetensors"))
    assert len(files) == 1
    cellmod._BC_MEMO.clear()  # as a new process would start
    trained = []
    orig = cellmod.train_bc
    cellmod.train_bc = lambda *a, **k: trained.append(1) or orig(*a, **k)
    try:
        import torch

        torch.manual_seed(3)
        again = cellmod.shared_bc(x, y, store=tmp_path, **kw)
        after_load = torch.rand(1)
        torch.manual_seed(3)
        assert torch.equal(after_load, torch.rand(1))  # a store hit leaves the global RNG alone, as a fit does
        assert not trained and again is not first
        np.testing.assert_array_equal(again.predict(x), first.predict(x))
        cellmod._BC_MEMO.clear()
        files[0].write_bytes(files[0].read_bytes()[:200])  # cut short
        refit = cellmod.shared_bc(x, y, store=tmp_path, **kw)
        assert trained == [1]
        np.testing.assert_array_equal(refit.predict(x), first.predict(x))
        assert bcmod.load_policy(files[0]).predict(x).tolist() == first.predict(x).tolist()  # rewritten whole
        cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 1})
        assert len(list(tmp_path.glob("*.safetensors"))) == 2
        in_memory = cellmod.shared_bc(x, y, **{**kw, "seed": 2})  # trained without the store...
        cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 2})  # ...is written when a caller names it
        assert len(list(tmp_path.glob("*.safetensors"))) == 3 and trained == [1, 1, 1]
        cellmod._BC_MEMO.clear()
        np.testing.assert_array_equal(cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 2}).predict(x),
                                      in_memory.predict(x))
        assert trained == [1, 1, 1]
    finally:
        cellmod.train_bc = orig
        cellmod._BC_MEMO.clear()


def test_shared_evaluate_is_evaluate_once_per_policy_mask_setting_and_seed():
    """The evaluation memo returns what evaluate returns, rolls out once for the same (policy, mask, setting,
    episodes, seed), keys a bound predict by its policy, and rolls out again when any of them changes."""
    from deconf.il.bc import train_bc
    from deconf.il.evaluate import evaluate
    from deconf.il.input_layout import InputLayout
    from deconf.il.paper import cell as cellmod

    layout = InputLayout(11, 3, (2,), True)
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(64, layout.width)), rng.uniform(-1, 1, size=(64, 3))
    plain, cond = train_bc(x, y, epochs=1, seed=0), train_bc(x, y, epochs=1, seed=0, graph_conditioned=True)

    def setting(sub=None, steps=20):
        return cellmod._EvalSetting(layout, sub, "Hopper-v5", (("max_episode_steps", steps),),
                                    lambda: layout.make_env("Hopper-v5", max_episode_steps=steps), None)

    calls = []

    def counted(*a, **k):
        calls.append(1)
        return evaluate(*a, **k)

    where = setting()
    cellmod._EVAL_MEMO.clear()
    orig, cellmod.evaluate = cellmod.evaluate, counted
    try:
        first = cellmod.shared_evaluate(plain, where, 3, seed=5)
        ref = evaluate(plain, where.env_fn, 3, seed=5)
        np.testing.assert_array_equal(first.returns, ref.returns)
        assert cellmod.shared_evaluate(plain.predict, setting(), 3, seed=5) is first and len(calls) == 1
        mask = np.ones(layout.width, dtype=np.float32)
        mask[-3:] = 0
        masked = cellmod.shared_evaluate(cond, where, 3, seed=5, mask=mask)
        np.testing.assert_array_equal(masked.returns,
                                      evaluate(lambda o: cond.predict(o, mask=mask), where.env_fn, 3, seed=5).returns)
        assert cellmod.shared_evaluate(cond, where, 3, seed=5, mask=mask.astype(np.float64)) is masked
        n = len(calls)
        for other in (lambda: cellmod.shared_evaluate(plain, where, 3, seed=6),
                      lambda: cellmod.shared_evaluate(plain, where, 2, seed=5),
                      lambda: cellmod.shared_evaluate(plain, setting(steps=10), 3, seed=5),
                      lambda: cellmod.shared_evaluate(plain, setting(sub=object()), 3, seed=5),
                      lambda: cellmod.shared_evaluate(cond, where, 3, seed=5, mask=np.ones(layout.width)),
                      lambda: cellmod.shared_evaluate(train_bc(x, y, epochs=1, seed=0), where, 3, seed=5)):
            other()
            n += 1
            assert len(calls) == n  # each is a new rollout
    finally:
        cellmod.evaluate = orig
        cellmod._EVAL_MEMO.clear()


@needs_expert
def test_a_mask_cell_is_the_same_with_a_warm_or_cold_bc_memo(tmp_path):
    """Sharing BC fits and evaluations changes no number: the mask cells run after plain BC (memos warm) equal the
    same cells run alone (memos cleared), returns and refits bit for bit."""
    from deconf.il.paper import cell as cellmod
    from deconf.il.paper.cell import run_cell
    from deconf.il.paper.sweep import _demos

    prof = PROFILES["smoke"]
    demos, expert = _demos(prof, str(tmp_path / "datasets"))
    plain = CellConfig((2,), "none")
    masks = [CellConfig((2,), "none", 0, True), CellConfig((2,), "none", 0, True, mask_mode="expert")]
    cellmod._BC_MEMO.clear()
    cellmod._EVAL_MEMO.clear()
    cellmod._MODE_CACHES.clear()
    warm = [run_cell(c, demos, prof, seed=1, expert=expert) for c in [plain, *masks]]
    assert len(cellmod._BC_MEMO) < 3 + 2 * 2  # plain, conditioned and refits: the shared ones trained once
    cold = []
    for c in masks:
        cellmod._BC_MEMO.clear()
        cellmod._EVAL_MEMO.clear()
        cellmod._MODE_CACHES.clear()
        cold.append(run_cell(c, demos, prof, seed=1, expert=expert))
    for w, c in zip(warm[1:], cold):
        np.testing.assert_array_equal(w.returns, c.returns)
        np.testing.assert_array_equal(w.refit_returns, c.refit_returns)
        np.testing.assert_array_equal(w.curve, c.curve)
        assert (w.mask, w.refit_mask, w.expert_queries, w.episodes_used) == (
            c.mask, c.refit_mask, c.expert_queries, c.episodes_used)
    cellmod._BC_MEMO.clear()
    cellmod._EVAL_MEMO.clear()


@needs_expert
def test_a_dagger_cell_takes_its_first_round_from_the_bc_store_and_changes_no_number(tmp_path):
    """A DAgger job in another process (memos empty) loads its first round, the plain BC of its inputs, from the
    store a BC cell wrote: one fit fewer, and the same returns and budgets as without the store."""
    from deconf.il.paper import cell as cellmod
    from deconf.il.paper.cell import run_cell
    from deconf.il.paper.sweep import _demos

    prof = PROFILES["smoke"]
    demos, expert = _demos(prof, str(tmp_path / "datasets"))
    store = tmp_path / "fits" / "bc"
    cellmod._BC_MEMO.clear()
    run_cell(CellConfig((2,), "none"), demos, prof, seed=2, expert=expert, bc_store=store)
    fits = []
    orig = cellmod.train_bc
    cellmod.train_bc = lambda *a, **k: fits.append(1) or orig(*a, **k)
    try:
        runs = []
        for where in (store, None):
            cellmod._BC_MEMO.clear()
            cellmod._EVAL_MEMO.clear()
            fits.clear()
            runs.append((run_cell(CellConfig((2,), "none", dagger=True), demos, prof, seed=2, expert=expert,
                                  bc_store=where), len(fits)))
    finally:
        cellmod.train_bc = orig
        cellmod._BC_MEMO.clear()
        cellmod._EVAL_MEMO.clear()
    (stored, n_stored), (fresh, n_fresh) = runs
    rounds = prof.mask_settings("expert").iterations
    assert (n_stored, n_fresh) == (rounds, rounds + 1)
    np.testing.assert_array_equal(stored.returns, fresh.returns)
    assert (stored.expert_queries, stored.episodes_used) == (fresh.expert_queries, fresh.episodes_used)


def test_skip_leaves_out_keys_after_only():
    cells = sweep_cells(["1"], "drop2-none", choices=CHOICES, profile=PROFILES["paper"], skip="dagger,noprev")
    assert [c.key for c in cells] == ["drop2-none", "drop2-none-mask", "drop2-none-maskexp"]
    assert not sweep_cells(["1"], "drop2-none", choices=CHOICES, skip="drop2")
    every = sweep_cells(["1"], choices=CHOICES)
    assert [c.key for c in sweep_cells(["1"], choices=CHOICES, skip="mask")] == [c.key for c in every
                                                                                 if "mask" not in c.key]


@needs_expert
def test_a_filtered_sweep_keeps_the_other_rows_of_the_results_file(tmp_path):
    """``only`` / ``skip`` choose what runs, not what the results file keeps: rows from an earlier run stay."""
    from deconf.il.paper.sweep import run_sweep

    kw = dict(profile="smoke", workers=1, root=str(tmp_path / "datasets"), progress=False, echo=lambda s: None)
    first = xr.open_dataset(run_sweep(["1"], seeds=1, out=tmp_path, only=SMOKE_ONLY, **kw), engine="h5netcdf").load()
    again = xr.open_dataset(run_sweep(["1"], seeds=1, out=tmp_path, only="drop2-none-mask", skip="maskexp", **kw),
                            engine="h5netcdf").load()
    assert list(again.config.values) == list(first.config.values) == ["drop2-none-mask", "drop2-none-maskexp"]
    np.testing.assert_array_equal(again["returns"].values, first["returns"].values)


def _write_returns(out: Path, cell: CellConfig, seed: int, value: float) -> None:
    from deconf.il.paper.cell import CellResult
    from deconf.il.paper.sweep import _write_atomic, result_to_dataset

    r = CellResult(np.full(2, value), np.arange(2), np.zeros(3))
    _write_atomic(result_to_dataset(cell, seed, r), cell_path(out, cell, seed))


def test_the_power_stage_targets_rows_wider_than_a_tenth_of_the_expert_from_the_first_seeds_only(tmp_path):
    """The two-stage seeds design: after ``seeds`` seeds a wide row gets ceil(n (half / target)^2) seeds, capped
    at ``max_seeds``; a narrow row and a row missing first-stage seeds get none; second-stage cells do not move
    the targets; the results file runs to the largest target, NaN past each row's own, and counts as missing only
    cells below a row's target."""
    from deconf.il.paper.sweep import power_targets, stack

    expert, wide, wider, narrow, short = (CellConfig(deconfounder="expert"), CellConfig((2,), "none"),
                                          CellConfig((1,), "none"), CellConfig((2,), "history"),
                                          CellConfig((2, 3), "none"))
    first = {expert.key: [100.0] * 4, wide.key: [75.0, 100.0, 85.0, 110.0], wider.key: [0.0, 100.0, 0.0, 100.0],
             narrow.key: [100.0, 101.0, 100.0, 101.0], short.key: [0.0, 100.0, 0.0]}
    for c in (expert, wide, wider, narrow, short):
        for s, v in enumerate(first[c.key]):
            _write_returns(tmp_path, c, s, v)
    cells = [expert, wide, wider, narrow, short]
    kw = dict(tables=["1"], profile=PROFILES["smoke"], choices=CHOICES, allow_missing=True)
    res = stack(tmp_path, cells, 4, **kw)
    half = {k: (np.subtract(*bootstrap_ci(np.array(first[k]))[::-1])) / 2 for k in (wide.key, wider.key)}
    targets = power_targets(res, 4, 12)
    assert set(targets) == {wide.key, wider.key}  # narrow: within +-10; short: 3 of its 4 first seeds
    assert 4 < targets[wide.key] == int(np.ceil(4 * (half[wide.key] / 10.0) ** 2)) < 12
    assert targets[wider.key] == 12  # would need 4 x (50 / 10)^2 = 100
    with pytest.raises(ValueError, match="at least seeds"):
        power_targets(res, 4, 3)
    for s in range(4, 12):  # the second stage, with wild values that would change a target computed from them
        _write_returns(tmp_path, wider, s, 1000.0 * (s % 2))
    full = stack(tmp_path, cells, 4, targets=targets, max_seeds=12, **kw)
    assert power_targets(full, 4, 12) == targets
    assert full.sizes["seed"] == 12 and json.loads(full.attrs["seed_targets"]) == targets
    assert np.isfinite(full["returns"].sel(config=wider.key)).all()
    assert np.isnan(full["returns"].sel(config=narrow.key, seed=slice(4, None))).all()
    # missing: short's seed 3 and wide's seeds 4 .. target-1 (narrow's seeds past 4 are not asked for)
    assert full.attrs["missing_cells"] == 1 + targets[wide.key] - 4
    assert full.attrs["seeds"] == 4 and full.attrs["max_seeds"] == 12
    # the report: wider's stage (0 / 1000 alternating) leaves it wide; its first-stage half-width is shown
    from deconf.il.paper.report import markdown_power

    md = markdown_power(full)
    assert "Power stage: the 2 rows wider than +-10% after the first 4 seeds" in md and "(1 at the cap of 12" in md
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {wider.key}: "))
    assert line.endswith(f" | {half[wider.key]:.0f} | {power_table_needed(full, wider.key)} |"), line


def power_table_needed(res: xr.Dataset, key: str) -> int:
    from deconf.il.paper.report import power_table

    return next(r["seeds_needed"] for r in power_table(res) if r["config"] == key)


def test_plan_runs_the_power_stage_after_the_first_seeds(tmp_path):
    """Second-stage jobs come after every first-stage seed, seed-major, with only the rows whose target is past
    the seed, still grouped by shared fit; finished cells are skipped."""
    from deconf.il.paper.sweep import plan

    none, ppca, ppca_mask = CellConfig((2,), "none"), CellConfig((2,), "ppca", 2), CellConfig((2,), "ppca", 2, True)
    _write_returns(tmp_path, none, 2, 1.0)
    jobs = plan([none, ppca, ppca_mask], 2, tmp_path, targets={ppca_mask.key: 4, none.key: 3})
    assert [(s, [c.key for c in g]) for g, s in jobs] == [
        (0, ["drop2-none"]), (0, ["drop2-ppca2", "drop2-ppca2-mask"]), (1, ["drop2-none"]),
        (1, ["drop2-ppca2", "drop2-ppca2-mask"]), (2, ["drop2-ppca2-mask"]), (3, ["drop2-ppca2-mask"])]
    assert [s for _, s in plan([none], 2, tmp_path, [1], targets={none.key: 5})] == [1, 3, 4]


def test_cli_refuses_max_seeds_below_seeds(capsys, tmp_path):
    from deconf.cli import main

    assert main(["experiment", "--seeds", "5", "--max-seeds", "3", "--out", str(tmp_path)]) != 0
    assert "--max-seeds (3) must be at least --seeds (5)" in capsys.readouterr().err


def test_a_sweep_with_max_seeds_plans_the_power_stage_and_assembles_it(tmp_path):
    """run_sweep with max_seeds: the rows wide after the first seeds get their second stage (here already on
    disk, so nothing runs), results.nc records the targets, and assembling again gives the same file."""
    from deconf.il.paper.sweep import run_sweep

    cells = sweep_cells(["5"], profile=PROFILES["smoke"])
    for c in cells:  # expert 100; full-none-n2 alternates 100 / 0 (wide); the others 100 / 101 (narrow)
        for s in range(8):
            _write_returns(tmp_path, c, s, 100.0 if c.key == "expert" else
                           (100.0 - 100.0 * (s % 2) if c.key == "full-none-n2" else 100.0 + s % 2))
    lines: list[str] = []
    kw = dict(seeds=4, max_seeds=8, profile="smoke", out=tmp_path, workers=1, root=str(tmp_path / "datasets"),
              progress=False, echo=lines.append)
    res = xr.open_dataset(run_sweep(["5"], **kw), engine="h5netcdf").load()
    assert any("power stage: 1 rows" in line and "0 cells to run" in line for line in lines), lines
    assert json.loads(res.attrs["seed_targets"]) == {"full-none-n2": 8} and res.attrs["missing_cells"] == 0
    assert res.sizes["seed"] == 8 and np.isfinite(res["returns"].sel(config="full-none-n2")).all()
    assert np.isnan(res["returns"].sel(config="oracle-n2", seed=slice(4, None))).all()
    again = xr.open_dataset(run_sweep(["5"], assemble_only=True, **kw), engine="h5netcdf").load()
    xr.testing.assert_identical(again.drop_attrs(), res.drop_attrs())
    assert again.attrs["seed_targets"] == res.attrs["seed_targets"]
    lines.clear()
    plain = xr.open_dataset(run_sweep(["5"], **{**kw, "max_seeds": None}), engine="h5netcdf").load()
    assert plain.sizes["seed"] == 4 and any("cells past seed 3" in line for line in lines), lines
    with pytest.raises(ValueError, match="max_seeds must be an integer >= seeds"):
        run_sweep(["5"], **{**kw, "max_seeds": 3})


def test_table_6_is_the_integrator_lgssm_at_a_fixed_k():
    """Table 6 (issue 31): Table 2's z and guarded-combination rows with the integrator LGSSM, k = 16 plain
    states + one integrator per kept column, no compare; not part of a sweep that names no tables."""
    from deconf.il.paper.protocol import TABLES, CellKey, tables_dims

    keys = [c.key for c in table_cells("6")]  # no choices needed
    assert keys == ["drop1-physics", "drop1-lgssmint26", "drop1-lgssmint26-mask", "drop1-lgssmint26-maskexp"]
    assert tables_dims(["6"]) == [] and tables_dims(["2", "6"]) == [(1,)]
    assert {c.fit_key for c in table_cells("6")} == {None, "drop1-lgssmint26"}
    assert str(CellKey.parse("drop1-lgssmint26-maskexp")) == "drop1-lgssmint26-maskexp"
    assert PROFILES["paper"].factor_model("lgssmint") == ("lgssm", {"inputs": "integrators"})
    assert PROFILES["smoke"].factor_model("lgssmint") == ("lgssm", {"max_iter": 20, "inputs": "integrators"})
    assert [t for t in sorted(TABLES) if TABLES[t].default] == ["1", "2", "3", "4", "5"]
    # Tables 7 and 8: the same rows where Tables 1 and 3 hide the thigh (and leg) angles, k = 16 + kept columns
    assert [c.key for c in table_cells("7")] == ["drop2-physics", "drop2-lgssmint26", "drop2-lgssmint26-mask",
                                                 "drop2-lgssmint26-maskexp"]
    assert [c.key for c in table_cells("8")][1] == "drop2_3-lgssmint25" and tables_dims(["7", "8"]) == []
    assert all(TABLES[t].beside[2] == f"{TABLES[t].drop_dims.key}-lgssm16" for t in "678")
    # the other tables' rows are unchanged by it
    assert not any("lgssmint" in c.key for t in "12345" for c in table_cells(t, CHOICES))


@needs_expert
def test_smoke_sweep_of_table_6_and_its_report_beside_a_reference(tmp_path):
    """A smoke sweep of Table 6 runs without k choices, and its report renders, beside the committed rows of the
    reference file when one is there (a copy of the committed results/v2), else with a note."""
    import shutil

    from deconf.il.paper.sweep import run_sweep

    out = tmp_path / "runs" / "torso"
    path = run_sweep(["6"], seeds=1, profile="smoke", out=out, workers=1, root=str(tmp_path / "datasets"),
                     progress=False, echo=lambda s: None)
    res = xr.open_dataset(path, engine="h5netcdf").load()
    assert list(res.config.values) == ["drop1-physics", "drop1-lgssmint26", "drop1-lgssmint26-mask",
                                       "drop1-lgssmint26-maskexp"]
    assert np.isfinite(res["returns"]).all() and not (out / "choices").exists()
    assert float(res["r2_xz"].sel(config="drop1-lgssmint26", seed=0)) > 0.9  # the torso angle, from [x, z]
    record = json.loads(res.attrs["protocol"])
    assert record["models"]["lgssmint"]["inputs"] == "integrators" and record["tables"]["6"]["reference"]
    rep = write_report(path)
    md = Path(rep["files"][0]).read_text()
    assert "### Table 6" in md and "integrator LGSSM (k=26), mask learning (expert query)" in md
    assert "are not beside this folder" in md and (out / "returns_table6.png").exists()
    committed = Path(__file__).resolve().parents[1] / "results" / "v2" / "results.nc"
    if committed.exists():
        (tmp_path / "runs" / "v2").mkdir()
        shutil.copy(committed, tmp_path / "runs" / "v2" / "results.nc")
        md = Path(write_report(path)["files"][0]).read_text()
        assert "Beside the committed rows of v2/results.nc" in md and "| v2/results.nc | LGSSM (k=16), no mask |" in md
        assert "No paired differences: this run's profile is 'smoke'" in md  # smoke cells never pair with paper's


@needs_expert
def test_rerun_checks_recomputes_the_check_columns_of_the_same_fit_and_refuses_another(tmp_path):
    """benchmarks/rerun_checks.py refits each sequence-model fit with check columns, verifies it is the committed fit
    (r2_z bit for bit), writes the new columns (here the same: the smoke sweep already used today's check) and keeps
    its progress; a results file whose r2_z does not match the refit is refused, its columns left alone."""
    import importlib.util

    from deconf.il.paper.sweep import run_sweep

    spec = importlib.util.spec_from_file_location(
        "rerun_checks", Path(__file__).resolve().parents[1] / "benchmarks" / "rerun_checks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = run_sweep(["1"], seeds=1, profile="smoke", out=tmp_path / "r", workers=1, only="drop2-lgssm",
                     root=str(tmp_path / "datasets"), progress=False, echo=lambda s: None)
    before = xr.open_dataset(path, engine="h5netcdf").load()
    lines = []
    root = str(tmp_path / "datasets")
    mod.rerun(path, echo=lines.append, root=root)
    after = xr.open_dataset(path, engine="h5netcdf").load()
    np.testing.assert_array_equal(after["pvalue"].values, before["pvalue"].values)
    np.testing.assert_array_equal(after["returns"].values, before["returns"].values)
    assert "time-aligned" in after.attrs["check_rerun"] and (tmp_path / "r" / "rerun_checks.json").exists()
    lines.clear()
    mod.rerun(path, echo=lines.append, root=root)  # resumes: nothing left to fit
    assert any("1 done" in line for line in lines) and len(lines) == 1
    (tmp_path / "r" / "rerun_checks.json").unlink()
    tampered = after.copy(deep=True)
    tampered["r2_z"][:] = 0.5
    from deconf.il.paper.storage import write_atomic

    write_atomic(tampered, path)
    with pytest.raises(RuntimeError, match="not the committed fit"):
        mod.rerun(path, echo=lines.append, root=root)
    np.testing.assert_array_equal(xr.open_dataset(path, engine="h5netcdf")["pvalue"].values, tampered["pvalue"].values)
