"""The experiment sweep: table layout, statistics, a smoke sweep, resume after SIGKILL, Ray parity, report."""

from __future__ import annotations

import json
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
        table_cells("10")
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
@pytest.mark.parametrize(("key", "seed"), [("drop2-none-n5", 0), pytest.param("drop2-none", 0, marks=pytest.mark.long),
                                           pytest.param("drop1-none", 0, marks=pytest.mark.long),
                                           pytest.param("drop1-none", 19, marks=pytest.mark.long)])
def test_committed_v2_cells_reproduce_bit_for_bit(key, seed, tmp_path, request):
    """`deconf experiment --profile paper` reproduces the committed results: four of its cells (seed 0 of three
    rows, and the last seed of the power stage's plain-BC row with the 2nd dim dropped), rerun from this checkout,
    give the committed returns to the last bit, on a host like the one that wrote them (the cell's ``host``; for a
    cell from before the host was recorded, the expert fingerprint above). ``make test`` runs the Table 4 cell on 5
    demonstrations (the same BC recipe and evaluation on a fifth of the rows), ``make test-long`` the others."""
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
    cell = next(c for c in sweep_cells(["1", "2", "3", "4"], choices=CHOICES, profile=PROFILES["paper"])
                if c.key == key)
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
def test_table_9_the_action_input_lgssm_fits_with_the_actions_and_filters_them_online(tmp_path):
    """Table 9: Table 2's z and guarded-combination rows with LinearGaussianSSM(inputs="controls") at k = 16,
    fitted with the demonstrations' actions; a smoke sweep runs it and the fit it saved takes controls."""
    import deconf
    from deconf.il.paper.protocol import TABLES, tables_dims
    from deconf.il.paper.sweep import run_sweep

    assert [c.key for c in table_cells("9")] == ["drop1-lgssmctl16", "drop1-lgssmctl16-mask",
                                                 "drop1-lgssmctl16-maskexp"]
    assert tables_dims(["9"]) == [] and not TABLES["9"].default
    assert PROFILES["paper"].factor_model("lgssmctl") == ("lgssm", {"inputs": "controls"})
    out = tmp_path / "runs" / "controls"
    path = run_sweep(["9"], seeds=1, profile="smoke", out=out, workers=1, root=str(tmp_path / "datasets"),
                     progress=False, echo=lambda s: None)
    res = xr.open_dataset(path, engine="h5netcdf").load()
    assert list(res.config.values) == [c.key for c in table_cells("9")] and np.isfinite(res["returns"]).all()
    (fit,) = (out / "fits").glob("drop1-lgssmctl16__seed0.safetensors")
    sub = deconf.load(fit)
    assert sub.model.uses_controls and sub.controls.shape == (sub.obs.shape[0], 3)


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
