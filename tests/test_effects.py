"""deconf.estimate_effects: known effects recovered, collinear designs refused, single-cause confounding left biased,
bad input named, the record's outputs and the ``deconf effects`` command."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

import deconf
from deconf.cli import main
from deconf.effects import (
    CollinearDesignError,
    EffectEstimates,
    _logistic,
    _ols,
    simulate_effects,
    simulation_study,
)

# the tiny VAEs here give a Ẑ with R² about 0.995 on the causes: the warning is right, and tested on its own below
pytestmark = pytest.mark.filterwarnings("ignore::deconf.effects.NearCollinearWarning")

TINY_VAE = {"max_steps": 150, "progress": False}


@pytest.fixture(scope="module")
def small():
    """A small identified dataset (binomial causes) with a linear and a binary outcome, and one VAE fit of it."""
    lin = simulate_effects(400, 6, 1, seed=1)
    binary = simulate_effects(400, 6, 1, outcome="binary", seed=1)
    res = deconf.estimate_effects(lin.causes, lin.outcome, model="vae", latent_dim=1, model_kwargs=TINY_VAE, seed=0)
    return lin, binary, res


# ---------------------------------------------------------------------------------------------- truth
@pytest.fixture(scope="module")
def fast_study():
    """The benchmark's fast profile: 2 identified datasets of n = 1500, m = 20, k = 2."""
    return simulation_study(("identified",), n_datasets=2, n=1500, m=20, k=2, substitutes=("vae", "ppca"),
                            model_kwargs={"vae": {"max_steps": 800, "progress": False}}, n_checked=0, seed=0)


def test_identified_setting_deconfounded_beats_naive_and_oracle_is_best(fast_study):
    rmse = fast_study["rmse"].sel(setting="identified").mean("dataset")
    cover = fast_study["coverage"].sel(setting="identified").mean("dataset")
    r = rmse.sel(outcome="linear")
    naive, oracle, exact, vae = (float(r.sel(estimator=e)) for e in ("naive", "oracle", "exact", "vae"))
    assert oracle < exact < vae < 0.75 * naive, (naive, oracle, exact, vae)
    # the plug-in E[Z | A] beats Wang & Blei's average over posterior draws, which leans toward the naive fit
    assert vae < float(r.sel(estimator="vae draws"))
    for outcome in ("linear", "binary"):
        c = cover.sel(outcome=outcome)
        assert float(c.sel(estimator="vae")) >= 0.75 > float(c.sel(estimator="naive")) + 0.05, outcome
        assert float(c.sel(estimator="oracle")) >= 0.85, outcome
    # the binary outcome at this size: the logistic effects given Ẑ are noisy (the full study has n = 5000), so only
    # the oracle's advantage is asserted there, besides the intervals' coverage above
    b = rmse.sel(outcome="binary")
    assert float(b.sel(estimator="oracle")) < 0.75 * float(b.sel(estimator="naive"))
    # exact PPCA's E[Z | A] is affine in A: refused on every dataset and outcome
    assert (fast_study["refused"].sel(setting="identified", estimator="ppca") == 1).all()
    assert (fast_study["refused"].sel(setting="identified", estimator=["vae", "exact"]) == 0).all()


def test_single_cause_confounder_leaves_that_cause_biased():
    ds = simulation_study(("single_cause",), n_datasets=1, n=1500, m=20, k=2, substitutes=("vae",),
                          model_kwargs={"vae": {"max_steps": 800, "progress": False}}, n_checked=0, seed=0)
    c = ds.sel(setting="single_cause", outcome="linear", dataset=0)
    for est in ("vae", "oracle"):  # not even the true multi-cause confounder removes it
        assert abs(float(c["cause0_z"].sel(estimator=est))) > 3, est
        assert float(c["cause0_covered"].sel(estimator=est)) == 0, est
    # the other causes' effects are still less biased than the naive ones
    assert float(c["rmse_other"].sel(estimator="vae")) < float(c["rmse_other"].sel(estimator="naive"))


