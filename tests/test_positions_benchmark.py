"""The positions-only copycat benchmark's runner (``deconf experiment --benchmark positions-only``), smoke profile."""

from __future__ import annotations

import json
import numpy as np
import pytest
import xarray as xr

from deconf.il.paper.positions import (
    BENCHMARK_PROFILES,
    Row,
    _demos,
    assemble_only,
    benchmark_rows,
    markdown,
    paired,
    run_benchmark,
    select_rows,
    substitute_inputs,
    summarize,
)
from deconf.il.tasks import get_task

SMOKE = BENCHMARK_PROFILES["smoke"]


def test_rows_keys_and_selection():
    rows = benchmark_rows((2, 4))
    keys = [r.key for r in rows]
    assert len(keys) == len(set(keys))
    assert {"expert", "oracle", "bc-W1", "bc-W2", "bc-W4", "fca-W4", "palr-W2", "lgssm", "dmm", "lgssmc", "mask-W4",
            "dagger-W2"} <= set(keys)
    assert all(Row.from_key(r.key) == r for r in rows)
    assert Row("bc", 1).label == "BC-SO" and Row("mask", 2).fit == "best" and Row("dmm").fit == "dmm"
    assert [r.key for r in select_rows(rows, "palr")] == ["palr-W2", "palr-W4"]
    with pytest.raises(ValueError, match="matches no row"):
        select_rows(rows, "nope")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return _demos(get_task("hopper"), SMOKE, str(tmp_path_factory.mktemp("data")))


def _assert_replay_gives_the_inputs(d, inputs, env_fn, wrap):
    """Replaying the first episode's actions in the wrapped env gives its training rows, step by step."""
    from deconf.il.vector_env import LeanVectorEnv

    venv = wrap(LeanVectorEnv([env_fn]))
    obs, _ = venv.reset(seed=[int(d.episode_seeds[0])])
    rows = np.flatnonzero(d.episode_ids == 0)
    got = [obs[0]]
    for t in rows[:-1]:
        obs, *_ = venv.step(d.actions[t][None])
        got.append(obs[0])
    np.testing.assert_allclose(np.array(got), inputs[rows], rtol=1e-5, atol=1e-5)


def test_online_inputs_are_the_training_inputs(demos):
    """Replaying the first episode's actions in the wrapped positions-only env gives, step by step, the rows the
    policy was trained on: [o_t, z_t filtered online, o_{t-1}] (a wrong column order or a filter that sees the
    wrong columns fails here)."""
    import deconf

    d, _ = demos
    assert len(d) == SMOKE.transitions
    task = get_task("hopper")
    x = d.states(tuple(range(5, d.observations.shape[1])))
    sub = deconf.substitute(x, "lgssm", 2, episode_starts=d.episode_starts, check=False, seed=0, max_iter=5)
    inputs, env_fn, wrap = substitute_inputs(Row("mask", 2), d, task, sub, max_episode_steps=SMOKE.max_episode_steps)
    assert inputs.shape == (len(d), 5 + 2 + 5)
    _assert_replay_gives_the_inputs(d, inputs, env_fn, wrap)


@pytest.mark.parametrize("row, kind", [("lgssmc", "lgssm"), ("dmmc", "dmm")])
def test_the_controls_rows_online_inputs_are_its_training_inputs(demos, tmp_path, row, kind):
    """The ``lgssmc`` and ``dmmc`` rows (the LGSSM and the DMM with the action as control input): replaying the
    first episode's actions, the vector wrapper hands the filter each action taken and gives the training rows
    [o_t, z_t] step by step; the fit is saved with the row's k."""
    from deconf.il.paper.positions import VARIANTS, _substitute

    assert VARIANTS[row] == (kind, "controls")
    d, _ = demos
    task = get_task("hopper")
    x = d.states(tuple(range(5, d.observations.shape[1])))
    study = SMOKE.study_profile(task)
    sub, seconds = _substitute(row, 2, x, d, study, 0, tmp_path)
    assert sub.model.kind == kind and sub.model.uses_controls and sub.model.n_controls_ == d.actions.shape[1]
    assert seconds > 0 and (tmp_path / "fits" / f"{row}-k2__seed0.safetensors").exists()
    inputs, env_fn, wrap = substitute_inputs(Row(row), d, task, sub, max_episode_steps=SMOKE.max_episode_steps)
    _assert_replay_gives_the_inputs(d, inputs, env_fn, wrap)


