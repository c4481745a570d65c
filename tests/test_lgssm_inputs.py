"""LinearGaussianSSM(inputs="lagged" | "integrators"): the previous row drives the state (issue 31).

Recovery on synthetic data that can fail (a hidden integrator of an observed velocity, weakly expressed in the
other columns), exactness of the filter and likelihood against joint-Gaussian conditioning (also with missing
inputs), online filter = batch filter, save/load, bad inputs, the default model untouched, and the shared contract.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import deconf
from deconf.models import LinearGaussianSSM
from deconf.testing import factor_model_checks

NAMES = "A C d r Q m0 V0 B b".split()


def input_ssm(**prm) -> LinearGaussianSSM:
    """A fitted-looking inputs="lagged" model with the given parameters, through the public ``from_state``."""
    k, p = np.shape(prm["C"])[1], np.shape(prm["C"])[0]
    t = {n + "_": torch.as_tensor(np.asarray(prm[n], dtype=float)) for n in NAMES}
    t.update(loglik_=torch.zeros(1, dtype=torch.float64), n_iter_=torch.ones(1, dtype=torch.int64))
    meta = {"params": json.dumps({"latent_dim": k, "inputs": "lagged"}), "n_features": str(p)}
    return LinearGaussianSSM.from_state(t, meta)


# ---------------------------------------------------------------------- a hidden integrator of an observed velocity
#: velocity u (AR(1)), position h_t = h_{t-1} + 0.1 x_{t-1,0} (never observed), x = [u, 0.5 u + 0.03 h, -0.03 h] + noise
TRUE = dict(
    A=[[0.95, 0.0], [0.0, 1.0]], B=[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], b=[0.0, 0.0],
    C=[[1.0, 0.0], [0.5, 0.03], [0.0, -0.03]], d=[0.0, 0.0, 0.0], r=[0.05**2, 0.3**2, 0.3**2],
    Q=[[0.09, 0.0], [0.0, 1e-10]], m0=[0.0, 0.0], V0=[[1.0, 0.0], [0.0, 1e-10]],
)  # fmt: skip
EPISODES, LENGTH, TRAIN = 16, 150, 12


def simulate(prm, episodes, length, seed):
    """Rows, hidden states and starts of ``episodes`` episodes from an inputs="lagged" model."""
    rng = np.random.default_rng(seed)
    a, bm, bv, c, d = (np.asarray(prm[n], float) for n in ("A", "B", "b", "C", "d"))
    r, q, m0, v0 = (np.asarray(prm[n], float) for n in ("r", "Q", "m0", "V0"))
    lq, lv = np.linalg.cholesky(q), np.linalg.cholesky(v0)
    xs, zs, starts = [], [], []
    for _ in range(episodes):
        z = m0 + lv @ rng.normal(size=len(m0))
        for t in range(length):
            if t:
                z = a @ z + bm @ xs[-1] + bv + lq @ rng.normal(size=len(m0))
            xs.append(c @ z + d + np.sqrt(r) * rng.normal(size=len(d)))
            zs.append(z)
            starts.append(t == 0)
    return np.asarray(xs), np.asarray(zs), np.asarray(starts)


@pytest.fixture(scope="module")
def recovery():
    x, z, s = simulate(TRUE, EPISODES, LENGTH, seed=0)
    n = TRAIN * LENGTH
    fit = LinearGaussianSSM(4, inputs="lagged", max_iter=40, progress=False).fit(x[:n], episode_starts=s[:n], seed=0)
    return fit, x, z[:, 1], s, n


def heldout_r2(features, target, n):
    a = np.c_[features, np.ones(len(features))]
    coef, *_ = np.linalg.lstsq(a[:n], target[:n], rcond=None)
    resid = target[n:] - a[n:] @ coef
    return 1 - resid.var() / target[n:].var()


def test_recovery_filtered_z_carries_the_hidden_integral(recovery):
    fit, x, h, s, n = recovery
    z = fit.posterior_mean(x, episode_starts=s)
    assert heldout_r2(x, h, n) < 0.6  # the hidden position is not in x_t (measured 0.19)
    assert heldout_r2(np.c_[x, z], h, n) > 0.98  # measured 0.9986 (plain LGSSM(4): 0.915)
    plain = LinearGaussianSSM(4, max_iter=40, progress=False).fit(x[:n], episode_starts=s[:n], seed=0)
    # a plain LGSSM of the same size, for reference only (it may or may not carry h); the inputs model must
    assert heldout_r2(np.c_[x, z], h, n) >= heldout_r2(np.c_[x, plain.posterior_mean(x, episode_starts=s)], h, n) - 0.01


def test_recovery_heldout_loglik_close_to_true_model(recovery):
    fit, x, _, s, n = recovery
    true = input_ssm(**TRUE)
    ll_fit = fit.score_samples(x[n:], episode_starts=s[n:]).mean()
    ll_true = true.score_samples(x[n:], episode_starts=s[n:]).mean()
    assert ll_true - 0.02 < ll_fit < ll_true + 0.02  # measured 0.006 below


def test_em_loglik_never_decreases(recovery):
    fit = recovery[0]
    assert fit.n_iter_ == len(fit.loglik_) > 2
    assert (np.diff(fit.loglik_) >= -1e-9 * np.abs(fit.loglik_[1:])).all()
    assert fit.B_.shape == (4, 3) and fit.b_.shape == (4,)


# ---------------------------------------------------------------------- exactness against joint-Gaussian conditioning
def random_input_ssm(k, p, seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, k))
    lq, lv = rng.normal(size=(k, k)), rng.normal(size=(k, k))
    prm = dict(A=0.7 * a / np.abs(np.linalg.eigvals(a)).max(), B=0.5 * rng.normal(size=(k, p)), b=rng.normal(size=k),
               C=rng.normal(size=(p, k)), d=rng.normal(size=p), r=rng.uniform(0.2, 1.0, p),
               Q=lq @ lq.T / k + 0.1 * np.eye(k), m0=rng.normal(size=k), V0=lv @ lv.T / k + 0.5 * np.eye(k))  # fmt: skip
    return input_ssm(**prm), prm


def joint_gaussian(prm, length):
    """Mean and covariance of (z_1..z_T, x_1..x_T) of one episode, as affine maps of standard noise."""
    a, bm, bv, c, d, r, q, m0, v0 = (np.asarray(prm[n], float) for n in ("A", "B", "b", "C", "d", "r", "Q", "m0", "V0"))
    k, p = c.shape[1], c.shape[0]
    dim = k * length + p * length  # noise: z_1 / w_t (k each), v_t (p each)
    zm, zl, xm, xl = [], [], [], []
    lq, lv = np.linalg.cholesky(q), np.linalg.cholesky(v0)
    for t in range(length):
        load = np.zeros((k, dim))
        load[:, t * k : (t + 1) * k] = lv if t == 0 else lq
        if t == 0:
            mean = m0.copy()
        else:
            mean = a @ zm[-1] + bm @ xm[-1] + bv
            load += a @ zl[-1] + bm @ xl[-1]
        zm.append(mean), zl.append(load)
        xload = c @ load
        xload[:, k * length + t * p : k * length + (t + 1) * p] += np.diag(np.sqrt(r))
        xm.append(c @ mean + d), xl.append(xload)
    m = np.concatenate(zm + xm)
    lo = np.concatenate(zl + xl)
    return m, lo @ lo.T, k, p


@pytest.mark.parametrize("missing", [False, True])
def test_filter_and_loglik_match_joint_gaussian_conditioning(missing):
    model, prm = random_input_ssm(2, 3, seed=1)
    length = 6
    rng = np.random.default_rng(2)
    x = rng.normal(size=(length, 3)) * 2
    mask = np.ones_like(x, dtype=bool)
    if missing:
        mask[1, [0, 2]] = False
        mask[3, 1] = False
        mask[4, :2] = False
    mean, cov, k, p = joint_gaussian(prm, length)
    xi = k * length + np.arange(length * p).reshape(length, p)  # index of x_t,j in the joint vector
    got = model.posterior_mean(np.where(mask, x, np.nan), mask=mask)
    ll = model.score_samples(np.where(mask, x, np.nan), mask=mask)
    for t in range(length):
        o = xi[: t + 1][mask[: t + 1]]
        val = x[: t + 1][mask[: t + 1]]
        zi = np.arange(t * k, (t + 1) * k)
        gain = cov[np.ix_(zi, o)] @ np.linalg.inv(cov[np.ix_(o, o)])
        np.testing.assert_allclose(got[t], mean[zi] + gain @ (val - mean[o]), rtol=1e-9, atol=1e-9)
    o = xi[mask]
    e = x[mask] - mean[o]
    s = cov[np.ix_(o, o)]
    total = -0.5 * (e @ np.linalg.solve(s, e) + np.linalg.slogdet(s)[1] + len(o) * np.log(2 * np.pi))
    np.testing.assert_allclose(ll.sum(), total, rtol=1e-10)
    # the Pyro model's log-density is the same exact log-likelihood
    import pyro.poutine as poutine

    tr = poutine.trace(model.model).get_trace(torch.as_tensor(np.where(mask, x, 0.0)), mask=torch.as_tensor(mask))
    np.testing.assert_allclose(float(tr.log_prob_sum()), total, rtol=1e-9)


def test_em_with_a_mask_runs_and_heldout_density_is_finite():
    x, _, s = simulate(TRUE, 4, 40, seed=3)
    mask = np.random.default_rng(4).random(x.shape) > 0.2
    mask[~mask.any(1), 0] = True
    fit = LinearGaussianSSM(4, inputs="lagged", max_iter=5, progress=False).fit(x, episode_starts=s, mask=mask, seed=0)
    dens = fit.heldout_log_density(x, ~mask, episode_starts=s)
    assert np.isfinite(dens).all() and dens.shape == ((~mask).any(1).sum(),)


# ---------------------------------------------------------------------- online filter, save/load, errors
def test_online_filter_equals_batch_transform(recovery):
    fit, x, _, s, n = recovery
    rows = x[n:].reshape(EPISODES - TRAIN, LENGTH, 3)
    batch = fit.transform(x[n:], episode_starts=s[n:]).reshape(rows.shape[0], LENGTH, -1)
    f = fit.filter(rows.shape[0])
    online = np.stack([f.step(rows[:, t]) for t in range(LENGTH)], 1)
    np.testing.assert_array_equal(online, batch)
    # a partial step: envs left out keep their state (the remembered previous row included)
    f = fit.filter(2)
    f.step(rows[:2, 0])
    go = np.array([True, False])
    f.step(rows[:2, 1], env_mask=go)
    f.step(rows[:2, 1], env_mask=~go)
    np.testing.assert_array_equal(f.step(rows[:2, 2]), batch[:2, 2])
    f.reset(np.array([False, True]))
    out = f.step(rows[:2, 0])
    np.testing.assert_array_equal(out[1], batch[1, 0])


def test_save_load_round_trip_is_exact(tmp_path, recovery):
    fit, x, _, s, _ = recovery
    path = tmp_path / "m.safetensors"
    deconf.save_model(fit, path)
    back = deconf.load(path)
    assert back.inputs == "lagged" and repr(back) == repr(fit)
    for name in ("posterior_mean", "score_samples", "smoothed_mean"):
        np.testing.assert_array_equal(getattr(back, name)(x, episode_starts=s), getattr(fit, name)(x, episode_starts=s))
    np.testing.assert_array_equal(back.B_, fit.B_)
    tensors, meta = fit.state()
    del tensors["B_"]
    with pytest.raises(ValueError, match="B_"):
        LinearGaussianSSM.from_state(tensors, meta)


def test_bad_inputs_raise_clear_errors():
    x, _, s = simulate(TRUE, 2, 20, seed=5)
    with pytest.raises(ValueError, match="inputs must be one of"):
        LinearGaussianSSM(4, inputs="observed").fit(x, episode_starts=s)
    with pytest.raises(ValueError, match="latent_dim > p"):
        LinearGaussianSSM(3, inputs="lagged", progress=False).fit(x, episode_starts=s)
    fit = LinearGaussianSSM(4, inputs="lagged", max_iter=3, progress=False).fit(x, episode_starts=s)
    with pytest.raises(ValueError, match="shape"):
        fit.filter(2).step(x[:2, :2])


def test_default_model_is_unchanged_by_the_option():
    assert repr(LinearGaussianSSM(3)) == "LinearGaussianSSM(latent_dim=3, max_iter=300, tol=1e-06, progress=None)"
    assert repr(LinearGaussianSSM(3, inputs="lagged")).endswith("progress=None, inputs='lagged')")
    x, _, s = simulate(TRUE, 2, 30, seed=6)
    fit = LinearGaussianSSM(2, max_iter=3, progress=False).fit(x, episode_starts=s)
    assert fit.B_ is None and "B_" not in fit.state()[0] and "inputs" not in fit.state()[1]["params"]


# ---------------------------------------------------------------------- inputs="integrators": the integrators kept
@pytest.fixture(scope="module")
def kept():
    x, z, s = simulate(TRUE, EPISODES, LENGTH, seed=0)
    n = TRAIN * LENGTH
    fit = LinearGaussianSSM(4, inputs="integrators", max_iter=40, progress=False)
    return fit.fit(x[:n], episode_starts=s[:n], seed=0), x, z[:, 1], s, n


def test_integrators_recovery_of_the_hidden_integral(kept):
    fit, x, h, s, n = kept
    z = fit.posterior_mean(x, episode_starts=s)
    assert heldout_r2(x, h, n) < 0.6  # measured 0.19
    assert heldout_r2(np.c_[x, z], h, n) > 0.98  # measured 0.9986
    # the first integrator state alone (state 1: one plain state, then one per column) carries h up to scale
    # and offset, as the true model's does (tolerance: R^2 > 0.98; measured 0.9986)
    assert heldout_r2(z[:, [1]], h, n) > 0.98
    true = input_ssm(**TRUE)
    ll_fit = fit.score_samples(x[n:], episode_starts=s[n:]).mean()
    ll_true = true.score_samples(x[n:], episode_starts=s[n:]).mean()
    assert ll_true - 0.02 < ll_fit < ll_true + 0.02  # measured 0.006 below


def test_integrators_keep_their_dynamics_and_em_is_monotone(kept):
    fit, x, _, s, n = kept
    k1, p = 1, 3
    assert fit.n_iter_ == len(fit.loglik_) > 45  # the plain stage (1 state), then the input-driven one
    assert (np.diff(fit.loglik_) >= -1e-9 * np.abs(fit.loglik_[1:])).all()
    # the integrator rows: A = [0, I], B = diag(0.01 / sd_j), b = -0.01 mu_j / sd_j of the training rows, exactly
    np.testing.assert_array_equal(fit.A_[k1:], np.c_[np.zeros((p, k1)), np.eye(p)])
    mu, sd = x[:n].mean(0), x[:n].std(0)
    np.testing.assert_allclose(fit.B_[k1:], np.diag(0.01 / sd), rtol=1e-12, atol=0)
    np.testing.assert_allclose(fit.b_[k1:], -0.01 * mu / sd, rtol=1e-12)
    assert (fit.Q_[:k1, k1:] == 0).all() and (fit.Q_[k1:, :k1] == 0).all()  # block-diagonal Q
    assert np.abs(fit.A_[:k1]).max() > 0 and np.abs(fit.B_[:k1]).max() > 0  # the plain rows are learned


def test_integrators_em_is_monotone_with_a_mask_free_start_of_many_states():
    """A larger model (2 plain states + 3 integrators) on another draw: every iteration's log-likelihood is at
    least the previous one's, to rounding (relative 1e-9)."""
    x, _, s = simulate(TRUE, 6, 80, seed=11)
    fit = LinearGaussianSSM(5, inputs="integrators", max_iter=30, tol=0, progress=False).fit(x, episode_starts=s)
    assert len(fit.loglik_) == 60
    assert (np.diff(fit.loglik_) >= -1e-9 * np.abs(fit.loglik_[1:])).all()
    assert fit.loglik_[-1] > fit.loglik_[30]  # the constrained stage still improves on its start


