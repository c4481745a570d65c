"""The experiment sweep's processes and sharing: resume after SIGKILL, workers that end with the sweep, Ray
parity, the BC and evaluation memos and the BC store, and the check-column rerun."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from deconf.il.paper.protocol import PROFILES, CellConfig
from deconf.il.expert import EXPERT_PATH

needs_expert = pytest.mark.skipif(not EXPERT_PATH.exists(), reason="bundled expert weights missing")
SMOKE_ONLY = "drop2-none-mask"  # two configurations (mask learning by policy execution and by expert query)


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


def test_shared_bc_store_reloads_a_fit_bit_for_bit_in_another_process_and_refits_a_damaged_file(tmp_path, bc_fits):
    """With ``store``, a fit is saved once and a process with an empty memo loads it instead of training (the same
    predictions bit for bit); a damaged file is refitted and rewritten; other settings get their own file."""
    import torch

    from deconf.il import bc as bcmod
    from deconf.il.paper import cell as cellmod

    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(120, 4)), rng.normal(size=(120, 2))
    kw = {"epochs": 2, "seed": 0, "robust": True, "progress": False}
    first = cellmod.shared_bc(x, y, store=tmp_path, **kw)
    files = sorted(tmp_path.glob("*.safetensors"))
    assert len(files) == 1 and bc_fits == [1]
    cellmod._BC_MEMO.clear()  # as a new process would start
    torch.manual_seed(3)
    again = cellmod.shared_bc(x, y, store=tmp_path, **kw)
    after_load = torch.rand(1)
    torch.manual_seed(3)
    assert torch.equal(after_load, torch.rand(1))  # a store hit leaves the global RNG alone, as a fit does
    assert bc_fits == [1] and again is not first
    np.testing.assert_array_equal(again.predict(x), first.predict(x))
    cellmod._BC_MEMO.clear()
    files[0].write_bytes(files[0].read_bytes()[:200])  # cut short
    refit = cellmod.shared_bc(x, y, store=tmp_path, **kw)
    assert bc_fits == [1, 1]
    np.testing.assert_array_equal(refit.predict(x), first.predict(x))
    assert bcmod.load_policy(files[0]).predict(x).tolist() == first.predict(x).tolist()  # rewritten whole
    cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 1})
    assert len(list(tmp_path.glob("*.safetensors"))) == 2
    in_memory = cellmod.shared_bc(x, y, **{**kw, "seed": 2})  # trained without the store...
    cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 2})  # ...is written when a caller names it
    assert len(list(tmp_path.glob("*.safetensors"))) == 3 and len(bc_fits) == 4
    cellmod._BC_MEMO.clear()
    np.testing.assert_array_equal(cellmod.shared_bc(x, y, store=tmp_path, **{**kw, "seed": 2}).predict(x),
                                  in_memory.predict(x))
    assert len(bc_fits) == 4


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
def test_a_dagger_cell_takes_its_first_round_from_the_bc_store_and_changes_no_number(tmp_path, bc_fits):
    """A DAgger job in another process (memos empty) loads its first round, the plain BC of its inputs, from the
    store a BC cell wrote: one fit fewer, and the same returns and budgets as without the store."""
    from deconf.il.paper import cell as cellmod
    from deconf.il.paper.cell import run_cell
    from deconf.il.paper.sweep import _demos

    prof = PROFILES["smoke"]
    demos, expert = _demos(prof, str(tmp_path / "datasets"))
    store = tmp_path / "fits" / "bc"
    run_cell(CellConfig((2,), "none"), demos, prof, seed=2, expert=expert, bc_store=store)
    runs = []
    for where in (store, None):
        for memo in (cellmod._BC_MEMO, cellmod._EVAL_MEMO):
            memo.clear()
        bc_fits.clear()
        runs.append((run_cell(CellConfig((2,), "none", dagger=True), demos, prof, seed=2, expert=expert,
                              bc_store=where), len(bc_fits)))
    (stored, n_stored), (fresh, n_fresh) = runs
    rounds = prof.mask_settings("expert").iterations
    assert (n_stored, n_fresh) == (rounds, rounds + 1)
    np.testing.assert_array_equal(stored.returns, fresh.returns)
    assert (stored.expert_queries, stored.episodes_used) == (fresh.expert_queries, fresh.episodes_used)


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
