"""LinearGaussianSSM(inputs="controls"): a control input that is not emitted, z_t = A z_{t-1} + B u_{t-1} + b + w_t.

Recovery on data simulated from known parameters (held-out log-likelihood close to the true model's, far above the
plain LGSSM's; the transition's eigenvalues), EM's monotone likelihood, the exact filter against Pyro's
GaussianHMM, the online filter (alone and in the IL wrappers) against the batch filter, the check and the
substitution with controls, the saved file, and clear errors for controls that are missing, misshapen or given to a
model that takes none.
"""

from __future__ import annotations

import numpy as np
import pyro
import pytest
import torch

import deconf
from deconf.models import LinearGaussianSSM
from deconf.models.kalman import _Schedule, _Theta

K, P, Q, T = 3, 5, 2, 150
A = np.array([[0.95, 0.1, 0.0], [-0.1, 0.95, 0.0], [0.0, 0.0, 0.9]])


def _simulate(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    rng = np.random.default_rng(seed)
    b, c, d = rng.normal(size=(K, Q)), rng.normal(size=(P, K)), rng.normal(size=P)
    xs, us = [], []
    for _ in range(n_episodes):
        z, u, x = 0.5 * rng.normal(size=K), rng.normal(size=(T, Q)), np.zeros((T, P))
        for t in range(T):
            if t > 0:
                z = A @ z + b @ u[t - 1] + 0.1 * rng.normal(size=K)
            x[t] = c @ z + d + np.sqrt(0.05) * rng.normal(size=P)
        xs.append(x)
        us.append(u)
    starts = np.zeros(n_episodes * T, bool)
    starts[::T] = True
    return np.concatenate(xs), np.concatenate(us), starts, (b, c, d)


@pytest.fixture(scope="module")
def data():
    x, u, starts, params = _simulate(8, seed=0)
    n = 6 * T
    fit = LinearGaussianSSM(K, inputs="controls", max_iter=300, progress=False)
    fit.fit(x[:n], episode_starts=starts[:n], controls=u[:n])
    return x, u, starts, params, n, fit


def _true_model(params, x, u, starts):
    b, c, d = params
    m = LinearGaussianSSM(K, inputs="controls", max_iter=1, progress=False).fit(x, episode_starts=starts, controls=u)
    th = _Theta(*(torch.tensor(v, dtype=torch.float64) for v in
                  (A, c, d, np.full(P, 0.05), 0.01 * np.eye(K), np.zeros(K), 0.25 * np.eye(K), b, np.zeros(K))))
    m._theta, m._sched, m._pattern_sched = th, _Schedule(th), None
    return m


def test_recovers_the_controlled_model(data):
    x, u, starts, params, n, fit = data
    test = slice(n, None)
    true = _true_model(params, x[:n], u[:n], starts[:n])
    plain = LinearGaussianSSM(K, max_iter=300, progress=False).fit(x[:n], episode_starts=starts[:n])
    ll_fit = fit.score(x[test], episode_starts=starts[test], controls=u[test])
    ll_true = true.score(x[test], episode_starts=starts[test], controls=u[test])
    ll_plain = plain.score(x[test], episode_starts=starts[test])
    assert ll_true - ll_fit < 0.06, (ll_fit, ll_true)  # per row, on two held-out episodes of 150 rows
    assert ll_fit - ll_plain > 1.0, (ll_fit, ll_plain)  # the plain model cannot know the controls
    np.testing.assert_allclose(np.sort(np.abs(np.linalg.eigvals(fit.A_))), np.sort(np.abs(np.linalg.eigvals(A))),
                               atol=0.02)
    assert fit.B_.shape == (K, Q) and fit.n_controls_ == Q
    assert np.all(np.diff(fit.loglik_) >= -1e-9 * np.abs(fit.loglik_[1:]))  # EM never lowers the likelihood


def test_exact_likelihood_equals_pyros_gaussian_hmm(data):
    x, u, starts, _, n, fit = data
    rows = slice(0, 2 * T)
    ours = fit.score_samples(x[rows], episode_starts=starts[rows], controls=u[rows]).sum()
    trace = pyro.poutine.trace(fit.model).get_trace(torch.as_tensor(x[rows]), episode_starts=starts[rows],
                                                    controls=u[rows])
    assert float(trace.nodes["obs"]["fn"].log_prob(trace.nodes["obs"]["value"]).sum()) == pytest.approx(ours, rel=1e-9)


def test_the_shared_pattern_route_equals_the_per_row_route(data, monkeypatch):
    import deconf.models.kalman as kalman
    from deconf.checks.heldout import heldout_mask

    x, u, starts, _, n, fit = data
    observed = ~heldout_mask(x[:n].shape, 0.2, seed=1, episode_starts=starts[:n])  # one pattern per time index
    kw = {"episode_starts": starts[:n], "mask": observed, "controls": u[:n]}
    shared = fit.score_samples(x[:n], **kw), fit.posterior_mean(x[:n], **kw), fit.smoothed_mean(x[:n], **kw)
    monkeypatch.setattr(kalman, "_SHARED", False)
    per_row = fit.score_samples(x[:n], **kw), fit.posterior_mean(x[:n], **kw), fit.smoothed_mean(x[:n], **kw)
    for a, b in zip(shared, per_row):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8)