def test_integrators_save_load_round_trip(tmp_path, kept):
    fit, x, _, s, _ = kept
    path = tmp_path / "m.safetensors"
    deconf.save_model(fit, path)
    back = deconf.load(path)
    assert back.inputs == "integrators" and repr(back) == repr(fit)
    assert repr(fit).endswith("inputs='integrators')")
    for name in ("posterior_mean", "score_samples", "smoothed_mean"):
        np.testing.assert_array_equal(getattr(back, name)(x, episode_starts=s), getattr(fit, name)(x, episode_starts=s))
    for name in ("A_", "B_", "b_", "Q_", "C_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(fit, name))


def test_integrators_bad_inputs():
    x, _, s = simulate(TRUE, 2, 20, seed=5)
    with pytest.raises(ValueError, match=r"inputs='integrators' needs latent_dim > p = 3"):
        LinearGaussianSSM(3, inputs="integrators", progress=False).fit(x, episode_starts=s)
    with pytest.raises(ValueError, match="inputs must be one of"):
        LinearGaussianSSM(4, inputs="integrator").fit(x, episode_starts=s)
    fit = LinearGaussianSSM(4, inputs="integrators", max_iter=3, progress=False).fit(x, episode_starts=s)
    with pytest.raises(ValueError, match="shape"):
        fit.filter(2).step(x[:2, :2])
    tensors, meta = fit.state()
    del tensors["b_"]
    with pytest.raises(ValueError, match="b_"):
        LinearGaussianSSM.from_state(tensors, meta)


# ---------------------------------------------------------------------- the shared contract
def _contract():
    x, _, s = simulate(TRUE, 4, 25, seed=7)
    s[60] = True  # unequal lengths
    return dict(factor_model_checks(lambda: LinearGaussianSSM(4, inputs="lagged", max_iter=4, progress=False), x,
                                    episode_starts=s))  # fmt: skip


CHECKS = _contract()


@pytest.mark.parametrize("check", list(CHECKS))
def test_contract(check):
    CHECKS[check]()
