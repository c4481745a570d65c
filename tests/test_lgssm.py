"""LinearGaussianSSM: recovery from known parameters, exactness of the Kalman filter/smoother against
independent implementations, EM monotonicity, the Pyro GaussianHMM cross-check, the online filter, save/load."""

from __future__ import annotations

import json

import numpy as np
import pyro.poutine as poutine
import pytest
import torch

import deconf
from deconf.models import MODELS, LinearGaussianSSM

# ---------------------------------------------------------------------- helpers


def ssm(a, c, d, r, q, m0, v0) -> LinearGaussianSSM:
    """A fitted-looking model with the given parameters, built through the public ``from_state``."""
    k, p = np.shape(c)[1], np.shape(c)[0]
    t = {n + "_": torch.as_tensor(np.asarray(v, dtype=float)) for n, v in zip("A C d r Q m0 V0".split(), (a, c, d, r, q, m0, v0))}
    t.update(loglik_=torch.zeros(1, dtype=torch.float64), n_iter_=torch.ones(1, dtype=torch.int64))
    return LinearGaussianSSM.from_state(t, {"params": json.dumps({"latent_dim": k}), "n_features": str(p)})


def random_ssm(k: int, p: int, seed: int):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, k))
    a = 0.9 * a / np.abs(np.linalg.eigvals(a)).max()
    lq, lv = rng.normal(size=(k, k)), rng.normal(size=(k, k))
    prm = dict(a=a, c=rng.normal(size=(p, k)), d=rng.normal(size=p), r=rng.uniform(0.2, 1.0, p),
               q=lq @ lq.T / k + 0.1 * np.eye(k), m0=rng.normal(size=k), v0=lv @ lv.T / k + 0.5 * np.eye(k))  # fmt: skip
    return ssm(**prm), prm


def stacked(lengths, p, seed, missing=0.0):
    """Random rows of episodes with the given lengths, their starts and (optionally) a random mask."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(sum(lengths), p))
    starts = np.concatenate([np.arange(n) == 0 for n in lengths])
    mask = rng.uniform(size=x.shape) >= missing
    mask[~mask.any(1), 0] = True
    return x, starts, mask


def textbook_kalman(x, mask, prm):
    """Covariance-form Kalman filter on each row's observed entries (Bishop PRML 13.84-13.89), plain numpy."""
    a, c, d, r, q, m0, v0 = (prm[n] for n in ("a", "c", "d", "r", "q", "m0", "v0"))
    mean, cov, ll = [], [], []
    m, v = m0, v0
    for t in range(len(x)):
        if t > 0:
            m, v = a @ m, a @ v @ a.T + q
        o = mask[t]
        co = c[o]
        s = co @ v @ co.T + np.diag(r[o])
        e = x[t, o] - co @ m - d[o]
        gain = v @ co.T @ np.linalg.inv(s)
        ll.append(-0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(s)[1] + e @ np.linalg.solve(s, e)))
        m, v = m + gain @ e, v - gain @ co @ v
        mean.append(m)
        cov.append(v)
    return np.array(mean), np.array(cov), np.array(ll)


def joint_gaussian_smoother(x, mask, prm):
    """Smoothed moments and log-likelihood of one episode by conditioning the joint Gaussian of (z_1:T, x_1:T)."""
    a, c, d, r, q, m0, v0 = (prm[n] for n in ("a", "c", "d", "r", "q", "m0", "v0"))
    n, k = len(x), len(m0)
    marg = [v0]
    for _ in range(1, n):
        marg.append(a @ marg[-1] @ a.T + q)
    sig = np.zeros((n * k, n * k))
    for s in range(n):
        for t in range(s, n):
            blk = np.linalg.matrix_power(a, t - s) @ marg[s]
            sig[t * k : (t + 1) * k, s * k : (s + 1) * k] = blk
            sig[s * k : (s + 1) * k, t * k : (t + 1) * k] = blk.T
    mz = np.concatenate([np.linalg.matrix_power(a, t) @ m0 for t in range(n)])
    h = np.kron(np.eye(n), c)
    o = mask.reshape(-1)
    sx = (h @ sig @ h.T + np.diag(np.tile(r, n)))[np.ix_(o, o)]
    e = x.reshape(-1)[o] - (h @ mz + np.tile(d, n))[o]
    g = sig @ h[o].T @ np.linalg.inv(sx)
    pm, ps = mz + g @ e, sig - g @ h[o] @ sig
    ll = -0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(sx)[1] + e @ np.linalg.solve(sx, e))
    return pm.reshape(n, k), np.array([ps[t * k : (t + 1) * k, t * k : (t + 1) * k] for t in range(n)]), ll