def test_online_filter_equals_the_batch_filter(data):
    x, u, starts, _, n, fit = data
    xe, ue = x[n:].reshape(2, T, P), u[n:].reshape(2, T, Q)
    z = fit.posterior_mean(x[n:], episode_starts=starts[n:], controls=u[n:]).reshape(2, T, K)
    f = fit.filter(2)
    f.reset()
    online = np.stack([f.step(xe[:, t], controls=ue[:, t - 1] if t else np.full((2, Q), np.nan)) for t in range(T)], 1)
    np.testing.assert_allclose(online, z, atol=1e-10)  # (the first step's controls are not read, even NaN)
    f.reset()
    f.step(xe[:, 0], controls=np.zeros((2, Q)))
    half = f.step(xe[:, 1], np.array([True, False]), controls=ue[:, 0])  # env 1 waits
    np.testing.assert_allclose(half[0], z[0, 1], atol=1e-10)
    np.testing.assert_allclose(half[1], z[1, 0], atol=1e-10)


def test_substitution_check_and_file_with_controls(data, tmp_path):
    x, u, starts, _, n, _ = data
    sub = deconf.substitute(x[:n], "lgssm", K, inputs="controls", episode_starts=starts[:n], controls=u[:n],
                            seed=0, max_iter=40, check_kwargs={"num_samples": 40})
    plain = deconf.substitute(x[:n], "lgssm", K, episode_starts=starts[:n], seed=0, max_iter=40,
                              check_kwargs={"num_samples": 40})
    assert sub.check.calibration_pvalue > 0.01 and sub.check.heldout_loglik > plain.check.heldout_loglik + 0.1
    again = deconf.load(sub.save(tmp_path / "s.safetensors"))
    assert np.array_equal(again.z, sub.z) and np.array_equal(again.controls, sub.controls)
    new = {"episode_starts": starts[n:], "controls": u[n:]}
    assert np.array_equal(again.transform(x[n:], **new), sub.transform(x[n:], **new))
    assert np.array_equal(again.smoothed_z, sub.smoothed_z)


