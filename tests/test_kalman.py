"""The masked Kalman route (square-root update, blockwise work, reused cells) against the step-at-a-time
information form it replaced (``kalman._filter_reference``): the same numbers to rounding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deconf.checks import heldout_mask
from deconf.models import LinearGaussianSSM
from deconf.models import kalman

RTOL = 1e-9


def random_model(k: int, p: int, seed: int) -> LinearGaussianSSM:
    """A fitted-looking LGSSM with random parameters (stable A, PD Q and V0)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, k))
    a = 0.95 * a / np.abs(np.linalg.eigvals(a)).max()
    lq, lv = rng.normal(size=(k, k)), rng.normal(size=(k, k))
    m = LinearGaussianSSM(k)
    m._theta = kalman._Theta(*(torch.as_tensor(v) for v in (
        a, rng.normal(size=(p, k)), rng.normal(size=p), rng.uniform(0.05, 1.0, p), lq @ lq.T / k + 0.05 * np.eye(k),
        rng.normal(size=k), lv @ lv.T / k + 0.1 * np.eye(k))))  # fmt: skip
    m.n_features_in_ = p
    return m


def episodes(lengths: list[int], p: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random walks of the given lengths, 25% of the entries missing (none emptying a row)."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.cumsum(rng.normal(size=(n, p)), 0) * 0.3 for n in lengths])
    starts = np.zeros(len(x), dtype=bool)
    starts[np.cumsum([0, *lengths[:-1]])] = True
    return x, starts, ~heldout_mask(x.shape, 0.25, seed=seed)


def both_routes(fn):
    kalman._REFERENCE = True
    try:
        ref = fn()
    finally:
        kalman._REFERENCE = False
    return ref, fn()


def assert_close(new, ref, what: str) -> None:
    new, ref = torch.as_tensor(new), torch.as_tensor(ref)
    err = float((new - ref).abs().max() / ref.abs().max().clamp_min(1e-300))
    assert err <= RTOL, f"{what}: max relative difference {err:.2e}"


@pytest.mark.parametrize("lengths", [[40, 40, 40], [35, 12, 60, 2, 60]])
def test_masked_filter_and_smoother_equal_the_reference(lengths):
    model, (x, starts, mask) = random_model(6, 4, seed=1), episodes(lengths, 4, seed=2)
    ep = model._episodes(x, starts, mask)
    th = model._theta

    def run():
        b = kalman._Batch(ep)
        f = kalman._filter(th, b)
        return b, f, kalman._loglik(th, b, f), kalman._smooth(th, b, f, keep_cov=True)

    (br, fr, llr, sr), (bn, fn, lln, sn) = both_routes(run)
    assert fr.lp is None and fn.lp is not None  # the two routes did run
    for name in ("mf", "e", "pf"):
        assert_close(bn.rows(getattr(fn, name)), br.rows(getattr(fr, name)), name)
    assert_close(bn.rows(lln), br.rows(llr), "log-likelihood")
    assert_close(bn.rows(sn.ms), br.rows(sr.ms), "ms")
    assert_close(bn.rows(sn.ps), br.rows(sr.ps), "ps")
    for name in ("s_all", "s_prev", "s_next", "s_cross", "s_first"):
        assert_close(getattr(sn, name), getattr(sr, name), name)


def test_masked_em_and_heldout_check_equal_the_reference():
    """EM on masked episodes (k > p) follows the reference's path; the exact held-out density agrees."""
    x, starts, mask = episodes([50, 30, 50], 4, seed=3)

    def fit():
        m = LinearGaussianSSM(6, max_iter=15, tol=0.0, progress=False).fit(x, episode_starts=starts, mask=mask, seed=0)
        held = ~mask
        return (m.loglik_, m.A_, m.C_, m.r_, m.posterior_mean(x, episode_starts=starts, mask=mask),
                m.posterior_cov(x, episode_starts=starts, mask=mask), m.heldout_log_density(x, held, episode_starts=starts))

    ref, new = both_routes(fit)
    for name, a, b in zip(("loglik_", "A_", "C_", "r_", "mean", "cov", "heldout density"), new, ref):
        assert_close(a, b, name)


def test_the_masked_route_reuses_its_cells_across_em_iterations():
    model, (x, starts, mask) = random_model(3, 3, seed=4), episodes([20, 20], 3, seed=5)
    b = kalman._Batch(model._episodes(x, starts, mask))
    f1 = kalman._filter(model._theta, b)
    pf1 = f1.pf.clone()
    f2 = kalman._filter(model._theta, b)
    assert f2.pf.data_ptr() == f1.pf.data_ptr() and torch.equal(f2.pf, pf1)


def test_a_covariance_that_is_not_positive_definite_raises():
    model, (x, starts, mask) = random_model(3, 3, seed=6), episodes([10], 3, seed=7)
    th = model._theta._replace(Q=-torch.eye(3, dtype=torch.float64))
    with pytest.raises(torch.linalg.LinAlgError):
        kalman._filter(th, kalman._Batch(model._episodes(x, starts, mask)))
