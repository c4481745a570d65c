"""Controls (random projection, history stack) and the online filtering of sequential substitutions in the wrappers."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from deconf.il.controls import HistoryStack, RandomProjection
from deconf.il.envs import SubstituteObservation, VectorSubstituteObservation, make_env


def test_history_stack_offline_lags_and_padding():
    x = np.arange(14, dtype=float).reshape(7, 2)
    starts = np.array([1, 0, 0, 0, 1, 0, 0], bool)
    z = HistoryStack(2, lags=(1, 2)).transform(x, episode_starts=starts)
    # episode 1 rows 0..3, episode 2 rows 4..6; before a start the first row repeats
    expect_lag1 = x[[0, 0, 1, 2, 4, 4, 5]]
    expect_lag2 = x[[0, 0, 0, 1, 4, 4, 4]]
    np.testing.assert_array_equal(z, np.c_[expect_lag1, expect_lag2])
    np.testing.assert_array_equal(z, HistoryStack(2, lags=(1, 2)).transform([x[:4], x[4:]]))


def test_history_stack_bad_input():
    with pytest.raises(ValueError, match="lags"):
        HistoryStack(3, lags=(0, 1))
    with pytest.raises(ValueError, match="shape"):
        HistoryStack(3).transform(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="length 1"):
        HistoryStack(2).transform(np.zeros((3, 2)), episode_starts=[1, 0, 1])


def test_history_filter_matches_offline_with_masked_steps():
    rng = np.random.default_rng(0)
    stack = HistoryStack(3, lags=(1, 3, 4))
    lengths = [(6, 3), (2, 7)]  # two envs, two episodes each, of different lengths
    episodes = [[rng.normal(size=(t, 3)) for t in env] for env in lengths]
    f = stack.filter(2)
    got: list[list[list[np.ndarray]]] = [[[] for _ in env] for env in lengths]
    pos = [[0, 0], [0, 0]]  # (episode, t) per env
    while any(pos[i][0] < 2 for i in range(2)):
        active = np.array([pos[i][0] < 2 for i in range(2)])
        x = np.stack([episodes[i][pos[i][0]][pos[i][1]] if active[i] else np.zeros(3) for i in range(2)])
        z = f.step(x, active)
        done = np.zeros(2, bool)
        for i in np.flatnonzero(active):
            e, t = pos[i]
            got[i][e].append(z[i])
            pos[i] = [e, t + 1] if t + 1 < lengths[i][e] else [e + 1, 0]
            done[i] = t + 1 == lengths[i][e]
        f.reset(done)
    for i in range(2):
        for e in range(2):
            np.testing.assert_array_equal(np.stack(got[i][e]), stack.transform(episodes[i][e]))


def test_random_projection_is_seeded():
    x = np.random.default_rng(0).normal(size=(50, 4))
    rp = RandomProjection(x, 2, seed=0)
    np.testing.assert_array_equal(rp.transform(x), RandomProjection(x, 2, seed=0).transform(x))
    assert not np.allclose(rp.transform(x), RandomProjection(x, 2, seed=1).transform(x))


def _lgssm_substitution():
    import deconf

    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(200, 10)), 0) * 0.1
    return deconf.substitute(x, "lgssm", 2, episode_starts=np.arange(200) % 50 == 0, check=False, seed=0, max_iter=5)


@pytest.mark.parametrize("make_sub", [lambda: HistoryStack(10, lags=(1, 2, 5)), _lgssm_substitution],
                         ids=["history", "lgssm"])
def test_vector_wrapper_filters_per_episode_with_partial_resets(make_sub):
    """z_t in a vector env equals the offline transform of each sub-env episode, across partial resets."""
    stack = make_sub()
    envs = VectorSubstituteObservation(
        SyncVectorEnv([lambda: make_env(drop_dims=(2,)) for _ in range(3)], autoreset_mode=AutoresetMode.DISABLED),
        stack,
    )
    rng = np.random.default_rng(1)
    obs, _ = envs.reset(seed=[0, 1, 2])
    eps: list[list[list[np.ndarray]]] = [[[row]] for row in obs]
    for step in range(40):
        obs, _, term, trunc, _ = envs.step(rng.uniform(-0.3, 0.3, size=(3, 3)))
        for i in range(3):
            eps[i][-1].append(obs[i])
        mask = term | trunc | np.array([False, step in (9, 23), step == 23])  # finished, or reset mid-run
        if mask.any():
            before = obs.copy()
            obs, _ = envs.reset(seed=[None, 10 + step, 20 + step], options={"reset_mask": mask})
            np.testing.assert_array_equal(obs[~mask], before[~mask])  # untouched envs keep x and z
            for i in np.flatnonzero(mask):
                eps[i].append([obs[i]])
    envs.close()
    for env_eps in eps:
        for ep in env_eps:
            ep = np.stack(ep)
            np.testing.assert_allclose(ep[:, 10:], stack.transform(ep[:, :10].astype(np.float64)), rtol=1e-5, atol=1e-5)


def test_single_env_wrapper_resets_the_filter():
    stack = HistoryStack(10, lags=(1,))
    env = SubstituteObservation(make_env(drop_dims=(2,)), stack)
    first, _ = env.reset(seed=0)
    np.testing.assert_allclose(first[10:], first[:10], rtol=1e-6)  # padding: x_1 repeated
    obs, *_ = env.step(np.zeros(3))
    np.testing.assert_allclose(obs[10:], first[:10], rtol=1e-6)  # lag 1 = previous x
    again, _ = env.reset(seed=0)
    np.testing.assert_array_equal(again, first)


def test_physics_control_is_the_integral_online_and_offline():
    from deconf.il.controls import PhysicsControl
    from deconf.il.envs import make_env

    ctrl = PhysicsControl("hopper", (1,))
    assert ctrl.sequential and ctrl.latent_dim == 1 and ctrl.columns == (6,)  # obs 7 of the kept 10 columns
    env = make_env("Hopper-v5", drop_dims=(1,))
    rows, truth = [], []
    obs, _ = env.reset(seed=0)
    for t in range(40):
        rows.append(obs)
        truth.append(env.unwrapped._get_obs()[1])
        obs, *_ = env.step(0.3 * np.sin(0.2 * t + np.arange(3)))
    x = np.asarray(rows)
    starts = np.zeros(len(x), bool)
    starts[[0, 20]] = True
    z = ctrl.transform(x, episode_starts=starts)
    f = ctrl.filter(1)
    online = []
    for i, row in enumerate(x):
        if starts[i]:
            f.reset()
        online.append(f.step(row[None])[0])
    np.testing.assert_allclose(np.asarray(online), z)
    assert z[0, 0] == 0 and z[20, 0] == 0
    # the integral tracks the hidden torso angle's change within the first episode
    dtruth = np.asarray(truth[:20]) - truth[0]
    assert np.max(np.abs(z[:20, 0] - dtruth)) < 0.05 * max(np.ptp(dtruth), 1e-3) + 1e-3
    with pytest.raises(ValueError, match="has no velocity column"):
        PhysicsControl("hopper", (6,))