def test_learner_rollouts_are_recorded_per_episode_and_the_rollouts_row_refits_on_them(demos, tmp_path):
    """The recorder keeps, per episode, the positions the policy acted on (the same as replaying its actions in a
    fresh env from the same reset seed), and the rollouts row's substitute is a new fit on demonstrations + rollouts,
    saved and loaded again rather than refitted."""
    import deconf
    from deconf.il.envs import make_env
    from deconf.il.paper.positions import learner_positions, rollout_substitute

    d, _ = demos
    task = get_task("hopper")
    drop = tuple(range(5, d.observations.shape[1]))
    steps = {"max_episode_steps": SMOKE.max_episode_steps}
    sub = deconf.substitute(d.states(drop), "lgssm", 2, episode_starts=d.episode_starts, check=False, seed=0,
                            max_iter=5)
    x, env_fn, wrap = substitute_inputs(Row("lgssm"), d, task, sub, **steps)
    rng = np.random.default_rng(0)
    w = rng.normal(size=(x.shape[1], 3)) * 0.3

    def policy(obs):
        return np.tanh(obs @ w)

    got = learner_positions(policy, env_fn, wrap, 3, seed=77)
    assert len(got) == 3 and all(g.shape[1] == 5 for g in got)
    # replay episode 1 by hand: the same positions, and the policy's inputs are the positions plus z online
    from deconf.il.vector_env import LeanVectorEnv

    venv = wrap(LeanVectorEnv([env_fn]))
    obs, _ = venv.reset(seed=[78])
    rows = [obs[0, :5]]
    for _ in range(len(got[1]) - 1):
        obs, _, term, trunc, _ = venv.step(policy(obs))
        rows.append(obs[0, :5])
    np.testing.assert_allclose(np.array(rows), got[1], rtol=1e-6, atol=1e-9)
    obs, _, term, trunc, _ = venv.step(policy(obs))
    assert term[0] or trunc[0]  # the recorded episode ended where the replay does
    env = make_env(task.env_id, drop_dims=drop, **steps)
    first, _ = env.reset(seed=78)
    np.testing.assert_allclose(first, got[1][0])

    refit, seconds = rollout_substitute("lgssm", 2, d, task, SMOKE, sub, seed=0, out=tmp_path)
    assert seconds > 0 and refit.latent_dim == 2 and (tmp_path / "fits" / "lgssm-k2-rollouts__seed0.safetensors").exists()
    assert not np.allclose(refit.transform(d.states(drop)[:50]), sub.transform(d.states(drop)[:50]))
    again, zero = rollout_substitute("lgssm", 2, d, task, SMOKE, sub, seed=0, out=tmp_path)
    assert zero == 0.0
    np.testing.assert_array_equal(again.transform(d.states(drop)[:50]), refit.transform(d.states(drop)[:50]))


def test_smoke_run_of_the_rollouts_row_saves_both_fits_and_counts_their_cost(tmp_path):
    out = tmp_path / "a"
    path = run_benchmark("hopper", seeds=1, out=out, profile="smoke", only="rollouts", root=str(tmp_path / "data"),
                         progress=False, echo=lambda s: None)
    res = xr.open_dataset(path, engine="h5netcdf").load()
    best = json.loads(res.attrs["choices"])["best_sequence"]
    assert np.isfinite(res["returns"].sel(row="rollouts")).all()
    assert float(res["fit_seconds"].sel(row="rollouts", seed=0)) > 0
    k = json.loads(res.attrs["choices"])["latent_dim"][best]
    assert {f.name for f in (out / "fits").iterdir()} == {f"{best}-k{k}__seed0.safetensors",
                                                          f"{best}-k{k}-rollouts__seed0.safetensors"}
    assert Row("rollouts").fit == "best" and "refitted on learner rollouts" in Row("rollouts").label