def test_linear_gaussian_counterexample_is_refused_naming_the_causes():
    sim = simulate_effects(800, 8, 2, causes="gaussian", seed=0)
    with pytest.raises(CollinearDesignError, match="collinear") as info:
        deconf.estimate_effects(sim.causes, sim.outcome, model="ppca", latent_dim=2)
    assert info.value.latents == (0, 1)
    assert info.value.causes == tuple(f"cause_{j}" for j in range(8))
    assert "'cause_0'" in str(info.value) and "8 of 8 causes" in str(info.value)
    with pytest.raises(CollinearDesignError):  # k chosen by compare's rule: refused all the same
        deconf.estimate_effects(sim.causes, sim.outcome, model="ppca")


def test_collinear_or_constant_causes_are_refused_before_any_fit():
    sim = simulate_effects(300, 5, 1, seed=0)
    dup = np.column_stack([sim.causes, sim.causes[:, 1] * 2 + 1])
    with pytest.raises(CollinearDesignError, match="the causes are collinear") as info:
        deconf.estimate_effects(dup, sim.outcome, model="vae", cause_names=list("abcdef"))
    assert info.value.causes == ("b", "f") and info.value.latents == ()
    const = sim.causes.copy()
    const[:, 3] = 1.0
    with pytest.raises(CollinearDesignError, match="'cause_3'.*constant"):
        deconf.estimate_effects(const, sim.outcome, model="vae")


# ---------------------------------------------------------------------------------------------- outcome models
def test_ols_and_logistic_match_scikit_learn():
    from sklearn.linear_model import LinearRegression, LogisticRegression

    rng = np.random.default_rng(0)
    x = rng.normal(size=(1000, 4)) * [1, 10, 0.1, 3]
    y = x @ [0.5, -0.02, 3.0, 0.1] + rng.normal(size=1000)
    np.testing.assert_allclose(_ols(x, y).coef, LinearRegression().fit(x, y).coef_, rtol=1e-9)
    yb = (rng.random(1000) < 1 / (1 + np.exp(-(x @ [0.5, -0.05, 2.0, 0.1])))).astype(float)
    ref = LogisticRegression(C=np.inf, tol=1e-12, max_iter=10_000).fit(x, yb).coef_.ravel()
    np.testing.assert_allclose(_logistic(x, yb).coef, ref, rtol=1e-4)


def test_sandwich_intervals_cover_under_heteroscedastic_noise():
    rng = np.random.default_rng(1)
    hits = []
    for _ in range(400):
        x = rng.normal(size=(150, 2))
        y = x @ [1.0, -1.0] + rng.normal(size=150) * (0.3 + np.abs(x[:, 0]))
        f = _ols(x, y)
        hits.append(np.abs(f.coef - [1.0, -1.0]) < 1.96 * np.sqrt(np.diag(f.cov)))
    assert 0.92 <= np.mean(hits) <= 0.975


def test_separated_binary_outcome_is_a_clear_error():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    with pytest.raises(ValueError, match="separated"):
        _logistic(x, (x[:, 0] > 0).astype(float))


def test_sklearn_estimators_as_outcome_models(small):
    from sklearn.linear_model import LinearRegression, LogisticRegression
    from sklearn.tree import DecisionTreeRegressor

    lin, binary, res = small
    sub = res.substitution
    ref = deconf.estimate_effects(lin.causes, lin.outcome, substitution=sub, n_draws=0)
    sk = deconf.estimate_effects(lin.causes, lin.outcome, substitution=sub, outcome_model=LinearRegression(),
                                 n_draws=0, n_bootstrap=100)
    np.testing.assert_allclose(sk.deconfounded, ref.deconfounded, rtol=1e-7, atol=1e-10)
    ratio = sk.outcome_se / ref.outcome_se  # bootstrap and sandwich agree roughly
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    lg = deconf.estimate_effects(lin.causes, binary.outcome, substitution=sub, outcome_model="logistic", n_draws=0)
    skl = deconf.estimate_effects(lin.causes, binary.outcome, substitution=sub, n_draws=0, n_bootstrap=20,
                                  outcome_model=LogisticRegression(C=np.inf, tol=1e-12, max_iter=10_000))
    np.testing.assert_allclose(skl.deconfounded, lg.deconfounded, rtol=1e-3, atol=1e-5)
    with pytest.raises(ValueError, match="no coef_"):
        deconf.estimate_effects(lin.causes, lin.outcome, substitution=sub, outcome_model=DecisionTreeRegressor())
    with pytest.raises(ValueError, match="binary outcome"):
        deconf.estimate_effects(lin.causes, lin.outcome, substitution=sub, outcome_model=LogisticRegression())


