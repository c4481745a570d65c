"""Recovery of the SVI factor models on data simulated from them with known parameters (each well under 30 s CPU).

Observed when written (seed 0, one thread): VAE on a nonlinear decoder, held-out log-lik 4.42 vs the true
model's 4.50 nats/row (PPCA: -1.03), |Spearman(z, z_true)| = 0.997; linear VAE on PPCA data within 0.02
nats/row of exact PPCA; PF matched factor correlations 0.86-0.93, held-out Poisson log-lik -1.86 vs the truth's
-1.75 nats/entry; DEF matched correlations 0.86-0.94, held-out -1.86.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.special import logsumexp
from scipy.stats import poisson, spearmanr

from deconf.models import PPCA, VAE, DeepExponentialFamily, PoissonFactorization, quantile_counts
from deconf.testing import nonlinear_data, poisson_factor_data, ppca_data


def matched_corr(z_hat: np.ndarray, z_true: np.ndarray) -> np.ndarray:
    """Column correlations after the best matching of columns (factors are identified up to permutation/scale)."""
    k = z_true.shape[1]
    c = np.corrcoef(z_hat.T, z_true.T)[:k, k:]
    rows, cols = linear_sum_assignment(-c)
    return c[rows, cols]


def true_nonlinear_loglik(x: np.ndarray, params: dict) -> np.ndarray:
    """log p(x_i) of ``nonlinear_data`` with k = 1, by quadrature over z on a fine grid."""
    g = np.linspace(-6, 6, 2001)
    f = np.tanh(g[:, None] @ params["A"].T + params["a"]) @ params["B"].T + params["b"]
    s = params["noise_std"]
    lp = -0.5 * (((x[:, None, :] - f[None]) / s) ** 2).sum(-1) - np.log(s).sum() - 0.5 * x.shape[1] * np.log(2 * np.pi)
    lp = lp - 0.5 * g**2 - 0.5 * np.log(2 * np.pi)
    return logsumexp(lp, 1) + np.log(g[1] - g[0])


def test_vae_recovers_nonlinear_decoder():
    d = nonlinear_data(1500, 8, 1, seed=0, noise=0.1)
    train, test = slice(0, 1200), slice(1200, None)
    m = VAE(1, hidden=(64,), progress=False).fit(d.x[train], seed=0)
    truth = true_nonlinear_loglik(d.x[test], d.params).mean()
    ours = m.score(d.x[test])
    assert ours > truth - 0.3, (ours, truth)  # within 0.3 nats/row of the true model (observed 0.08)
    assert ours > PPCA(1).fit(d.x[train]).score(d.x[test]) + 3.0  # and far above the linear model
    rho = spearmanr(m.posterior_mean(d.x[test])[:, 0], d.z[test, 0])[0]
    assert abs(rho) > 0.95  # z = +/- a monotone map of the true latent (the k = 1 symmetry)


def test_linear_vae_matches_exact_ppca():
    d = ppca_data(1000, 8, 2, seed=0)
    train, test = slice(0, 800), slice(800, None)
    exact = PPCA(2).fit(d.x[train]).score(d.x[test])
    vae = VAE(2, hidden=(), lr=1e-2, progress=False).fit(d.x[train], seed=0).score(d.x[test])
    assert abs(vae - exact) < 0.1, (vae, exact)


def _poisson_recovery(model, n=600, p=20, k=3):
    d = poisson_factor_data(n, p, k, seed=0, shape=1.0, rate=1.0)
    mask = np.random.default_rng(1).random(d.x.shape) > 0.2  # 20% of entries held out
    model.fit(d.x, mask=mask, seed=0)
    corr = matched_corr(model.posterior_mean(d.x, mask=mask), d.z)
    z = model.sample_latent(d.x, 200, mask=mask, seed=0)
    pred = logsumexp(model.log_prob_obs(d.x, z), 0) - np.log(200)  # posterior predictive, (n, p)
    truth = poisson.logpmf(d.x, d.params["rate"])[~mask].mean()
    return corr, pred[~mask].mean(), truth


def test_pf_recovers_gamma_factors():
    corr, heldout, truth = _poisson_recovery(PoissonFactorization(3, prior_shape=1.0, prior_rate=1.0, progress=False))
    assert corr.min() > 0.8, corr
    assert heldout > truth - 0.2, (heldout, truth)  # nats per held-out entry (observed gap 0.11)


def test_def_recovers_gamma_factors():
    model = DeepExponentialFamily(3, layers=(4,), z_shape=1.0, batch_size=None, progress=False)
    corr, heldout, truth = _poisson_recovery(model)
    assert corr.min() > 0.8, corr
    assert heldout > truth - 0.2, (heldout, truth)


def test_pf_rejects_real_data_and_says_how_to_encode():
    x = ppca_data(50, 5, 2, seed=0).x
    with pytest.raises(ValueError, match="encode='quantile'"):
        PoissonFactorization(2, max_steps=10, progress=False).fit(x)
    with pytest.raises(ValueError, match="non-negative integer"):
        PoissonFactorization(2, max_steps=10, progress=False).fit(np.abs(np.round(x)) * -1 - 1)
    with pytest.raises(ValueError, match="likelihood='normal'"):
        DeepExponentialFamily(2, max_steps=10, progress=False).fit(x)
    with pytest.raises(ValueError, match="encode"):  # hyperparameters are validated by fit (scikit-learn's rule)
        PoissonFactorization(2, encode="bins").fit(np.round(np.abs(x)))


def test_quantile_counts():
    x = ppca_data(1000, 4, 2, seed=0).x
    counts, edges = quantile_counts(x, n_bins=5)
    assert edges.shape == (4, 4) and counts.shape == x.shape
    assert set(np.unique(counts)) == {0.0, 1.0, 2.0, 3.0, 4.0}
    np.testing.assert_allclose(np.mean(counts == 0, 0), 0.2, atol=0.01)  # bins equally frequent
    assert (np.diff(counts[np.argsort(x[:, 0]), 0]) >= 0).all()  # order-preserving
    new, _ = quantile_counts(x[:10], edges=edges)
    np.testing.assert_array_equal(new, counts[:10])


def test_pf_quantile_encoding_on_real_data():
    x = nonlinear_data(400, 6, 1, seed=0).x
    m = PoissonFactorization(2, encode="quantile", n_bins=8, max_steps=200, progress=False).fit(x[:300], seed=0)
    z = m.posterior_mean(x[300:])  # new real-valued rows go through the stored edges
    assert z.shape == (100, 2) and (z > 0).all()
    rep = m.sample_obs(m.sample_latent(x[:5], 3, seed=0), seed=0)
    vals = m.net_.bin_values.numpy()
    assert all(np.isin(np.float32(rep[..., j]), vals[j]).all() for j in range(6))  # replicates live in data space
    # a replicate re-encodes to the count it was drawn as: log_prob_obs(x_rep, z) is consistent
    counts, _ = quantile_counts(rep.reshape(-1, 6), edges=m.net_.edges.numpy())
    assert counts.max() <= 7
    assert np.isfinite(m.log_prob_obs(rep[0], m.sample_latent(x[:5], 3, seed=0))).all()