def textbook_rts(x, mask, prm):
    """Rauch-Tung-Striebel smoother on top of :func:`textbook_kalman` (PRML 13.100-13.102), plain numpy."""
    a, q = prm["a"], prm["q"]
    mf, pf, _ = textbook_kalman(x, mask, prm)
    ms, ps = mf.copy(), pf.copy()
    for t in range(len(x) - 2, -1, -1):
        pp = a @ pf[t] @ a.T + q
        j = pf[t] @ a.T @ np.linalg.inv(pp)
        ms[t] = mf[t] + j @ (ms[t + 1] - a @ mf[t])
        ps[t] = pf[t] + j @ (ps[t + 1] - pp) @ j.T
    return ms, ps


def split(values, lengths):
    return np.split(values, np.cumsum(lengths)[:-1])


# ---------------------------------------------------------------------- recovery

DT = 0.1


def oscillator_params(seed: int = 0) -> dict:
    """A damped oscillator (position, velocity) plus an AR(1) factor; position is never observed.

    position_t = position_{t-1} + DT * velocity_{t-1} (+ tiny noise, so that Q is positive definite): a hidden
    integrator of the observed velocity, identifiable only through the dynamics (velocity is pulled back by
    the position).
    """
    rng = np.random.default_rng(seed)
    omega, damping = 2.0, 0.3
    a = np.array([[1.0, DT, 0.0], [-DT * omega**2, 1.0 - DT * damping, 0.0], [0.0, 0.0, 0.9]])
    p = 5
    c = np.zeros((p, 3))
    c[:, 1:] = rng.normal(size=(p, 2))
    c[0] = [0.0, 1.0, 0.0]  # the velocity itself is one observed column
    return dict(a=a, c=c, d=np.full(p, 0.5), r=np.full(p, 0.36), q=np.diag([1e-5, 0.01, 0.04]),
                m0=np.zeros(3), v0=np.diag([1.0, 1.0, 0.25]))  # fmt: skip


def simulate(prm: dict, lengths, seed: int):
    rng = np.random.default_rng(seed)
    xs, zs = [], []
    for n in lengths:
        z = np.zeros((n, 3))
        z[0] = rng.multivariate_normal(prm["m0"], prm["v0"])
        w = rng.multivariate_normal(np.zeros(3), prm["q"], size=n)
        for t in range(1, n):
            z[t] = prm["a"] @ z[t - 1] + w[t]
        xs.append(z @ prm["c"].T + prm["d"] + np.sqrt(prm["r"]) * rng.normal(size=(n, len(prm["d"]))))
        zs.append(z)
    return np.concatenate(xs), np.concatenate([np.arange(n) == 0 for n in lengths]), np.concatenate(zs)


TRAIN_LENGTHS = [400, 350, 420, 380, 300, 400, 360, 390]
TEST_LENGTHS = [400, 300, 450, 350, 400]


@pytest.fixture(scope="module")
def recovery():
    prm = oscillator_params()
    x, s, z = simulate(prm, TRAIN_LENGTHS, seed=1)
    xt, st, zt = simulate(prm, TEST_LENGTHS, seed=2)
    fit = LinearGaussianSSM(3, progress=False).fit(x, episode_starts=s, seed=0)
    return dict(prm=prm, fit=fit, true=ssm(**prm), train=(x, s, z), test=(xt, st, zt))


def test_recovery_heldout_loglik_close_to_true_model(recovery):
    fit, true = recovery["fit"], recovery["true"]
    xt, st, _ = recovery["test"]
    gap = true.score(xt, episode_starts=st) - fit.score(xt, episode_starts=st)
    # ~40 parameters fitted on 2,900 rows: the expected held-out gap is ~0.01 nats per row (0.009 measured)
    assert gap < 0.02, gap
    # and a static model of the same rows is far worse: the dynamics carry most of the likelihood
    assert true.score(xt, episode_starts=st) - deconf.models.PPCA(2).fit(xt).score(xt) > 0.5