# ---------------------------------------------------------------------------------------------- the record
def test_same_seed_same_numbers_and_the_record(small, tmp_path):
    lin, _, res = small
    assert isinstance(res, EffectEstimates)
    again = deconf.estimate_effects(lin.causes, lin.outcome, model="vae", latent_dim=1, model_kwargs=TINY_VAE, seed=0)
    for name in ("naive", "deconfounded", "interval", "std_error", "latent_se", "draws_mean"):
        np.testing.assert_array_equal(getattr(again, name), getattr(res, name), err_msg=name)
    other = deconf.estimate_effects(lin.causes, lin.outcome, substitution=res.substitution, seed=1)
    np.testing.assert_array_equal(other.deconfounded, res.deconfounded)  # the draws' seed moves only the Z part
    assert not np.array_equal(other.latent_se, res.latent_se)
    m = lin.causes.shape[1]
    assert res.naive.shape == res.deconfounded.shape == (m,) and res.interval.shape == (m, 2)
    assert np.all(res.interval[:, 0] < res.deconfounded) and np.all(res.deconfounded < res.interval[:, 1])
    np.testing.assert_allclose(res.std_error**2, res.outcome_se**2 + res.latent_se**2)
    assert res.check is not None and isinstance(res.passed_check, bool) and res.latent_r2.shape == (1,)
    ds = res.to_dataset()
    path = tmp_path / "effects.nc"
    ds.to_netcdf(path)
    back = xr.load_dataset(path)
    np.testing.assert_array_equal(back["deconfounded"].values, res.deconfounded)
    np.testing.assert_array_equal(back["interval"].sel(bound="upper").values, res.interval[:, 1])
    assert list(back["cause"].values) == list(res.cause_names) and back.attrs["model"] == "vae"
    assert back.attrs["check_passed"] in (0, 1)
    assert list(res.to_frame().columns) == ["naive", "deconfounded", "lower", "upper", "std_error"]
    from matplotlib.figure import Figure

    ax = res.plot(Figure(), truth=lin.effects)
    assert [t.get_text() for t in ax.get_yticklabels()] == list(res.cause_names)


@pytest.mark.parametrize("model", ["pf", "def"])
def test_every_static_factor_model(model, small):
    lin, _, _ = small
    res = deconf.estimate_effects(lin.causes, lin.outcome, model=model, latent_dim=1, check=False, n_draws=5,
                                  model_kwargs={"max_steps": 100, "progress": False})
    assert np.isfinite(res.deconfounded).all() and res.substitution.model.kind == model


def test_latent_dim_none_uses_compares_choice(small):
    lin, _, _ = small
    res = deconf.estimate_effects(lin.causes, lin.outcome, model="vae", latent_dims=(1, 2), model_kwargs=TINY_VAE,
                                  check=False, n_draws=0)
    assert res.selection is not None and res.latent_dim == res.selection.attrs["chosen_latent_dim"]


