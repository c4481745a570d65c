"""Held-out predictive check: the mask, calibration under the true model, misspecification, InferenceData."""

from __future__ import annotations

import json
import warnings

import matplotlib
import numpy as np
import pytest
import torch

import deconf
from deconf.checks import CheckResult, heldout_mask, plot_heldout_ppc, plot_row_pvalues, predictive_check
from deconf.checks.heldout import import_arviz
from deconf.models import MODELS, PPCA
from deconf.testing import nonlinear_data, poisson_factor_data, ppca_data

matplotlib.use("Agg")
az = import_arviz()

# the setting (n=1500, p=15, true k=3): large enough that a misspecified model's KS distance is
# several times the true model's (it shrinks like 1/sqrt(n) only under the true model)
N, P, K = 1500, 15, 3
SEEDS = (0, 1, 2)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Two threads on two shared cores run these small tensor ops ~10x slower than one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------------------------------------- the mask
@pytest.mark.parametrize("shape,frac", [((50, 4), 0.2), ((7, 3), 0.5), ((100, 10), 0.9), ((33, 2), 0.5)])
def test_mask_fraction_rows_and_seed(shape, frac):
    m = heldout_mask(shape, frac, seed=3)
    assert m.shape == shape and m.dtype == bool
    assert m.sum() == round(frac * shape[0] * shape[1])
    assert (~m).any(1).all(), "a row lost all its observed entries"
    np.testing.assert_array_equal(m, heldout_mask(shape, frac, seed=3))
    assert not np.array_equal(heldout_mask((200, 10), 0.2, seed=0), heldout_mask((200, 10), 0.2, seed=1))


def test_mask_largest_fraction_keeps_one_entry_per_row():
    m = heldout_mask((40, 5), 0.8, seed=0)
    np.testing.assert_array_equal((~m).sum(1), 1)


@pytest.mark.parametrize("frac", [0.0, -0.1, 0.95, 1.0])
def test_mask_rejects_fractions_that_empty_rows(frac):
    with pytest.raises(ValueError, match="heldout_frac"):
        heldout_mask((10, 5), frac, seed=0)


def starts_of(lengths):
    starts = np.zeros(sum(lengths), dtype=bool)
    starts[np.cumsum([0, *lengths[:-1]])] = True
    return starts


@pytest.mark.parametrize("lengths,p,frac", [([50] * 4, 5, 0.2), ([30, 7, 45, 2, 45], 4, 0.25), ([9, 9, 9], 3, 0.5),
                                             ([40], 6, 0.3), ([20, 20], 2, 0.5)])  # fmt: skip