def test_dagger_row_takes_its_first_round_from_bc_oh_in_the_store_and_changes_no_number(demos, tmp_path, bc_fits):
    from deconf.il.paper import cell as cellmod
    from deconf.il.paper.positions import run_row

    d, expert = demos
    task = get_task("hopper")
    store = tmp_path / "bc"
    run_row(Row("bc", 2), d, expert, task, SMOKE, seed=0, bc_store=store)
    runs = []
    for where in (store, None):
        cellmod._BC_MEMO.clear()  # as DAgger's own job would start
        bc_fits.clear()
        runs.append((run_row(Row("dagger", 2), d, expert, task, SMOKE, seed=0, bc_store=where), len(bc_fits)))
    (stored, n_stored), (fresh, n_fresh) = runs
    rounds = SMOKE.study_profile(task).mask_settings("expert").iterations
    assert (n_stored, n_fresh) == (rounds, rounds + 1)
    np.testing.assert_array_equal(stored["returns"], fresh["returns"])
    assert stored["expert_queries"] == fresh["expert_queries"]


def test_smoke_run_resumes_reproduces_and_reports(tmp_path, capsys):
    kw = dict(profile="smoke", only="bc-W1,bc-W2,palr", root=str(tmp_path / "data"), progress=False)
    lines: list[str] = []
    first = run_benchmark("hopper", seeds=1, out=tmp_path / "a", echo=lines.append, **kw)
    res = xr.open_dataset(first, engine="h5netcdf").load()
    assert res["returns"].sizes == {"row": len(benchmark_rows(SMOKE.windows)), "seed": 1, "episode": 2}
    ran = res["returns"].sel(row=["bc-W1", "bc-W2", "palr-W2"]).values
    assert np.isfinite(ran).all() and np.isnan(res["returns"].sel(row="oracle").values).all()
    settings = json.loads(res.attrs["settings"])
    assert settings["palr"]["penalty_weight"] == 10.0 and settings["fca"]["epochs"] == 2
    # every row is evaluated on the same reset seeds, so differences pair by episode
    seeds = res["episode_seed"].sel(row=["bc-W1", "palr-W2"], seed=0).values
    np.testing.assert_array_equal(seeds[0], seeds[1])

    lines.clear()
    second = run_benchmark("hopper", seeds=2, out=tmp_path / "a", echo=lines.append, **kw)
    assert any("3 done, 3 to run" in line for line in lines), lines
    again = xr.open_dataset(second, engine="h5netcdf").load()
    xr.testing.assert_identical(again["returns"].sel(seed=[0]), res["returns"])

    fresh = run_benchmark("hopper", seeds=1, out=tmp_path / "b", echo=lambda s: None, **kw)
    np.testing.assert_array_equal(xr.open_dataset(fresh, engine="h5netcdf")["returns"].values, res["returns"].values)
    np.testing.assert_array_equal(xr.open_dataset(assemble_only(tmp_path / "a"), engine="h5netcdf")["returns"].values,
                                  again["returns"].values)

    text = markdown(again)
    assert "| BC-SO |" in text and "PALR, W=2" in text and "Paired differences" not in text  # no deconf row ran
    with pytest.raises(ValueError, match="profile 'smoke'"):
        run_benchmark("hopper", seeds=1, out=tmp_path / "a", profile=BENCHMARK_PROFILES["paper"], only="bc-W1",
                      progress=False, echo=lambda s: None)


