"""DeepMarkovModel: recovery on a known nonlinear state-space model, whole-episode fits, hyperparameters, the warm-up
(the shared contract, causality and the online filter included: tests/test_models_contract.py).

The recovery test simulates a 2-D latent with a nonlinear (squashed rotation) transition and a tanh-MLP
emission, and compares the DMM's held-out one-step predictive log-density with the true model's, computed by a
bootstrap particle filter with 4000 particles (error well below 0.01 nats/row at this size).
"""

from __future__ import annotations

import numpy as np
import pyro
import pytest
import torch
from scipy.special import logsumexp

from deconf.models import PPCA, DeepMarkovModel

P, K = 6, 2
TRANS_STD, EMIT_STD = 0.2, 0.1


def _params(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"A": rng.normal(size=(K, 8)), "a": 0.3 * rng.normal(size=8), "B": rng.normal(size=(8, P)) / np.sqrt(8)}


def _transition(z: np.ndarray) -> np.ndarray:
    c, s = np.cos(0.5), np.sin(0.5)
    return 1.5 * np.tanh(z @ np.array([[c, s], [-s, c]]) * 1.1)


def _emit(z: np.ndarray, prm: dict) -> np.ndarray:
    return np.tanh(z @ prm["A"] + prm["a"]) @ prm["B"]


def simulate(n_episodes: int, length: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    prm, rng = _params(), np.random.default_rng(seed)
    xs, zs = [], []
    for _ in range(n_episodes):
        z = np.empty((length, K))
        z[0] = rng.normal(size=K)
        for t in range(1, length):
            z[t] = _transition(z[t - 1]) + TRANS_STD * rng.normal(size=K)
        xs.append(_emit(z, prm) + EMIT_STD * rng.normal(size=(length, P)))
        zs.append(z)
    return xs, zs


def true_one_step_loglik(xs: list[np.ndarray], num_particles: int = 4000, seed: int = 0) -> np.ndarray:
    """log p(x_t | x_{1:t-1}) of the true model per row, by a bootstrap particle filter (multinomial resampling)."""
    prm, rng = _params(), np.random.default_rng(seed)
    out = []
    for x in xs:
        z = rng.normal(size=(num_particles, K))
        for t in range(len(x)):
            if t > 0:
                z = _transition(z) + TRANS_STD * rng.normal(size=z.shape)
            r = (x[t] - _emit(z, prm)) / EMIT_STD
            logw = -0.5 * (r**2).sum(1) - P * (np.log(EMIT_STD) + 0.5 * np.log(2 * np.pi))
            out.append(logsumexp(logw) - np.log(num_particles))
            w = np.exp(logw - logw.max())
            z = z[rng.choice(num_particles, num_particles, p=w / w.sum())]
    return np.array(out)


def stack(xs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate(xs), np.concatenate([np.arange(len(x)) == 0 for x in xs])


def small(**kw) -> DeepMarkovModel:
    args = {"hidden": (16,), "rnn_dim": 16, "window_len": 10, "batch_size": 8, "max_steps": 30, "progress": False}
    return DeepMarkovModel(K, **{**args, **kw})


@pytest.fixture(scope="module")
def episodes():
    return simulate(48, 40, seed=0)[0]


@pytest.fixture(scope="module")
def fitted(episodes):
    return DeepMarkovModel(K, max_steps=600, progress=False).fit(episodes[:40], seed=0)


def test_recovers_nonlinear_state_space_model(fitted, episodes):
    test = episodes[40:]
    x, starts = stack(test)
    truth = true_one_step_loglik(test).mean()
    ours = fitted.score(x, episode_starts=starts)
    assert ours > truth - 0.4, (ours, truth)  # within 0.4 nats/row (0.07 per entry) of the truth (observed 0.29)
    assert ours > PPCA(K).fit(np.concatenate(episodes[:40])).score(x) + 1.0  # a static model cannot predict


def test_smoothed_mean_is_the_filtered_mean(fitted, episodes):
    """The guide is a filter: smoothed_mean is posterior_mean on every row (causality, the online filter, saving and
    seeds are checked by tests/test_models_contract.py)."""
    x, starts = stack(episodes[40:42])
    np.testing.assert_array_equal(fitted.smoothed_mean(x, episode_starts=starts), fitted.posterior_mean(x, episode_starts=starts))


def test_whole_episode_fit_and_pyro_sites_on_padded_batches(episodes):
    xs = [episodes[0][:25], episodes[1][:13]]  # unequal lengths (padding), one mask, no windows
    x, starts = stack(xs)
    mask = np.random.default_rng(0).random(x.shape) > 0.2
    mask[:, 0] = True
    m = small(window_len=None).fit(x, episode_starts=starts, mask=mask, seed=0)
    assert np.isfinite(m.score_samples(x, episode_starts=starts, mask=mask)).all()
    out = pyro.infer.Predictive(m.model, guide=m.guide, num_samples=2)(num_rows=3, num_steps=5)
    assert out["z"].shape == (2, 3, 5, K) and out["obs"].shape == (2, 3, 5, P)
    tr = pyro.poutine.trace(m.guide).get_trace(torch.as_tensor(np.stack([xs[0][:13], xs[1]]), dtype=torch.float32))
    assert tr.nodes["z"]["value"].shape == (2, 13, K)


def test_bad_input(fitted, episodes):
    x, starts = stack(episodes[:3])
    with pytest.raises(ValueError, match="episode_starts"):
        fitted.posterior_mean(x, episode_starts=starts[:-1])
    bad = starts.copy()
    bad[-1] = True  # the last row alone: a length-1 episode
    with pytest.raises(ValueError, match="length 1"):
        small().fit(x, episode_starts=bad)
    xn = x.copy()
    xn[5, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        small().fit(xn, episode_starts=starts)
    with pytest.raises(ValueError, match="NaN"):
        fitted.filter(1).step(xn[5:6])
    # hyperparameters are validated by fit (scikit-learn's rule: the constructor only stores them)
    with pytest.raises(ValueError, match="window_len"):
        DeepMarkovModel(2, window_len=1).fit(x, episode_starts=starts)
    with pytest.raises(ValueError, match="overshoot"):
        DeepMarkovModel(2, overshoot=-1).fit(x, episode_starts=starts)
    with pytest.raises(ValueError, match="warmup"):
        DeepMarkovModel(2, warmup=1.5).fit(x, episode_starts=starts)


def test_warmup_is_only_a_schedule(episodes):
    """The overshooting term acts during the warm-up only; the fitted model and its ELBO are the plain ones."""
    x, starts = stack(episodes[:12])
    m = small(overshoot=3, warmup=1 / 3).fit(x, episode_starts=starts, seed=0)
    assert m.warmup_steps_ == 10 and len(m.losses_) == m.n_iter_ == 30
    plain = small(overshoot=0).fit(x, episode_starts=starts, seed=0)
    assert plain.warmup_steps_ == 0 and len(plain.losses_) == 30
    xt = torch.as_tensor(np.stack(episodes[:2]), dtype=torch.float32)
    tr = pyro.poutine.trace(m.model).get_trace(xt)
    assert "overshoot" not in tr.nodes  # the fitted model has no auxiliary factor
    z = tr.nodes["z"]["value"]
    assert m.net_.overshoot(z, xt, None, 3).shape == (2,)
