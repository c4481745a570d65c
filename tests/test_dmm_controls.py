"""DeepMarkovModel(inputs="controls"): the action in the transition, z_t ~ p(. | z_{t-1}, u_{t-1}), and in the guide.

On data simulated from a known controlled linear-Gaussian model: the held-out one-step likelihood far above the
plain DMM's (which cannot know the controls) and not above the true model's; causality in the controls (z_t reads
u_{t-1}, never u_t); the online filter (alone and in the IL wrappers) against the batch filter; the check, the
substitution and the saved file with controls; clear errors; and a plain DMM whose numbers do not change.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deconf
from deconf.models import DeepMarkovModel, LinearGaussianSSM
from deconf.models.kalman import _Schedule, _Theta

K, P, Q, T, E, N_FIT = 2, 3, 2, 60, 24, 20
KW = dict(hidden=(16,), rnn_dim=16, window_len=30, max_steps=400, progress=False)


def _simulate(seed: int):
    """z_t = 0.9 z_{t-1} + 0.5 B u_{t-1} + w_t (sd 0.05), x_t = C z_t + e_t (sd 0.1), u_t ~ N(0, I) i.i.d."""
    rng = np.random.default_rng(seed)
    b, c = rng.normal(size=(K, Q)), rng.normal(size=(P, K))
    xs, us = [], []
    for _ in range(E):
        z, u, x = 0.3 * rng.normal(size=K), rng.normal(size=(T, Q)), np.zeros((T, P))
        for t in range(T):
            if t:
                z = 0.9 * z + 0.5 * b @ u[t - 1] + 0.05 * rng.normal(size=K)
            x[t] = c @ z + 0.1 * rng.normal(size=P)
        xs.append(x)
        us.append(u)
    starts = np.zeros(E * T, bool)
    starts[::T] = True
    return np.concatenate(xs), np.concatenate(us), starts, (b, c)


@pytest.fixture(scope="module")
def data():
    x, u, starts, params = _simulate(0)
    n = N_FIT * T
    fit = DeepMarkovModel(K, inputs="controls", **KW).fit(x[:n], episode_starts=starts[:n], controls=u[:n], seed=0)
    return x, u, starts, params, n, fit


def _true_loglik(params, x, u, starts, n):
    b, c = params
    m = LinearGaussianSSM(K, inputs="controls", max_iter=1, progress=False).fit(x[:n], episode_starts=starts[:n],
                                                                                controls=u[:n])
    vals = (0.9 * np.eye(K), c, np.zeros(P), np.full(P, 0.01), 0.0025 * np.eye(K), np.zeros(K), 0.09 * np.eye(K),
            0.5 * b, np.zeros(K))
    th = _Theta(*(torch.tensor(v, dtype=torch.float64) for v in vals))
    m._theta, m._sched, m._pattern_sched = th, _Schedule(th), None
    return m.score_samples(x[n:], episode_starts=starts[n:], controls=u[n:]).mean()


def test_the_controls_raise_the_heldout_likelihood(data):
    """Four held-out episodes of 60 rows: per row, the plain DMM is about 1.5 nats below the controlled one (the
    controls are i.i.d. noise, so nothing in x_{1:t-1} predicts their effect on x_t), and neither beats the true
    model (the particle-filter estimate is biased low, never high in expectation)."""
    x, u, starts, params, n, fit = data
    plain = DeepMarkovModel(K, **KW).fit(x[:n], episode_starts=starts[:n], seed=0)
    ll_fit = fit.score_samples(x[n:], episode_starts=starts[n:], controls=u[n:]).mean()
    ll_plain = plain.score_samples(x[n:], episode_starts=starts[n:]).mean()
    ll_true = _true_loglik(params, x, u, starts, n)
    assert ll_fit - ll_plain > 1.0, (ll_fit, ll_plain)
    assert ll_fit < ll_true + 0.05, (ll_fit, ll_true)
    assert fit.n_controls_ == Q and fit.net_.ctl.weight.shape == (K, Q)
    assert float(fit.net_.ctl.weight.abs().max()) > 0  # B left its zero start


def test_z_reads_the_previous_control_never_the_current_one(data):
    x, u, starts, _, n, fit = data
    kw = {"episode_starts": starts[n:]}
    z = fit.posterior_mean(x[n:], controls=u[n:], **kw)
    u2 = u[n:].copy()
    u2[20] += 3.0  # the control applied after row 20
    z2 = fit.posterior_mean(x[n:], controls=u2, **kw)
    assert np.array_equal(z[:21], z2[:21])
    assert np.abs(z2[21] - z[21]).max() > 1e-3
    u3 = u[n:].copy()
    u3[T - 1] = 1e6  # the last control of an episode drives nothing in it (the next episode starts afresh)
    assert np.array_equal(fit.posterior_mean(x[n:], controls=u3, **kw), z)


def test_online_filter_equals_the_batch_filter(data):
    x, u, starts, _, n, fit = data
    xe, ue = x[n : n + 2 * T].reshape(2, T, P), u[n : n + 2 * T].reshape(2, T, Q)
    z = fit.posterior_mean(x[n : n + 2 * T], episode_starts=starts[n : n + 2 * T], controls=u[n : n + 2 * T])
    z = z.reshape(2, T, K)
    f = fit.filter(2)
    online = np.stack([f.step(xe[:, t], controls=ue[:, t - 1] if t else np.full((2, Q), np.nan)) for t in range(T)], 1)
    np.testing.assert_allclose(online, z, atol=1e-5)  # (the first step's controls are not read, even NaN)
    f.reset()
    f.step(xe[:, 0], controls=np.zeros((2, Q)))
    half = f.step(xe[:, 1], np.array([True, False]), controls=ue[:, 0])  # env 1 waits
    np.testing.assert_allclose(half[0], z[0, 1], atol=1e-5)
    np.testing.assert_allclose(half[1], z[1, 0], atol=1e-5)
    f.reset(np.array([False, True]))
    both = f.step(np.stack([xe[0, 2], xe[1, 0]]), controls=np.stack([ue[0, 1], np.full(Q, np.nan)]))  # env 1 restarts: its controls are not read
    np.testing.assert_allclose(both, np.stack([z[0, 2], z[1, 0]]), atol=1e-5)


def test_substitution_check_and_file_with_controls(data, tmp_path):
    x, u, starts, _, n, _ = data
    kw = dict(episode_starts=starts[:n], seed=0, check_kwargs={"num_samples": 30}, **{**KW, "max_steps": 60})
    sub = deconf.substitute(x[:n], "dmm", K, inputs="controls", controls=u[:n], **kw)
    assert sub.model.uses_controls and 0 <= sub.check.pvalue <= 1
    again = deconf.load(sub.save(tmp_path / "s.safetensors"))
    assert np.array_equal(again.z, sub.z) and np.array_equal(again.controls, sub.controls)
    new = {"episode_starts": starts[n:], "controls": u[n:]}
    assert np.array_equal(again.transform(x[n:], **new), sub.transform(x[n:], **new))
    f, g = sub.model.filter(1), again.model.filter(1)
    assert np.array_equal(f.step(x[:1], controls=u[:1]), g.step(x[:1], controls=u[:1]))


def test_clear_errors_for_controls(data, tmp_path):
    from deconf import io

    x, u, starts, _, n, fit = data
    plain = DeepMarkovModel(K, **{**KW, "max_steps": 2}).fit(x[:n], episode_starts=starts[:n])
    ep = {"episode_starts": starts[:n]}
    cases = [
        (lambda: DeepMarkovModel(K, inputs="lagged").fit(x[:n], **ep), "None or 'controls'"),
        (lambda: DeepMarkovModel(K, inputs="controls").fit(x[:n], **ep), "transition takes controls"),
        (lambda: fit.posterior_mean(x[:n], **ep), "transition takes controls"),
        (lambda: fit.posterior_mean(x[:n], **ep, controls=u[:10]), r"shape \(1200, q\)"),
        (lambda: fit.posterior_mean(x[:n], **ep, controls=u[:n, :1]), "2 column"),
        (lambda: plain.posterior_mean(x[:n], **ep, controls=u[:n]), "DeepMarkovModel with inputs='controls'"),
        (lambda: fit.filter(2).step(x[:2]), "pass controls="),
        (lambda: fit.filter(2).step(x[:2], controls=u[:3]), r"shape \(2, 2\)"),
        (lambda: _second_step_nan(fit, x), "NaN or inf"),
        (lambda: plain.filter(1).step(x[:1], controls=u[:1]), "takes none"),
        (lambda: fit.model(num_rows=2, num_steps=5), "transition takes controls"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    path = deconf.save_model(fit, tmp_path / "m.safetensors")
    tensors, meta = io.read(path)
    names = [k for k in tensors if k.endswith("n_controls_")]
    assert len(names) == 1
    scale = next(k for k in tensors if k.endswith("net.u_scale"))
    for change, match in ((lambda t: t.update({names[0]: torch.tensor([2.7])}), "integer"),
                          (lambda t: t.update({names[0]: torch.tensor([10**9])}), "does not match"),
                          (lambda t: t.update({scale: -t[scale]}), "u_scale must be finite and positive"),
                          (lambda t: t.pop(names[0]), "n_controls_")):
        tensors, meta = io.read(path)
        change(tensors)
        with pytest.raises(ValueError, match=match):
            deconf.load(io.write(tmp_path / "bad.safetensors", tensors, meta))
    again = deconf.load(path)
    assert np.array_equal(again.posterior_mean(x[:T], controls=u[:T]), fit.posterior_mean(x[:T], controls=u[:T]))


def _second_step_nan(fit, x):
    f = fit.filter(1)
    f.step(x[:1], controls=np.zeros((1, Q)))
    return f.step(x[1:2], controls=np.full((1, Q), np.nan))


def test_sampling_from_the_model_takes_controls(data):
    *_, fit = data
    import pyro

    trace = pyro.poutine.trace(fit.model).get_trace(num_rows=3, num_steps=5, prev_controls=torch.zeros(3, 5, Q))
    assert trace.nodes["obs"]["value"].shape == (3, 5, P)
    trace = pyro.poutine.trace(fit.model).get_trace(prev_controls=torch.zeros(4, 7, Q))  # sizes from the controls
    assert trace.nodes["obs"]["value"].shape == (4, 7, P)
    with pytest.raises(ValueError, match=r"shape \(3, 5, 2\)"):
        fit.model(num_rows=3, num_steps=5, prev_controls=torch.zeros(3, 4, Q))


def test_a_constant_control_column_leaves_the_first_step_to_x():
    """An episode's first step has no previous control: the guide is given 0 in standardised units, so a control
    column that is constant (an unused actuator) or nearly so does not swamp the GRU's first input (a raw 0 was
    -mean / 1e-6 there); the online filter agrees with the batch filter."""
    x, u, starts, _ = _simulate(1)
    n = 4 * T
    for column in (np.ones(n), 5.0 + 0.01 * np.random.default_rng(0).normal(size=n)):
        uc = np.c_[u[:n, :1], column]
        m = DeepMarkovModel(K, inputs="controls", **{**KW, "max_steps": 40}).fit(x[:n], episode_starts=starts[:n],
                                                                                controls=uc, seed=0)
        kw = {"episode_starts": starts[:n], "controls": uc}
        z = m.posterior_mean(x[:n], **kw)
        shifted = x[:n].copy()
        shifted[0] += 3.0
        assert np.abs(m.posterior_mean(shifted, **kw)[0] - z[0]).max() > 1e-3  # z_1 reads x_1
        f = m.filter(1)
        online = np.concatenate([f.step(x[t][None], controls=uc[t - 1][None] if t else np.full((1, 2), np.nan))
                                 for t in range(T)])
        np.testing.assert_allclose(online, z[:T], atol=1e-4)


def test_the_il_wrappers_feed_the_actions_to_a_dmm(tmp_path, pendulum):
    """InvertedPendulum-v5 with its velocities hidden and a PD expert: z of a controls DMM filtered online in the
    env wrapper equals the batch filter of the same episode with its actions as controls."""
    demos = pendulum.demos(3, tmp_path, "test/pendulum-dmm-controls-v0", 100)
    sub = deconf.substitute(demos.states(pendulum.hide), "dmm", 2, inputs="controls",
                            episode_starts=demos.episode_starts, controls=demos.actions, seed=0, check=False,
                            **{**KW, "max_steps": 20})
    online, offline, _ = pendulum.replay(sub, 30)
    np.testing.assert_allclose(online, offline, rtol=1e-4, atol=1e-4)  # (float32 observations)