def _fake(returns: np.ndarray, rows: list[str]) -> xr.Dataset:
    r, s, e = returns.shape
    z = np.zeros((r, s))
    return xr.Dataset({"returns": (("row", "seed", "episode"), returns),
                       "seconds": (("row", "seed"), z), "fit_seconds": (("row", "seed"), z)},
                      coords={"row": rows, "label": ("row", rows)},
                      attrs={"task": "hopper", "env_id": "Hopper-v5", "columns": "[0, 1, 2, 3, 4]",
                             "settings": json.dumps({"profile": {"transitions": 30, "eval_episodes": e}}),
                             "choices": "{}", "hosts": "[]"})


def test_summary_and_paired_differences_by_hand():
    rng = np.random.default_rng(0)
    ret = rng.normal(1000, 100, size=(3, 5, 4))
    ret[0] += 2000  # the expert row
    res = _fake(ret, ["expert", "palr-W2", "lgssm"])
    rows = {r["row"]: r for r in summarize(res)}
    means = ret.mean(2)
    assert rows["lgssm"]["return"] == pytest.approx(means[2].mean())
    assert rows["lgssm"]["percent"] == pytest.approx(100 * means[2].mean() / means[0].mean())
    lo, hi = get_task("hopper").reference_returns
    assert rows["palr-W2"]["d4rl"] == pytest.approx(100 * (means[1].mean() - lo) / (hi - lo))
    d = paired(res, "lgssm", "palr-W2")
    assert d["n"] == 5 and d["diff"] == pytest.approx((means[2] - means[1]).mean())
    assert d["lo"] <= d["diff"] <= d["hi"]
    assert d["d4rl_diff"] == pytest.approx(100 * d["diff"] / (hi - lo))
    assert "lgssm (deconf's best row) minus each baseline" in markdown(res)


def test_best_deconf_row_is_chosen_on_half_the_seeds_and_compared_on_the_other_half():
    """A row that is best on the choosing seeds is the one compared, on the held-out seeds only; with too few seeds
    the report says the comparison favours deconf."""
    from deconf.il.paper.positions import MIN_SPLIT_SEEDS, best_deconf_row, selection_split

    ret = np.full((4, 6, 2), 1000.0)
    ret[0] += 2000  # expert
    ret[2, :3] += 500  # lgssm: best on seeds 0-2 only
    ret[3, 3:] += 900  # dmm: best on seeds 3-5 (and over all seeds)
    res = _fake(ret, ["expert", "palr-W2", "lgssm", "dmm"])
    choose_on, test_on = selection_split(res)
    assert (choose_on, test_on) == ([0, 1, 2], [3, 4, 5])
    assert best_deconf_row(res) == "dmm" and best_deconf_row(res, choose_on) == "lgssm"
    d = paired(res, "lgssm", "palr-W2", test_on)
    assert d["n"] == 3 and d["diff"] == pytest.approx(0.0)
    text = markdown(res)
    assert "lgssm (deconf's best row) minus each baseline" in text and "measured on the other seeds (3, 4, 5)" in text
    few = _fake(ret[:, : MIN_SPLIT_SEEDS - 1], ["expert", "palr-W2", "lgssm", "dmm"])
    assert selection_split(few) == ([0, 1, 2], [0, 1, 2]) and "favour deconf" in markdown(few)
    ret[:, 4:] = np.nan  # seeds that have not run are neither chosen on nor tested on
    assert selection_split(_fake(ret, ["expert", "palr-W2", "lgssm", "dmm"])) == ([0, 1], [2, 3])


def test_summary_table_has_a_column_per_robot_and_window_and_the_d4rl_scores():
    from deconf.il.paper.positions import summary_table

    rows = ["expert", "bc-W1", "bc-W2", "bc-W4", "palr-W2", "palr-W4", "lgssm"]
    ret = np.full((len(rows), 3, 2), 1000.0)
    ret[rows.index("palr-W4")] = 2000.0
    ret[rows.index("lgssm"), 2] = np.nan  # one seed missing
    res = _fake(ret, rows).assign_coords(method=("row", [r.split("-W")[0] for r in rows]),
                                         window=("row", [int(r.split("-W")[1]) if "-W" in r else 1 for r in rows]))
    text = summary_table([res])
    lines = text.splitlines()
    assert lines[0] == "| method | Hopper-v5, W=2 | Hopper-v5, W=4 |"
    d = get_task("hopper").normalized_score
    palr = next(line for line in lines if line.startswith("| PALR |"))
    assert f"{d(1000.0):.1f} [" in palr.split("|")[2] and f"{d(2000.0):.1f} [" in palr.split("|")[3]
    so = next(line for line in lines if line.startswith("| BC-SO |"))
    assert so.split("|")[2] == so.split("|")[3]  # the single observation: the same under every W
    assert "(2) |" in next(line for line in lines if line.startswith("| BC + LGSSM z |"))
    with pytest.raises(ValueError, match="at least one"):
        summary_table([])