def test_recovery_eigenvalues_of_a(recovery):
    true_eig = np.sort_complex(np.linalg.eigvals(recovery["prm"]["a"]))  # 0.9, 0.985 -/+ 0.199i
    fit_eig = np.sort_complex(np.linalg.eigvals(recovery["fit"].A_))
    np.testing.assert_allclose(fit_eig, true_eig, atol=0.01)


def test_recovery_hidden_integrator_from_filtered_z(recovery):
    fit = recovery["fit"]
    (x, s, z), (xt, st, zt) = recovery["train"], recovery["test"]

    def r2(features_train, features_test):
        coef, *_ = np.linalg.lstsq(np.c_[features_train, np.ones(len(x))], z[:, 0], rcond=None)
        resid = zt[:, 0] - np.c_[features_test, np.ones(len(xt))] @ coef
        return 1 - (resid**2).sum() / ((zt[:, 0] - zt[:, 0].mean()) ** 2).sum()

    # the linear map is fitted on the training episodes and scored on the held-out ones
    assert r2(fit.posterior_mean(x, episode_starts=s), fit.posterior_mean(xt, episode_starts=st)) >= 0.95
    assert r2(x, xt) < 0.5  # the position is not a function of the current observation


def test_em_loglik_never_decreases(recovery):
    ll = recovery["fit"].loglik_
    assert len(ll) >= 3 and recovery["fit"].n_iter_ == len(ll)
    assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[1:]))
    x, s, _ = recovery["train"]
    np.testing.assert_allclose(ll[-1], recovery["fit"].score_samples(x, episode_starts=s).sum(), rtol=1e-12)


def test_em_loglik_never_decreases_with_missing_entries_and_k_above_p():
    prm = oscillator_params()
    x, s, _ = simulate(prm, [200, 150, 120], seed=3)
    mask = np.random.default_rng(4).uniform(size=x.shape) > 0.3
    mask[~mask.any(1), 0] = True
    x[~mask] = np.nan  # unobserved entries may hold anything
    fit = LinearGaussianSSM(6, max_iter=40, tol=0.0, progress=False).fit(x, episode_starts=s, mask=mask)
    ll = fit.loglik_
    assert len(ll) == 40
    assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[1:]))
    assert np.all(np.linalg.eigvalsh(fit.Q_) > 0) and np.all(np.linalg.eigvalsh(fit.V0_) > 0)
    np.testing.assert_array_equal(fit.Q_, fit.Q_.T)


# ---------------------------------------------------------------------- exactness


@pytest.mark.parametrize("missing", [0.0, 0.35])
def test_filter_matches_textbook_kalman(missing):
    model, prm = random_ssm(3, 4, seed=0)
    lengths = [9, 4, 9, 2, 6]
    x, s, mask = stacked(lengths, 4, seed=1, missing=missing)
    kw = dict(episode_starts=s, mask=mask if missing else None)
    mean, cov, ll = model.posterior_mean(x, **kw), model.posterior_cov(x, **kw), model.score_samples(x, **kw)
    for xe, me, mean_e, cov_e, ll_e in zip(split(x, lengths), split(mask, lengths), split(mean, lengths),
                                           split(cov, lengths), split(ll, lengths)):  # fmt: skip
        ref_mean, ref_cov, ref_ll = textbook_kalman(xe, me, prm)
        np.testing.assert_allclose(mean_e, ref_mean, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cov_e, ref_cov, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ll_e, ref_ll, rtol=1e-9)


@pytest.mark.parametrize("missing", [0.0, 0.35])
def test_smoother_matches_joint_gaussian_conditioning(missing):
    model, prm = random_ssm(2, 3, seed=5)
    lengths = [6, 3, 6, 5]
    x, s, mask = stacked(lengths, 3, seed=6, missing=missing)
    kw = dict(episode_starts=s, mask=mask if missing else None)
    sm, sc, ll = model.smoothed_mean(x, **kw), model.smoothed_cov(x, **kw), model.score_samples(x, **kw)
    for xe, me, sm_e, sc_e, ll_e in zip(split(x, lengths), split(mask, lengths), split(sm, lengths),
                                        split(sc, lengths), split(ll, lengths)):  # fmt: skip
        ref_m, ref_c, ref_ll = joint_gaussian_smoother(xe, me, prm)
        np.testing.assert_allclose(sm_e, ref_m, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sc_e, ref_c, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ll_e.sum(), ref_ll, rtol=1e-10)  # one-step predictives sum to the episode's


