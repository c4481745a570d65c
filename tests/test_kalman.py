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


# ---------------------------------------------------------------------- a time-aligned mask: shared covariances
def aligned_episodes(lengths: list[int], p: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`episodes` with the held-out check's time-aligned mask (one pattern per time index)."""
    x, starts, _ = episodes(lengths, p, seed)
    return x, starts, ~heldout_mask(x.shape, 0.25, seed=seed, episode_starts=starts)


def three_routes(fn):
    """fn() through the reference, the per-row square-root route and the shared route."""
    out = []
    for reference, shared in ((True, True), (False, False), (False, True)):
        kalman._REFERENCE, kalman._SHARED = reference, shared
        try:
            out.append(fn())
        finally:
            kalman._REFERENCE, kalman._SHARED = False, True
    return out


@pytest.mark.parametrize("lengths", [[40, 40, 40], [35, 12, 60, 2, 60]])
def test_a_time_aligned_mask_shares_its_covariances_and_equals_the_reference(lengths):
    model, (x, starts, mask) = random_model(6, 4, seed=1), aligned_episodes(lengths, 4, seed=2)
    ep = model._episodes(x, starts, mask)
    th = model._theta

    def run():
        b = kalman._Batch(ep)
        f = kalman._filter(th, b)
        return b, f, kalman._loglik(th, b, f), kalman._smooth(th, b, f, keep_cov=True)

    ref, rows, (bs, fs, lls, ss) = three_routes(run)
    assert bs.shared is not None and isinstance(fs.sched, kalman._PatternSchedule) and fs.pf.shape[1] == 1
    assert ref[1].lp is None and rows[1].lp is not None  # the other two routes did run per row
    pf = fs.pf[:, 0].index_select(0, bs.time)  # (N, k, k) from one entry per time index
    for br, fr, llr, sr in (ref, rows):
        for name in ("mf", "e"):
            assert_close(bs.rows(getattr(fs, name)), br.rows(getattr(fr, name)), name)
        assert_close(pf, br.rows(fr.pf), "pf")
        assert_close(bs.rows(lls), br.rows(llr), "log-likelihood")
        assert_close(bs.rows(ss.ms), br.rows(sr.ms), "ms")
        assert_close(bs.rows(ss.ps), br.rows(sr.ps), "ps")
        for name in ("s_all", "s_prev", "s_next", "s_cross", "s_first"):
            assert_close(getattr(ss, name), getattr(sr, name), name)


@pytest.mark.parametrize("lengths", [[50, 30, 50], [40, 40]])
def test_em_posterior_and_heldout_density_with_a_time_aligned_mask_equal_the_reference(lengths):
    x, starts, mask = aligned_episodes(lengths, 4, seed=3)
    held = ~mask

    def fit():
        m = LinearGaussianSSM(6, max_iter=15, tol=0.0, progress=False).fit(x, episode_starts=starts, mask=mask, seed=0)
        kw = dict(episode_starts=starts, mask=mask)
        return (m.loglik_, m.A_, m.C_, m.r_, m.posterior_mean(x, **kw), m.posterior_cov(x, **kw),
                m.smoothed_mean(x, **kw), m.smoothed_cov(x, **kw),
                m.heldout_log_density(x, held, episode_starts=starts), m.sample_latent(x, 3, seed=1, **kw))

    names = ("loglik_", "A_", "C_", "r_", "mean", "cov", "smoothed mean", "smoothed cov", "heldout density", "draws")
    ref, rows, new = three_routes(fit)
    for other in (ref, rows):
        for name, a, b in zip(names, new, other):
            assert_close(a, b, name)


def test_the_shared_route_needs_one_pattern_per_time_index():
    model, (x, starts, mask) = random_model(3, 3, seed=4), aligned_episodes([20, 15, 20], 3, seed=5)
    assert kalman._Batch(model._episodes(x, starts, mask)).shared is not None
    assert kalman._Batch(model._episodes(x, starts, ~heldout_mask(x.shape, 0.25, seed=5))).shared is None
    other = mask.copy()
    other[20 + 3] = ~other[20 + 3]  # one row of the second episode differs from the first's at its time index
    other[20 + 3, 0] = True  # (and keeps an observed entry)
    assert kalman._Batch(model._episodes(x, starts, other)).shared is None
    assert kalman._Batch(model._episodes(x, starts, None)).shared is None  # no mask: the plain schedule


def test_the_check_reuses_the_fitted_pattern_schedule_but_not_across_parameters():
    import pickle

    x, starts, mask = aligned_episodes([30, 30], 3, seed=6)
    m = LinearGaussianSSM(2, max_iter=5, tol=0.0, progress=False).fit(x, episode_starts=starts, mask=mask, seed=0)
    cached = m._pattern_sched
    assert isinstance(cached, kalman._PatternSchedule) and cached.th is m._theta
    m.posterior_mean(x, episode_starts=starts, mask=mask)
    assert m._pattern_sched is cached  # the last E-step's covariances are those of the fitted parameters
    want = m.posterior_cov(x, episode_starts=starts, mask=mask)
    m._pattern_sched = None
    np.testing.assert_array_equal(m.posterior_cov(x, episode_starts=starts, mask=mask), want)
    other = ~heldout_mask(x.shape, 0.25, seed=7, episode_starts=starts)
    b = kalman._Batch(m._episodes(x, starts, other))
    f = kalman._filter(m._theta, b, cached)
    assert f.sched is not cached and not cached.matches(m._theta, b.shared)
    assert "_pattern_sched" not in pickle.loads(pickle.dumps(m)).__dict__


def test_a_covariance_that_is_not_positive_definite_raises_on_the_shared_route():
    model, (x, starts, mask) = random_model(3, 3, seed=6), aligned_episodes([10, 10], 3, seed=7)
    th = model._theta._replace(Q=-torch.eye(3, dtype=torch.float64))
    with pytest.raises(torch.linalg.LinAlgError):
        kalman._filter(th, kalman._Batch(model._episodes(x, starts, mask)))
