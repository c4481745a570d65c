"""PPCA: recovery from known parameters, scikit-learn cross-check, the exact posterior, EM, Pyro model."""

from __future__ import annotations

import numpy as np
import pyro
import pyro.poutine as poutine
import pytest
import torch
from scipy.linalg import subspace_angles
from scipy.stats import multivariate_normal

from deconf.models import PPCA, NotFittedError


def simulate(n: int, p: int, k: int, *, sigma2: float = 0.5, seed: int = 0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(p, k))
    mu = rng.normal(size=p)
    x = rng.normal(size=(n, k)) @ w.T + mu + np.sqrt(sigma2) * rng.normal(size=(n, p))
    return x, w, mu, sigma2


@pytest.mark.parametrize("n", [1_000, 10_000, 100_000])
@pytest.mark.parametrize("p,k", [(10, 3), (6, 1)])
def test_recovers_known_parameters(n, p, k):
    # Tolerances scale as 1/sqrt(n): ~2-3x the worst of 10 seeds seen when they were set.
    x, w, mu, sigma2 = simulate(n, p, k, seed=n + p)
    fit = PPCA(k).fit(x)
    assert np.max(subspace_angles(fit.components_.T, w)) < 5 / np.sqrt(n)
    assert abs(fit.noise_variance_ / sigma2 - 1) < 3 / np.sqrt(n)
    sd = np.sqrt(np.diag(w @ w.T + sigma2 * np.eye(p)) / n)  # standard error of each sample mean
    assert np.all(np.abs(fit.mean_ - mu) / sd < 4.5)


def test_subspace_error_shrinks_with_n():
    def mean_angle(n):
        return np.mean([np.max(subspace_angles(PPCA(3).fit(simulate(n, 10, 3, seed=s)[0]).components_.T,
                                               simulate(n, 10, 3, seed=s)[1])) for s in range(5)])

    a1, a2 = mean_angle(1_000), mean_angle(30_000)
    assert a2 < a1 / 3  # sqrt(30) ~ 5.5 expected


def test_matches_scikit_learn_pca():
    from sklearn.decomposition import PCA

    x, *_ = simulate(3_000, 11, 2, seed=1)
    ours = PPCA(2, ddof=1).fit(x)
    ref = PCA(n_components=2).fit(x)
    np.testing.assert_allclose(ours.noise_variance_, ref.noise_variance_, rtol=1e-6)
    np.testing.assert_allclose(ours.score_samples(x), ref.score_samples(x), rtol=1e-6)
    np.testing.assert_allclose(ours.get_covariance(), ref.get_covariance(), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ours.explained_variance_, ref.explained_variance_, rtol=1e-6)


def test_maximum_likelihood_beats_unbiased_convention_on_training_data():
    x, *_ = simulate(200, 8, 2, seed=2)
    assert PPCA(2, ddof=0).fit(x).score(x) > PPCA(2, ddof=1).fit(x).score(x)


def test_score_samples_is_exact_gaussian_logpdf():
    x, *_ = simulate(300, 7, 2, seed=3)
    fit = PPCA(2).fit(x)
    ref = multivariate_normal(fit.mean_, fit.get_covariance()).logpdf(x)
    np.testing.assert_allclose(fit.score_samples(x), ref, rtol=1e-10)


def test_exact_posterior_matches_gaussian_conditioning():
    x, *_ = simulate(400, 9, 3, seed=4)
    fit = PPCA(3).fit(x)
    w, mu, s2 = fit.components_.T, fit.mean_, fit.noise_variance_
    # Independent derivation: the joint of (z, x) is Gaussian with cov(z, x) = W^T, cov(x) = C.
    c = w @ w.T + s2 * np.eye(9)
    gain = np.linalg.solve(c, w).T  # W^T C^{-1}
    np.testing.assert_allclose(fit.posterior_mean(x), (x - mu) @ gain.T, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fit.posterior_cov(), np.eye(3) - gain @ w, rtol=1e-9, atol=1e-12)


def test_posterior_with_missing_entries_conditions_on_observed_subset():
    x, *_ = simulate(50, 8, 2, seed=5)
    fit = PPCA(2).fit(x)
    rng = np.random.default_rng(0)
    mask = rng.random(x.shape) > 0.4
    mask[:, 0] = True
    x_nan = np.where(mask, x, np.nan)
    mean, cov = fit.posterior_mean(x_nan, mask=mask), fit.posterior_cov(x_nan, mask=mask)
    ll = fit.score_samples(x_nan, mask=mask)
    w, mu, s2 = fit.components_.T, fit.mean_, fit.noise_variance_
    for i in range(len(x)):
        o = mask[i]
        c = w[o] @ w[o].T + s2 * np.eye(o.sum())
        gain = np.linalg.solve(c, w[o]).T
        np.testing.assert_allclose(mean[i], gain @ (x[i, o] - mu[o]), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cov[i], np.eye(2) - gain @ w[o], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ll[i], multivariate_normal(mu[o], c).logpdf(x[i, o]), rtol=1e-10)