def test_long_episodes_match_textbook_filter_and_smoother():
    # long enough for the covariance schedule and the backward recursion to reach their steady states
    model, prm = random_ssm(3, 4, seed=20)
    lengths = [300, 260, 300, 40]
    x, s, _ = stacked(lengths, 4, seed=21)
    got = [model.posterior_mean(x, episode_starts=s), model.posterior_cov(x, episode_starts=s),
           model.smoothed_mean(x, episode_starts=s), model.smoothed_cov(x, episode_starts=s)]  # fmt: skip
    for i, xe in enumerate(split(x, lengths)):
        full = np.ones(xe.shape, dtype=bool)
        mf, pf, _ = textbook_kalman(xe, full, prm)
        ms, ps = textbook_rts(xe, full, prm)
        for value, ref in zip(got, (mf, pf, ms, ps)):
            np.testing.assert_allclose(split(value, lengths)[i], ref, rtol=1e-9, atol=1e-11)


def test_filter_equals_smoother_at_the_last_step():
    model, _ = random_ssm(3, 5, seed=2)
    lengths = [30, 12, 25]
    x, s, mask = stacked(lengths, 5, seed=3, missing=0.2)
    for m in (None, mask):
        last = np.cumsum(lengths) - 1
        f, sm = model.posterior_mean(x, episode_starts=s, mask=m), model.smoothed_mean(x, episode_starts=s, mask=m)
        np.testing.assert_allclose(sm[last], f[last], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(model.smoothed_cov(x, episode_starts=s, mask=m)[last],
                                   model.posterior_cov(x, episode_starts=s, mask=m)[last], rtol=1e-12, atol=1e-14)  # fmt: skip
        assert np.abs(sm[: last[0]] - f[: last[0]]).max() > 1e-3  # elsewhere the future matters


def test_mask_equals_filtering_the_observed_columns():
    model, prm = random_ssm(3, 6, seed=4)
    keep = [0, 2, 5]
    sub = ssm(prm["a"], prm["c"][keep], prm["d"][keep], prm["r"][keep], prm["q"], prm["m0"], prm["v0"])
    x, s, _ = stacked([20, 15], 6, seed=5)
    mask = np.zeros_like(x, dtype=bool)
    mask[:, keep] = True
    x_nan = x.copy()
    x_nan[~mask] = np.nan
    for method in ("posterior_mean", "posterior_cov", "score_samples", "smoothed_mean"):
        full = getattr(model, method)(x_nan, episode_starts=s, mask=mask)
        np.testing.assert_allclose(full, getattr(sub, method)(x[:, keep], episode_starts=s), rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_gaussian_hmm_log_prob_matches_kalman(missing):
    model, _ = random_ssm(3, 4, seed=7)
    lengths = [12, 7, 12, 3]
    x, s, mask = stacked(lengths, 4, seed=8, missing=missing)
    m = torch.as_tensor(mask) if missing else None
    trace = poutine.trace(model.model).get_trace(torch.as_tensor(x), mask=m, episode_starts=s)
    assert type(trace.nodes["obs"]["fn"]).__name__ == "GaussianHMM"
    lp = float(trace.log_prob_sum())
    ref = model.score_samples(x, episode_starts=s, mask=mask if missing else None).sum()
    np.testing.assert_allclose(lp, ref, rtol=1e-8)
    assert poutine.trace(model.guide).get_trace(torch.as_tensor(x), episode_starts=s).nodes.keys() <= {"_INPUT", "_RETURN"}
    assert model.model(num_rows=9).shape == (9, 4)


def test_sample_latent_draws_from_the_filtering_marginals():
    model, _ = random_ssm(2, 3, seed=9)
    x, s, _ = stacked([5, 4], 3, seed=10)
    draws = model.sample_latent(x, 40_000, episode_starts=s, seed=0)
    assert draws.shape == (40_000, 9, 2)
    np.testing.assert_allclose(draws.mean(0), model.posterior_mean(x, episode_starts=s), atol=0.03)
    emp = np.einsum("sni,snj->nij", draws - draws.mean(0), draws - draws.mean(0)) / len(draws)
    np.testing.assert_allclose(emp, model.posterior_cov(x, episode_starts=s), atol=0.03)
    np.testing.assert_array_equal(draws, model.sample_latent(x, 40_000, episode_starts=s, seed=0))


# ---------------------------------------------------------------------- exact held-out predictive


def test_heldout_log_density_matches_textbook_predictive():
    """log p(x_{t,H} | past, x_{t,O}) against the textbook filter on the observed entries and scipy's Gaussian."""
    from scipy import stats

    from deconf.checks.heldout import heldout_mask

    model, prm = random_ssm(3, 5, seed=4)
    x, starts, _ = stacked([30, 25], 5, seed=5)
    held = heldout_mask(x.shape, 0.3, seed=6)
    got = model.heldout_log_density(x, held, episode_starts=starts)
    want = []
    for lo, hi in ((0, 30), (30, 55)):
        mean, cov, _ = textbook_kalman(x[lo:hi], ~held[lo:hi], prm)
        for t in range(hi - lo):
            h = held[lo + t]
            if h.any():
                c = prm["c"][h]
                want.append(stats.multivariate_normal(c @ mean[t] + prm["d"][h],
                                                      c @ cov[t] @ c.T + np.diag(prm["r"][h])).logpdf(x[lo + t, h]))
    np.testing.assert_allclose(got, want, rtol=1e-9)


@pytest.mark.parametrize("tiny_noise", [False, True])
def test_heldout_loglik_is_exact_where_monte_carlo_collapses(tiny_noise):
    """The Monte Carlo average over z draws agrees with the exact density when p(x | z) is broad, and falls far
    below it when one observation variance is tiny (the LGSSM's EM fit on Hopper); the check reports the exact one."""
    from deconf.checks import predictive_check
    from deconf.checks.heldout import heldout_log_predictive, heldout_mask
    from deconf.testing import lgssm_data

    data = lgssm_data(8, 40, p=4, k=2, seed=8)
    r = data.params["r"].copy()
    if tiny_noise:
        r[0] = 1e-8
    model = ssm(data.params["A"], data.params["C"], np.ones(4), r, 0.09 * np.eye(2), np.zeros(2), np.eye(2))
    held = heldout_mask(data.x.shape, 0.2, seed=9)
    starts = data.episode_starts
    exact = model.heldout_log_density(data.x, held, episode_starts=starts)
    z = model.sample_latent(data.x, 4000, mask=~held, seed=10, episode_starts=starts)
    mc = heldout_log_predictive(model.log_prob_obs(data.x, z), held)
    per_entry = exact.sum() / held.sum()
    if tiny_noise:
        assert mc.per_entry < per_entry - 5.0, (mc.per_entry, per_entry)
    else:
        assert abs(mc.per_entry - per_entry) < 0.01, (mc.per_entry, per_entry)
    res = predictive_check(LinearGaussianSSM(2, max_iter=30), data.x, num_samples=20, seed=0,
                                         episode_starts=starts)
    fitted = res.model.heldout_log_density(data.x, res.mask, episode_starts=starts)
    np.testing.assert_allclose(res.row_loglik, fitted, rtol=1e-12)
    assert res.heldout_loglik == pytest.approx(fitted.sum() / res.mask.sum(), rel=1e-12)


def test_heldout_log_density_rejects_a_mask_of_the_wrong_shape():
    model, _ = random_ssm(2, 4, seed=7)
    x, starts, _ = stacked([10], 4, seed=1)
    with pytest.raises(ValueError, match="heldout must have the shape"):
        model.heldout_log_density(x, np.zeros((10, 3), bool), episode_starts=starts)


# ---------------------------------------------------------------------- online filter


def test_online_filter_equals_offline_posterior_mean():
    model, prm = random_ssm(4, 5, seed=11)
    lengths = [[30, 7, 51], [12, 40, 9, 25], [2, 88]]  # three envs, episodes of different lengths
    episodes = [[np.random.default_rng(100 * i + j).normal(size=(n, 5)) for j, n in enumerate(ls)] for i, ls in enumerate(lengths)]
    f = model.filter(num_envs=3)
    assert isinstance(f, deconf.models.sequence.OnlineFilter) and f.num_envs == 3
    np.testing.assert_array_equal(f.mean, np.tile(prm["m0"], (3, 1)))
    got = [[[] for _ in ls] for ls in lengths]
    pos = [[0, 0] for _ in lengths]  # (episode, time) per env
    while any(e < len(ls) for (e, _), ls in zip(pos, lengths)):
        x = np.stack([episodes[i][min(e, len(lengths[i]) - 1)][min(t, lengths[i][min(e, len(lengths[i]) - 1)] - 1)]
                      for i, (e, t) in enumerate(pos)])  # fmt: skip
        z = f.step(x)
        done = np.zeros(3, dtype=bool)
        for i, (e, t) in enumerate(pos):
            if e < len(lengths[i]):
                got[i][e].append(z[i])
                pos[i][1] += 1
                if pos[i][1] == lengths[i][e]:
                    pos[i] = [e + 1, 0]
                    done[i] = True
        f.reset(done)
        for i in np.flatnonzero(done):  # right after a reset: the prior
            np.testing.assert_array_equal(f.mean[i], prm["m0"])
            np.testing.assert_array_equal(f.cov[i], prm["v0"])
    for i, ls in enumerate(lengths):
        x = np.concatenate(episodes[i])
        s = np.concatenate([np.arange(n) == 0 for n in ls])
        np.testing.assert_allclose(np.concatenate(got[i]), model.posterior_mean(x, episode_starts=s), rtol=1e-12, atol=1e-13)
    # the covariance an env carries is the offline filtered covariance of its row
    f.reset()
    f.step(episodes[1][1][:1].repeat(3, 0))
    np.testing.assert_allclose(f.cov[0], model.posterior_cov(episodes[1][1], episode_starts=None)[0], rtol=1e-12)


# ---------------------------------------------------------------------- contract (the rest: tests/test_models_contract.py)


def test_registered_and_k_may_exceed_p():
    assert MODELS["lgssm"] is LinearGaussianSSM and LinearGaussianSSM.sequential
    x, s, _ = simulate(oscillator_params(), [60, 50], seed=13)
    fit = LinearGaussianSSM(7, max_iter=5, progress=False).fit(x, episode_starts=s)
    assert fit.A_.shape == (7, 7) and fit.C_.shape == (5, 7) and fit.posterior_mean(x, episode_starts=s).shape == (110, 7)
    assert repr(fit) == "LinearGaussianSSM(latent_dim=7, max_iter=5, tol=1e-06, progress=False)"


def test_save_load_round_trip(tmp_path, recovery):
    fit = recovery["fit"]
    xt, st, _ = recovery["test"]
    back = deconf.load(deconf.save_model(fit, tmp_path / "lgssm.safetensors"))
    for name in ("A_", "C_", "d_", "r_", "Q_", "m0_", "V0_", "loglik_"):  # the means, scores and filter: the checker
        np.testing.assert_array_equal(getattr(back, name), getattr(fit, name))
    assert back.n_iter_ == fit.n_iter_
    for method in ("posterior_cov", "smoothed_cov"):
        np.testing.assert_array_equal(getattr(back, method)(xt, episode_starts=st), getattr(fit, method)(xt, episode_starts=st))


def test_load_rejects_inconsistent_state():
    model, _ = random_ssm(2, 3, seed=14)
    tensors, meta = model.state()
    bad = dict(tensors, Q_=-tensors["Q_"])
    with pytest.raises(ValueError, match="Q_"):  # wrong shapes and missing tensors: the checker
        LinearGaussianSSM.from_state(bad, meta)


def test_seed_reproducibility():
    x, s, _ = simulate(oscillator_params(), [80, 70], seed=16)
    fits = [LinearGaussianSSM(5, max_iter=8, progress=False).fit(x, episode_starts=s, seed=3) for _ in range(3)]
    for b in fits[1:]:  # bit for bit (torch.linalg.lstsq, once used in the start, was not)
        for name in ("A_", "C_", "Q_", "r_", "m0_", "V0_", "loglik_"):
            np.testing.assert_array_equal(getattr(fits[0], name), getattr(b, name))
    np.testing.assert_array_equal(fits[0].sample_posterior_predictive(3, seed=1), fits[1].sample_posterior_predictive(3, seed=1))