def test_aligned_mask_one_pattern_per_time_index(lengths, p, frac):
    starts = starts_of(lengths)
    n = len(starts)
    m = heldout_mask((n, p), frac, seed=3, episode_starts=starts)
    assert m.shape == (n, p) and m.dtype == bool
    assert (~m).any(1).all(), "a row lost all its observed entries"
    target = round(frac * n * p)
    assert target - len(lengths) < m.sum() <= target  # exact, or short by fewer entries than episodes
    if len(set(lengths)) == 1:  # equal lengths: the largest multiple of the episode count not above the target
        assert m.sum() == len(lengths) * (target // len(lengths))
    time = np.concatenate([np.arange(t) for t in lengths])
    for t in range(max(lengths)):  # every episode running at time t has the same pattern
        assert (m[time == t] == m[time == t][0]).all()
    np.testing.assert_array_equal(m, heldout_mask((n, p), frac, seed=3, episode_starts=starts))
    assert not np.array_equal(m, heldout_mask((n, p), frac, seed=4, episode_starts=starts))


def test_aligned_mask_is_exact_for_equal_episodes_when_their_count_divides_it():
    m = heldout_mask((25 * 1000, 10), 0.2, seed=0, episode_starts=starts_of([1000] * 25))
    assert m.sum() == 50_000
    per_time = m[:1000].sum(1)  # held-out entries per time index: spread over the episode, not bunched
    assert abs(per_time[:500].sum() - per_time[500:].sum()) < 200


def test_aligned_mask_rejects_bad_episode_starts():
    with pytest.raises(ValueError, match="episode_starts"):
        heldout_mask((10, 3), 0.2, seed=0, episode_starts=np.ones(9, bool))
    with pytest.raises(ValueError, match="length 1"):
        heldout_mask((10, 3), 0.2, seed=0, episode_starts=np.ones(10, bool))


def test_mask_design_defaults_and_validation():
    x = ppca_data(60, 5, 1, seed=0).x
    res = predictive_check(PPCA(1), x, num_samples=10, seed=0)
    assert res.mask_design == "iid" and res.summary().mask_design == "iid"  # static models: unchanged
    starts = starts_of([30, 30])
    aligned = predictive_check(PPCA(1), x, num_samples=10, seed=0, mask_design="aligned", episode_starts=starts)
    np.testing.assert_array_equal(aligned.mask, heldout_mask(x.shape, 0.2, seed=0, episode_starts=starts))
    assert aligned.summary().mask_design == "aligned"
    for bad in ("random", "ALIGNED", 1):
        with pytest.raises(ValueError, match="mask_design must be one of"):
            predictive_check(PPCA(1), x, num_samples=10, mask_design=bad)


def test_a_summary_saved_before_mask_design_reads_as_iid(small_check):
    from deconf.checks import CheckSummary

    d = small_check.summary().to_dict()
    d.pop("mask_design")
    assert CheckSummary.from_dict(d).mask_design == "iid"
    d.pop("seed")
    with pytest.raises(ValueError, match="seed"):
        CheckSummary.from_dict(d)


def test_check_uses_the_documented_mask():
    x = ppca_data(60, 5, 1, seed=0).x
    res = predictive_check(PPCA(1), x, heldout_frac=0.3, num_samples=20, seed=4)
    np.testing.assert_array_equal(res.mask, heldout_mask(x.shape, 0.3, seed=4))
    np.testing.assert_array_equal(res.rows, np.flatnonzero(res.mask.any(1)))


# ---------------------------------------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def true_model_checks():
    return [predictive_check(PPCA(K), ppca_data(N, P, K, seed=s).x, seed=s) for s in SEEDS]


def test_calibrated_under_the_true_model(true_model_checks):
    for res in true_model_checks:
        assert 0.4 < res.pvalue < 0.6, res
        assert res.calibration_pvalue > 0.05, res
        assert res.calibration < 0.04, res
        assert res.row_pvalues.shape == (res.rows.size,)
        assert ((res.row_pvalues >= 0) & (res.row_pvalues <= 1)).all()


@pytest.mark.parametrize(
    "case",
    ["latent_dim too small", "heteroscedastic noise", "nonlinear decoder"],
)
def test_misspecification_is_flagged(true_model_checks, case):
    if case == "latent_dim too small":
        res = predictive_check(PPCA(1), ppca_data(N, P, K, seed=0).x, seed=0)
    elif case == "heteroscedastic noise":
        res = predictive_check(PPCA(K), ppca_data(N, P, K, seed=0, heteroscedastic=True).x, seed=0)
    else:
        res = predictive_check(PPCA(1), nonlinear_data(N, P, 1, seed=0).x, seed=0)
    baseline = np.mean([r.calibration for r in true_model_checks])
    assert res.calibration > 3 * baseline, (case, res.calibration, baseline)
    assert res.calibration_pvalue < 1e-4, res


def test_count_data_with_ties_calibrated_for_an_exact_poisson_model():
    """Replicates equal to the observed statistic are broken at random, so discrete data stay uniform."""
    data = poisson_factor_data(800, 8, 2, seed=0)
    res = predictive_check(_PoissonOracle(data.params["rate"]), data.x, seed=0)
    assert res.calibration_pvalue > 0.05, res
    assert (res.replicated_stat == res.observed_stat).mean() > 0.05, "the test data should produce ties"


class _PoissonOracle(PPCA):
    """A 'model' that knows the true Poisson rates: its posterior is exact, so its p-values must be uniform."""

    kind = "poisson_oracle"

    def __init__(self, rate=None, latent_dim: int = 1) -> None:
        super().__init__(latent_dim)
        self.rate = rate  # get_params (scikit-learn's BaseEstimator) reads rate and latent_dim from the signature

    def _fit(self, x, mask, *, seed):
        self._rate = torch.as_tensor(self.rate, dtype=self.dtype)

    def _sample_latent(self, x, mask, s, gen):  # z_i = row index (the rates are the truth)
        return torch.arange(x.shape[0], dtype=self.dtype)[None, :, None].expand(s, -1, 1)

    def _log_prob_obs(self, x, z):
        return torch.distributions.Poisson(self._rate[z[..., 0].long()]).log_prob(x)

    def _sample_obs(self, z, gen):
        return torch.poisson(self._rate[z[..., 0].long()], generator=gen)


# ---------------------------------------------------------------------------------------------- the result
@pytest.fixture(scope="module")
def small_check():
    x = ppca_data(120, 6, 2, seed=0).x
    return predictive_check(PPCA(2), x, num_samples=40, seed=0)


def test_same_seed_same_result():
    x = ppca_data(80, 5, 2, seed=1).x
    a = predictive_check(PPCA(2), x, num_samples=30, seed=7)
    b = predictive_check(PPCA(2), x, num_samples=30, seed=7)
    np.testing.assert_array_equal(a.row_pvalues, b.row_pvalues)
    assert a.heldout_loglik == b.heldout_loglik
    c = predictive_check(PPCA(2), x, num_samples=30, seed=8)
    assert not np.array_equal(a.mask, c.mask)


def test_the_given_model_is_not_refitted():
    x = ppca_data(100, 6, 2, seed=0).x
    fm = PPCA(2).fit(x)
    w = fm.components_.copy()
    res = predictive_check(fm, x, num_samples=20, seed=0)
    np.testing.assert_array_equal(fm.components_, w)
    assert res.model is not fm and res.model.latent_dim == 2


def test_heldout_loglik_matches_exact_ppca_predictive_density():
    """For PPCA log p(x_H | x_O) = log p(x) - log p(x_O) exactly; the Monte Carlo estimate must agree."""
    x = ppca_data(300, 8, 2, seed=2).x
    res = predictive_check(PPCA(2), x, num_samples=400, seed=0)
    observed = ~res.mask
    exact = res.model.score_samples(x) - res.model.score_samples(x, mask=observed)
    per_entry = exact[res.rows].sum() / res.mask.sum()
    assert abs(res.heldout_loglik - per_entry) < 0.2 * res.heldout_loglik_se + 1e-3
    assert 0 < res.heldout_loglik_se < 0.2


def test_summary_is_json_and_repr_is_readable(small_check):
    s = small_check.summary()
    assert json.loads(json.dumps(s.to_dict())) == s.to_dict()
    assert type(s).from_dict(s.to_dict()) == s
    for key in ("pvalue", "calibration", "calibration_pvalue", "heldout_loglik", "heldout_loglik_se", "fit_seconds"):
        assert np.isfinite(s[key])
    assert s["model"] == "ppca" and s["latent_dim"] == 2 and s["num_samples"] == 40
    assert "pvalue=" in repr(small_check) and "calibration=" in repr(small_check)


@pytest.mark.parametrize("kwargs", [{"num_samples": 0}, {"num_eval": -1}, {"heldout_frac": 0.99}])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        predictive_check(PPCA(1), ppca_data(20, 4, 1, seed=0).x, **kwargs)


def test_bad_data_and_model():
    x = ppca_data(20, 4, 1, seed=0).x
    x[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        predictive_check(PPCA(1), x)
    with pytest.raises(ValueError, match="model must be"):
        predictive_check("nope", x)


def test_model_by_name():
    res = predictive_check("ppca", ppca_data(50, 4, 1, seed=0).x, latent_dim=2, num_samples=10)
    assert isinstance(res, CheckResult) and res.model.latent_dim == 2


# ---------------------------------------------------------------------------------------------- ArviZ
def test_inference_data_round_trips_and_arviz_runs(small_check, tmp_path):
    idata = small_check.to_inference_data()
    for group in ("posterior", "posterior_predictive", "observed_data", "log_likelihood"):
        assert group in idata.groups()
    h = int(small_check.mask.sum())
    assert idata.posterior["z"].shape == (1, 40, 120, 2)
    assert idata.posterior_predictive["x"].shape == (1, 40, h)
    assert idata.log_likelihood["x"].shape == (1, 40, h)
    assert idata.observed_data["T"].shape == (small_check.rows.size,)
    path = tmp_path / "check.nc"
    idata.to_netcdf(str(path))
    back = az.from_netcdf(str(path))
    for group in ("posterior", "posterior_predictive", "observed_data", "log_likelihood"):
        xr_a, xr_b = getattr(idata, group), getattr(back, group)
        for v in xr_a.data_vars:
            np.testing.assert_array_equal(xr_a[v].values, xr_b[v].values)
    np.testing.assert_array_equal(back.observed_data["heldout_row"].values, np.nonzero(small_check.mask)[0])
    assert back.observed_data.attrs["pvalue"] == pytest.approx(small_check.pvalue)

    # ArviZ's own tools work on it; arviz/matplotlib warnings are theirs (1 chain, deprecations, Pareto k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = az.summary(back, var_names=["z"], kind="stats")
        assert summary.shape[0] == 120 * 2
        loo = az.loo(back, pointwise=True)
        assert np.isfinite(loo["elpd_loo"])
        az.plot_ppc(back, var_names=["x"], num_pp_samples=10, random_seed=0)
        ax = az.plot_bpv(back, kind="u_value", var_names=["T"])
    # plot_bpv's u-values of T are the per-row p-values up to their randomization (one rank in R + 1)
    u = (back.posterior_predictive["T"].values[0] <= back.observed_data["T"].values).mean(0)
    assert np.abs(u - small_check.row_pvalues).max() <= 1.0 / 40 + 1e-12
    matplotlib.pyplot.close("all")
    assert ax is not None


def test_plots_save_png(small_check, tmp_path):
    ax = plot_row_pvalues(small_check)
    ax.figure.savefig(tmp_path / "p.png")
    axes = plot_heldout_ppc(small_check, features=[0, 1, 2], num_pp_samples=10)
    assert sum(a.get_visible() for a in axes.ravel()) == 3
    axes.ravel()[0].figure.savefig(tmp_path / "ppc.png")
    matplotlib.pyplot.close("all")
    assert (tmp_path / "p.png").stat().st_size > 1000 and (tmp_path / "ppc.png").stat().st_size > 1000


def test_plots_draw_into_given_axes_or_a_figure_and_leave_pyplot_alone(small_check, tmp_path):
    import inspect

    from matplotlib.figure import Figure

    from deconf.checks import plots

    backend, figures = matplotlib.get_backend(), matplotlib.pyplot.get_fignums()
    fig = Figure()
    ax = plot_row_pvalues(small_check, ax=fig)
    assert ax.figure is fig and tuple(fig.get_size_inches()) == (6.4, 4.8)
    fig = Figure()
    axes = plot_heldout_ppc(small_check, features=[0, 1, 2], num_pp_samples=10, axes=fig)
    assert all(a.figure is fig for a in axes.ravel()) and tuple(fig.get_size_inches()) == (9, 2.4)
    own = Figure().subplots(1, 4)
    assert np.array_equal(plot_heldout_ppc(small_check, features=[0, 1], num_pp_samples=5, axes=own), own)
    assert not own[2].get_visible()
    fig.savefig(tmp_path / "ppc.png")  # a figure outside pyplot saves without a backend
    assert (tmp_path / "ppc.png").stat().st_size > 1000
    assert matplotlib.get_backend() == backend and matplotlib.pyplot.get_fignums() == figures
    source = inspect.getsource(plots)
    for call in ("savefig(", "matplotlib.use(", "switch_backend(", "plt.show("):
        assert call not in source.replace("ax.figure.savefig(path)", ""), call
    for name in plots.__all__:
        params = inspect.signature(getattr(plots, name)).parameters
        assert "ax" in params or "axes" in params, name


def test_the_statistic_and_the_heldout_likelihood_reproduce_the_check(small_check):
    from deconf.checks.heldout import discrepancy, heldout_log_predictive

    res, x = small_check, ppca_data(120, 6, 2, seed=0).x
    s_eval = int(np.random.SeedSequence(0).generate_state(6)[2])
    z_eval = res.model.sample_latent(torch.as_tensor(x), 20, mask=~res.mask, seed=s_eval)
    np.testing.assert_array_equal(discrepancy(res.model, x, z_eval, res.mask), res.observed_stat)
    lp = np.concatenate([res.model.log_prob_obs(x, z_eval), res.model.log_prob_obs(x, res.z)])
    ll = heldout_log_predictive(lp, res.mask)
    np.testing.assert_array_equal(ll.row_loglik, res.row_loglik)
    assert (ll.per_entry, ll.se) == (res.heldout_loglik, res.heldout_loglik_se)
    # by hand: a constant log-density c per entry gives c per entry exactly, with no spread over rows
    held = heldout_mask((30, 4), 0.25, seed=1)
    flat = heldout_log_predictive(np.full((5, 30, 4), -1.5), held)
    assert flat.per_entry == -1.5 and flat.se == 0.0 and np.allclose(flat.row_loglik, -1.5 * held[held.any(1)].sum(1))


# ---------------------------------------------------------------------------------------------- integration
def test_substitute_attaches_and_saves_the_check(tmp_path):
    x = ppca_data(100, 6, 2, seed=0).x
    sub = deconf.substitute(x, model="ppca", latent_dim=2, seed=0, check_kwargs={"num_samples": 20})
    assert isinstance(sub.check_result, CheckResult) and sub.check == sub.check_result.summary()
    path = sub.save(tmp_path / "sub.safetensors")
    back = deconf.load(path)
    assert back.check == sub.check and back.check.pvalue == sub.check.pvalue  # one summary type, before and after
    assert back.check_result is None


@pytest.mark.skipif("vae" not in MODELS, reason="the VAE is not registered yet")
def test_check_runs_for_the_vae():
    x = nonlinear_data(200, 6, 1, seed=0).x
    model = MODELS["vae"](1, max_steps=300, progress=False)
    res = predictive_check(model, x, num_samples=30, seed=0)
    assert res.model.kind == "vae" and np.isfinite(res.heldout_loglik) and 0 <= res.pvalue <= 1


def test_entry_log_prob_gathers_the_emission_and_rejects_bad_indices():
    """entry_log_prob(z, rows, cols)(x) is log_prob_obs(x, z)[:, rows, cols] (the check's statistic uses it for
    every replicate); for a model that overrides _log_prob_obs it evaluates that instead of the _obs_dist hook."""
    data = ppca_data(200, 5, 2, seed=0)
    m = PPCA(2).fit(data.x)
    z = m.sample_latent(data.x, 3, seed=1)
    rows, cols = np.array([0, 5, 5, 199]), np.array([4, 0, 3, 2])
    np.testing.assert_allclose(m.entry_log_prob(z, rows, cols)(data.x), m.log_prob_obs(data.x, z)[:, rows, cols],
                               rtol=1e-12)
    counts = np.arange(1000).reshape(200, 5) % 4
    oracle = _PoissonOracle(np.full((200, 5), 2.0)).fit(counts)
    np.testing.assert_array_equal(oracle.entry_log_prob(np.zeros((200, 1)), rows, cols)(counts),
                                  oracle.log_prob_obs(counts, np.zeros((200, 1)))[:, rows, cols])
    with pytest.raises(ValueError, match="rows and cols must be 1-D of one length"):
        m.entry_log_prob(z, [0, 1], [0])
    with pytest.raises(ValueError, match=r"rows must lie in \[0, 200\).*cols in \[0, 5\)"):
        m.entry_log_prob(z, [0, 200], [0, 1])
    with pytest.raises(ValueError, match="x has 10 rows but z has 200"):
        m.entry_log_prob(z, rows, cols)(data.x[:10])