def test_em_without_missing_entries_converges_to_closed_form():
    x, *_ = simulate(500, 6, 2, seed=6)
    closed = PPCA(2).fit(x)
    em = PPCA(2, solver="em", init="random", tol=1e-14, max_iter=5000).fit(x, seed=3)
    assert em.n_iter_ > 10  # it really iterated from a random start
    np.testing.assert_allclose(em.score(x), closed.score(x), rtol=1e-10)
    np.testing.assert_allclose(em.noise_variance_, closed.noise_variance_, rtol=1e-6)
    np.testing.assert_allclose(em.get_covariance(), closed.get_covariance(), atol=1e-4)
    np.testing.assert_allclose(em.mean_, closed.mean_, atol=1e-8)


def test_em_with_missing_entries_recovers_truth_and_beats_imputation():
    x, w, mu, s2 = simulate(4_000, 10, 2, seed=7)
    mask = np.random.default_rng(1).random(x.shape) > 0.25
    mask[np.arange(len(x)), np.arange(len(x)) % 10] = True
    em = PPCA(2).fit(np.where(mask, x, np.nan), mask=mask)
    assert em.n_iter_ >= 2
    assert np.max(subspace_angles(em.components_.T, w)) < 0.1
    assert abs(em.noise_variance_ / s2 - 1) < 0.1
    # the mean-imputed closed form (EM's starting point) has a lower observed-data likelihood
    imputed = PPCA(2).fit(np.where(mask, x, np.where(mask, x, 0).sum(0) / mask.sum(0)))
    assert em.score(np.where(mask, x, 0), mask=mask) > imputed.score(np.where(mask, x, 0), mask=mask) + 0.05


@pytest.mark.parametrize("masked", [False, True])
def test_pyro_model_with_exact_guide_gives_exact_log_likelihood(masked):
    # log p(x, z) - log q(z | x) equals log p(x) for every z when q is the exact posterior.
    x, *_ = simulate(40, 5, 2, seed=8)
    fit = PPCA(2).fit(x)
    obs = torch.as_tensor(x)
    mask = torch.as_tensor(np.random.default_rng(2).random(x.shape) > 0.3) if masked else None
    if masked:
        mask[:, 0] = True
    pyro.set_rng_seed(0)
    for _ in range(3):
        guide_tr = poutine.trace(fit.guide).get_trace(obs, mask=mask)
        model_tr = poutine.trace(poutine.replay(fit.model, trace=guide_tr)).get_trace(obs, mask=mask)
        elbo_sample = float(model_tr.log_prob_sum() - guide_tr.log_prob_sum())
        np.testing.assert_allclose(elbo_sample, fit.score_samples(x, mask=mask).sum(), rtol=1e-9)


def test_pyro_model_prior_predictive_matches_fitted_covariance():
    x, *_ = simulate(500, 4, 1, seed=9)
    fit = PPCA(1).fit(x)
    pyro.set_rng_seed(0)
    draws = pyro.infer.Predictive(fit.model, num_samples=1)(num_rows=50_000)["obs"][0].numpy()
    np.testing.assert_allclose(np.cov(draws.T), fit.get_covariance(), atol=0.05 * np.abs(fit.get_covariance()).max())


def test_posterior_predictive_and_latent_samples_are_seeded_and_consistent():
    x, *_ = simulate(300, 6, 2, seed=10)
    fit = PPCA(2).fit(x)
    a = fit.sample_posterior_predictive(5, seed=1)
    assert a.shape == (5, 300, 6)
    np.testing.assert_array_equal(a, fit.sample_posterior_predictive(5, seed=1))
    assert not np.array_equal(a, fit.sample_posterior_predictive(5, seed=2))
    z = fit.sample_latent(x, 4000, seed=0)
    np.testing.assert_allclose(z.mean(0), fit.posterior_mean(x), atol=0.1)
    np.testing.assert_allclose(np.cov(z[:, 0].T), fit.posterior_cov(), atol=0.01)


def test_bad_hyperparameters_and_unfitted_use():
    # scikit-learn's convention: the constructor stores its arguments, fit validates them
    x = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match="latent_dim"):
        PPCA(0).fit(x)
    with pytest.raises(TypeError, match="latent_dim"):
        PPCA(1.5).fit(x)
    with pytest.raises(ValueError, match="ddof"):
        PPCA(1, ddof=2).fit(x)
    with pytest.raises(NotFittedError, match="fit"):
        PPCA(1).posterior_mean(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="smaller than the number of features"):
        PPCA(3).fit(np.random.default_rng(0).normal(size=(10, 3)))


def test_cached_einsum_path_is_torch_einsum_bit_for_bit():
    """The masked EM's three-operand contractions reuse torch's own contraction path per shapes: the same numbers
    as :func:`torch.einsum` to the last bit, whichever path opt_einsum picks for the shapes."""
    import itertools

    from deconf.models.ppca import _einsum

    gen = torch.Generator().manual_seed(0)
    for n, p, k in itertools.product([3, 57, 300], [2, 11, 20], [1, 4, 7]):
        m = (torch.rand(n, p, generator=gen) > 0.3).double()
        w, th = torch.randn(p, k, generator=gen, dtype=torch.float64), torch.randn(p, k, generator=gen, dtype=torch.float64)
        a = torch.randn(p, k, k, generator=gen, dtype=torch.float64)
        assert torch.equal(_einsum("np,pk,pl->nkl", m, w, w), torch.einsum("np,pk,pl->nkl", m, w, w))
        assert torch.equal(_einsum("pa,pab,pb->", th, a, th), torch.einsum("pa,pab,pb->", th, a, th))