def test_cli_refuses_table_flags_and_foreign_profiles(tmp_path, capsys):
    from deconf.cli import main

    def run(*a: str) -> tuple[int, str]:
        try:
            rc = main(["experiment", "--benchmark", "positions-only", "--out", str(tmp_path / "o"), *a])
        except SystemExit as e:
            rc = e.code
        return rc, capsys.readouterr().err

    rc, err = run("--tables", "1")
    assert rc == 2 and "--tables apply to the tables" in err
    rc, err = run("--profile", "demo")
    assert rc == 2 and "--profile paper or smoke" in err
    rc, err = run("--profile", "smoke", "--assemble-only")
    assert rc == 2 and "no positions-only benchmark run" in err


def test_halfcheetah_runs_on_palrs_columns_or_its_clean_positions(tmp_path, capsys):
    """PALR's HalfCheetah selection keeps obs[0:4] and obs[8:13] (some velocities); ``columns="positions"`` keeps
    the clean obs[0:8] in a folder of its own; the two runs cannot share a folder, and the summary table tells them
    apart. A hopper folder stamped before the setting existed still resumes."""
    from dataclasses import replace

    from deconf.cli import main
    from deconf.il.paper.positions import default_folder, summary_table

    cheetah = get_task("halfcheetah")
    clean = replace(SMOKE, columns="positions")
    assert default_folder(cheetah, SMOKE) == "halfcheetah" and default_folder(cheetah, clean) == "halfcheetah-positions"
    assert default_folder(get_task("hopper"), clean) == "hopper"  # the same columns: one folder
    kw = dict(seeds=1, only="bc-W1", root=str(tmp_path / "data"), progress=False, echo=lambda s: None)
    palr = xr.open_dataset(run_benchmark("halfcheetah", out=tmp_path / "p", profile=SMOKE, **kw), engine="h5netcdf")
    pos = xr.open_dataset(run_benchmark("halfcheetah", out=tmp_path / "c", profile=clean, **kw), engine="h5netcdf")
    assert json.loads(palr.attrs["columns"]) == [0, 1, 2, 3, 8, 9, 10, 11, 12]
    assert json.loads(pos.attrs["columns"]) == list(range(8))
    assert json.loads(pos.attrs["settings"])["profile"]["columns"] == "positions"
    assert np.isfinite(pos["returns"].sel(row="bc-W1").values).all()
    head = summary_table([palr, pos]).splitlines()[0]
    assert "HalfCheetah-v5, W=2" in head and "HalfCheetah-v5 obs[0:8], W=2" in head
    with pytest.raises(ValueError, match="holds a benchmark run"):
        run_benchmark("halfcheetah", out=tmp_path / "p", profile=clean, **kw)
    with pytest.raises(ValueError, match="columns must be one of"):
        replace(SMOKE, columns="velocities")
    stamp = tmp_path / "p" / "benchmark.json"
    old = json.loads(stamp.read_text())
    del old["profile"]["columns"]
    stamp.write_text(json.dumps(old))
    run_benchmark("halfcheetah", out=tmp_path / "p", profile=SMOKE, **kw)  # resumes: nothing to run
    assert main(["experiment", "--tables", "1", "--columns", "positions"]) == 2
    assert "--columns applies to --benchmark" in capsys.readouterr().err