@pytest.mark.parametrize(
    "change,exc,match",
    [
        ({"causes": np.full((50, 4), np.nan)}, ValueError, "causes contains NaN"),
        ({"causes": np.zeros(50)}, ValueError, "causes must be 2-D"),
        ({"causes": np.zeros((50, 1))}, ValueError, "multiple causes"),
        ({"causes": np.eye(6)[:, :5]}, ValueError, "at least 8 rows"),
        ({"outcome": np.zeros(49)}, ValueError, "outcome has 49 values but causes has 400"),
        ({"outcome": np.r_[np.nan, np.ones(399)]}, ValueError, "outcome has 1 NaN"),
        ({"outcome": np.ones(400)}, ValueError, "outcome is constant"),
        ({"outcome": np.ones((400, 2))}, ValueError, "outcome must be 1-D"),
        ({"outcome_model": "logistic"}, ValueError, "needs a binary outcome of 0/1"),
        ({"outcome_model": "probit"}, ValueError, "outcome_model must be one of"),
        ({"outcome_model": object()}, ValueError, "outcome_model must be one of"),
        ({"n_draws": 1}, ValueError, "n_draws"),
        ({"level": 1.0}, ValueError, "level"),
        ({"seed": -1}, ValueError, "seed"),
        ({"cause_names": ["a"]}, ValueError, "cause_names"),
        ({"latent_dim": 3}, ValueError, "conflicts with the substitution"),
    ],
)
def test_bad_input_is_a_clear_error(small, change, exc, match):
    lin, _, res = small
    kw = {"causes": lin.causes, "outcome": lin.outcome, "substitution": res.substitution, **change}
    with pytest.raises(exc, match=match):
        deconf.estimate_effects(kw.pop("causes"), kw.pop("outcome"), **kw)


def test_simulation_is_seeded_and_outcomes_share_causes():
    a = simulate_effects(100, 5, 2, seed=3)
    b = simulate_effects(100, 5, 2, seed=3, outcome="binary")
    np.testing.assert_array_equal(a.causes, b.causes)
    np.testing.assert_array_equal(a.effects, b.effects)
    assert set(np.unique(b.outcome)) == {0.0, 1.0} and set(np.unique(a.causes)) <= {0.0, 1.0, 2.0}
    np.testing.assert_array_equal(simulate_effects(100, 5, 2, seed=3).outcome, a.outcome)
    with pytest.raises(ValueError, match="causes must be one of"):
        simulate_effects(100, 5, 2, causes="nope")