def test_clear_errors_for_controls(data):
    x, u, starts, _, n, fit = data
    plain = LinearGaussianSSM(2, max_iter=3, progress=False).fit(x[:n], episode_starts=starts[:n])
    ep = {"episode_starts": starts[:n]}
    cases = [
        (lambda: LinearGaussianSSM(2, inputs="controls").fit(x[:n], **ep), "transition takes controls"),
        (lambda: fit.posterior_mean(x[:n], **ep), "transition takes controls"),
        (lambda: fit.posterior_mean(x[:n], **ep, controls=u[:10]), r"shape \(900, q\)"),
        (lambda: fit.posterior_mean(x[:n], **ep, controls=u[:n, :1]), "2 column"),
        (lambda: fit.posterior_mean(x[:n], **ep, controls=np.where(np.eye(n, Q, dtype=bool), np.nan, u[:n])),
         "NaN or inf"),
        (lambda: plain.posterior_mean(x[:n], **ep, controls=u[:n]), "does not"),
        (lambda: fit.filter(2).step(x[:2]), "pass controls="),
        (lambda: fit.filter(2).step(x[:2], controls=u[:3]), r"shape \(2, 2\)"),
        (lambda: plain.filter(1).step(x[:1], controls=u[:1]), "takes none"),
        (lambda: deconf.substitute(x[:n], "ppca", 2, controls=u[:n]), "ppca is static"),
        (lambda: deconf.substitute(x[:n], "dmm", 2, **ep, controls=u[:n]), "DeepMarkovModel does not"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    with pytest.raises(TypeError, match="real numbers"):
        fit.posterior_mean(x[:n], **ep, controls=np.full((n, Q), "a"))


def test_the_il_wrappers_feed_the_actions_as_controls(tmp_path, pendulum):
    """InvertedPendulum-v5 with its velocities hidden and a PD expert: z filtered online in the env wrappers equals
    the batch filter of the same episode with its actions as controls, and [x, z] linearly gives the velocities."""
    from deconf.il.envs import SubstituteObservation, append_z, make_env
    from deconf.il.evaluate import evaluate

    env_id, hide = pendulum.env_id, pendulum.hide
    demos = pendulum.demos(4, tmp_path, "test/pendulum-controls-v0", 200)
    x = demos.states(hide)
    sub = deconf.substitute(x, "lgssm", 4, inputs="controls", episode_starts=demos.episode_starts,
                            controls=demos.actions, seed=0, check=False, max_iter=100)
    v = demos.dropped_states(hide)
    design = np.c_[x, sub.z, np.ones(len(x))]
    resid = v - design @ np.linalg.lstsq(design, v, rcond=None)[0]
    assert (1 - resid.var(0) / v.var(0) > 0.95).all(), 1 - resid.var(0) / v.var(0)

    online, offline, env = pendulum.replay(sub, 40)
    np.testing.assert_allclose(online, offline, rtol=1e-4, atol=1e-4)  # (float32 observations)
    # the filter is given the action the env applies (clipped to its bounds, as the demonstrations record it)
    zs_after = []
    for a in (np.array([3.0], np.float32), np.array([10.0], np.float32)):
        env.reset(seed=7)
        env.step(np.zeros(1, np.float32))
        zs_after.append(env.step(a)[0][2:])
    np.testing.assert_array_equal(zs_after[0], zs_after[1])
    res = evaluate(lambda o: np.zeros((len(o), 1), np.float32), lambda: make_env(env_id, drop_dims=hide), 2, seed=0,
                   wrap_vector=append_z(sub))  # the vector wrapper runs whole episodes with it
    assert res.returns.shape == (2,)
    wide = deconf.substitute(x, "lgssm", 4, inputs="controls", episode_starts=demos.episode_starts,
                             controls=np.c_[demos.actions, demos.actions], seed=0, check=False, max_iter=3)
    with pytest.raises(ValueError, match="width 2"):
        SubstituteObservation(make_env(env_id, drop_dims=hide), wide)


def _dense_loglik(th, x, u, starts, mask):
    """A textbook Kalman filter, one row at a time (numpy): the exact log-likelihood and filtered means."""
    A, C, d, r, Q, m0, V0, B, b = (np.asarray(v, dtype=np.float64) for v in th)
    ll, means = 0.0, []
    for t in range(len(x)):
        if starts[t]:
            m, P = m0.copy(), V0.copy()
        else:
            m, P = A @ means[-1][0] + B @ u[t - 1] + b, A @ means[-1][1] @ A.T + Q
        o = mask[t]
        if o.any():
            Co = C[o]
            S = Co @ P @ Co.T + np.diag(r[o])
            e = x[t, o] - Co @ m - d[o]
            ll += -0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(S)[1] + e @ np.linalg.solve(S, e))
            K = P @ Co.T @ np.linalg.inv(S)
            m, P = m + K @ e, P - K @ Co @ P
        means.append((m, P))
    return ll, np.array([mm for mm, _ in means])


@pytest.mark.parametrize("radius", [0.95, 1.05, 1.8])
def test_exact_when_the_transition_is_unstable(radius):
    """A fitted A may have eigenvalues beyond the unit circle (an unstable plant, or a drifting fit): the filter
    must stay exact there, on every route (an open-loop offset of the controls would grow like A^t). Against a
    textbook dense filter, ragged episodes, with and without a per-row mask."""
    rng = np.random.default_rng(3)
    k, p, q = 2, 3, 1
    lengths = [120, 37, 80]
    starts = np.concatenate([np.arange(n) == 0 for n in lengths])
    x, u = rng.normal(size=(len(starts), p)), rng.normal(size=(len(starts), q))
    m = LinearGaussianSSM(k, inputs="controls", max_iter=1, progress=False).fit(x, episode_starts=starts, controls=u)
    a = radius * np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    vals = (a, rng.normal(size=(p, k)), rng.normal(size=p), np.full(p, 0.3), 0.05 * np.eye(k), np.zeros(k),
            np.eye(k), rng.normal(size=(k, q)), 0.1 * np.ones(k))
    th = _Theta(*(torch.tensor(v, dtype=torch.float64) for v in vals))
    m._theta, m._sched, m._pattern_sched = th, _Schedule(th), None
    per_row = rng.random(x.shape) > 0.3
    per_row[np.arange(len(x)), rng.integers(0, p, len(x))] = True  # every row keeps an entry
    for mask in (np.ones_like(x, dtype=bool), per_row):
        ll, means = _dense_loglik(vals, x, u, starts, mask)
        kw = {"episode_starts": starts, "controls": u, "mask": None if mask.all() else mask}
        assert m.score_samples(x, **kw).sum() == pytest.approx(ll, rel=1e-9)
        np.testing.assert_allclose(m.posterior_mean(x, **kw), means, rtol=1e-8, atol=1e-8)
    f = m.filter(1)
    f.reset()
    first = np.stack([f.step(x[t][None], controls=u[t - 1][None] if t else np.zeros((1, q)))[0] for t in range(120)])
    np.testing.assert_allclose(first, m.posterior_mean(x, episode_starts=starts, controls=u)[:120], rtol=1e-8,
                               atol=1e-8)


def test_a_corrupt_saved_file_is_refused(data, tmp_path):
    """Files whose checksum is right (rewritten by deconf.io.write) but whose controls are not: NaN, missing, or a
    control width that is not an integer."""
    from deconf import io

    x, u, starts, _, n, _ = data
    sub = deconf.substitute(x[:T], "lgssm", 2, inputs="controls", controls=u[:T], check=False, max_iter=3)
    path = sub.save(tmp_path / "s.safetensors")
    for change, match in ((lambda t: t.update(controls=t["controls"].clone().fill_(float("nan"))), "finite"),
                          (lambda t: t.pop("controls"), "controls do not match"),
                          (lambda t: t.update({"model.n_controls_": torch.tensor([2.7])}), "integer")):
        tensors, meta = io.read(path)
        change(tensors)
        bad = io.write(tmp_path / "bad.safetensors", tensors, meta)
        with pytest.raises(ValueError, match=match):
            deconf.load(bad)