# ---------------------------------------------------------------------------------------------- command line
def test_cli_effects(small, tmp_path, capsys):
    sim = simulate_effects(300, 5, 1, causes="gaussian", seed=0)
    header = ",".join([f"a{j}" for j in range(5)] + ["y"])
    csv = tmp_path / "gauss.csv"
    np.savetxt(csv, np.column_stack([sim.causes, sim.outcome]), delimiter=",", header=header, comments="")
    assert main(["effects", str(csv), "--outcome", "y", "-k", "1", "-o", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err
    assert "collinear" in err and "'a0'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "refused").exists()
    assert main(["effects", str(csv), "--outcome", "z"]) == 2
    assert "its columns are a0, a1, a2, a3, a4, y" in capsys.readouterr().err

    lin, _, _ = small
    npy = tmp_path / "data.npy"
    np.save(npy, np.column_stack([lin.outcome, lin.causes]))
    out = tmp_path / "out"
    code = main(["effects", str(npy), "--outcome", "0", "-m", "vae", "-k", "1", "-a", "max_steps=150", "-a",
                 "progress=false", "--draws", "5", "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "deconfounded" in text and "column_1" in text and "calibration" in text
    ds = xr.load_dataset(out / "effects.nc")
    assert list(ds["cause"].values) == [f"column_{j}" for j in range(1, 7)]
    assert (out / "effects.png").stat().st_size > 0


def test_effects_help_lists_only_the_static_models(capsys):
    """``deconf effects --help`` used to list the sequence models, which the effects refuse."""
    from deconf.models import MODELS

    with pytest.raises(SystemExit):
        main(["effects", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    static = [n for n, c in MODELS.items() if not c.sequential]
    assert f"static factor model of the causes: {', '.join(static)}" in text
    assert "lgssm" not in text and "dmm" not in text


def test_separated_outcome_is_refused_before_the_factor_model_and_the_cli_offers_its_options(tmp_path, capsys,
                                                                                              monkeypatch):
    """The naive design's separation is known before any factor-model fit (more columns only separate more), and
    the command line's advice names what it takes (not a Python estimator)."""
    import deconf.effects as effects

    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 4))
    y = (a[:, 0] > 0).astype(float)

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted the factor model for a separated outcome")

    monkeypatch.setattr(effects, "_fit_substitution", no_fit)
    with pytest.raises(ValueError, match="separated.*LogisticRegression"):
        deconf.estimate_effects(a, y, model="vae", outcome_model="logistic")
    csv = tmp_path / "sep.csv"
    np.savetxt(csv, np.column_stack([a, y]), delimiter=",", header="a,b,c,d,y", comments="")
    assert main(["effects", str(csv), "--outcome", "y", "--outcome-model", "logistic", "-m", "vae", "-k", "1",
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "separated" in err and "--outcome-model linear" in err and "sklearn" not in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def _load_benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "effects_simulation.py"
    spec = importlib.util.spec_from_file_location("effects_simulation", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_merged_parts_keep_every_setting_name(tmp_path):
    """Parts read back from netCDF carry their string width; merging them must not cut the longer names
    (the committed results once read 'counterexa' and 'single_cau')."""
    paths = []
    for i, setting in enumerate(("identified", "counterexample", "single_cause")):
        ds = xr.Dataset({"rmse": (("setting", "dataset"), np.full((1, 2), float(i)))},
                        coords={"setting": [setting], "dataset": [0, 1]})
        paths.append(tmp_path / f"{i}.nc")
        ds.to_netcdf(paths[-1])
    merged = _load_benchmark().merge_parts([xr.load_dataset(p) for p in paths])
    merged.to_netcdf(tmp_path / "all.nc")
    back = xr.load_dataset(tmp_path / "all.nc")
    assert sorted(back["setting"].values) == ["counterexample", "identified", "single_cause"]
    np.testing.assert_array_equal(back["rmse"].sel(setting="single_cause").values, [2.0, 2.0])


def test_committed_study_reproduces_its_results_md():
    """results/effects/results.nc gives the committed RESULTS.md's table (every setting, every estimator)."""
    from pathlib import Path

    from deconf.effects import study_table

    root = Path(__file__).resolve().parents[1] / "results" / "effects"
    ds = xr.load_dataset(root / "results.nc")
    assert set(ds["setting"].values) == {"identified", "counterexample", "single_cause"}
    assert study_table(ds).strip() in (root / "RESULTS.md").read_text()


def test_cli_names_its_own_option_for_a_non_binary_outcome(tmp_path, capsys):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(100, 3))
    csv = tmp_path / "real.csv"
    np.savetxt(csv, np.column_stack([a, a[:, 0] + rng.normal(size=100)]), delimiter=",", header="a,b,c,y",
               comments="")
    assert main(["effects", str(csv), "--outcome", "y", "--outcome-model", "logistic", "-m", "vae", "-k", "1"]) == 2
    err = capsys.readouterr().err
    assert "Use --outcome-model linear" in err and "outcome_model=" not in err and len(err.strip().splitlines()) == 1


def test_a_nearly_linear_substitute_warns_and_a_clearly_nonlinear_one_does_not():
    """Ẑ with R² 0.999 on the causes (not collinear) draws a NearCollinearWarning; the effects are still returned."""
    import warnings
    from dataclasses import replace

    from deconf.effects import NearCollinearWarning

    sim = simulate_effects(600, 6, 1, causes="gaussian", seed=0)
    sub = deconf.substitute(sim.causes, "ppca", 1, check=False, seed=0)
    z = sub.z_values
    near = replace(sub, z_values=z + 0.02 * np.tanh(3 * z))
    with pytest.warns(NearCollinearWarning, match="almost a linear function"):
        res = deconf.estimate_effects(sim.causes, sim.outcome, substitution=near, n_draws=0)
    assert 0.99 < res.latent_r2.max() < 1 - 1e-6 and np.isfinite(res.deconfounded).all()
    far = replace(sub, z_values=np.tanh(3 * z) + 0.5 * z ** 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NearCollinearWarning)
        res = deconf.estimate_effects(sim.causes, sim.outcome, substitution=far, n_draws=0)
    assert res.latent_r2.max() < 0.99
