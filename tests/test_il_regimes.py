"""Copycat regimes: action repeat, observation noise, regime envs and demonstrations (fast, short episodes)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from deconf.il.regimes import (
    HOPPER_STATE_STD,
    ActionRepeat,
    ObservationNoise,
    Regime,
    expert_returns,
    generate_regime_demonstrations,
    rollout_expert,
)


class LinearExpert:
    """A deterministic stand-in expert on the full state: a = tanh(obs @ W), records what it saw."""

    def __init__(self, p: int = 11, a: int = 3) -> None:
        self.w = np.random.default_rng(0).normal(size=(p, a)) * 0.3
        self.seen: list[np.ndarray] = []

    def predict(self, obs: np.ndarray) -> np.ndarray:
        self.seen.append(np.asarray(obs).copy())
        return np.tanh(np.asarray(obs) @ self.w)


def test_action_repeat_holds_and_reports_applied_action():
    env = ActionRepeat(gym.make("Hopper-v5", max_episode_steps=20), repeat=3)
    env.reset(seed=0)
    applied = []
    for t in range(7):
        assert env.decision_step == (t % 3 == 0)
        _, _, term, trunc, info = env.step(np.full(3, 0.1 * (t + 1)))
        applied.append(info["applied_action"])
    applied = np.asarray(applied)
    np.testing.assert_allclose(applied[:, 0], [0.1, 0.1, 0.1, 0.4, 0.4, 0.4, 0.7], rtol=1e-6)
    env.reset(seed=0)  # the counter restarts at reset
    _, _, _, _, info = env.step(np.full(3, 5.0))
    np.testing.assert_allclose(info["applied_action"], np.ones(3))  # clipped to the action space
    with pytest.raises(ValueError):
        ActionRepeat(gym.make("Hopper-v5"), 0)


def test_action_repeat_matches_frame_skip():
    """frame_skip 1 with the action held 4 steps is Hopper-v5's frame_skip 4 (same physics)."""
    fine = ActionRepeat(gym.make("Hopper-v5", frame_skip=1), 4)
    coarse = gym.make("Hopper-v5")
    o1, _ = fine.reset(seed=3)
    o4, _ = coarse.reset(seed=3)
    a = np.array([0.3, -0.2, 0.5])
    for _ in range(4):
        o1, *_ = fine.step(a)
    o4, *_ = coarse.step(a)
    np.testing.assert_allclose(o1, o4, atol=1e-8)


def test_observation_noise_seeded_and_clean_in_info():
    std = 0.1 * HOPPER_STATE_STD
    env = ObservationNoise(gym.make("Hopper-v5", max_episode_steps=10), std)
    o1, i1 = env.reset(seed=5)
    s1, *_, info1 = env.step(np.zeros(3))
    o2, i2 = env.reset(seed=5)
    s2, *_, info2 = env.step(np.zeros(3))
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(i1["clean_observation"], i2["clean_observation"])
    assert not np.allclose(o1, i1["clean_observation"])
    o3, _ = env.reset(seed=6)
    assert not np.allclose(o3 - env.unwrapped._get_obs(), o1 - i1["clean_observation"])
    noise = np.asarray([env.step(np.zeros(3))[0] - env.unwrapped._get_obs() for _ in range(5)])
    assert np.all(np.abs(noise) < 6 * std)
    with pytest.raises(ValueError):
        ObservationNoise(gym.make("Hopper-v5"), -1.0)


def test_regime_envs_shapes():
    r = Regime(repeat=2, noise=0.1, drop_dims=(2,), max_episode_steps=5)
    assert r.make_env().observation_space.shape == (10,)
    assert r.make_env(prev_action=True).observation_space.shape == (13,)
    assert r.make_env(prev_action=True, drop_dims=()).observation_space.shape == (14,)
    assert r.oracle().make_env().observation_space.shape == (11,)
    assert r.oracle().noise == 0 and r.oracle().repeat == 2
    np.testing.assert_allclose(r.noise_std, 0.1 * HOPPER_STATE_STD)
    env = Regime(frame_skip=2, max_episode_steps=5).make_env()
    assert env.unwrapped.frame_skip == 2 and env.spec.max_episode_steps == 5
    with pytest.raises(ValueError):
        Regime(repeat=0)


def test_regime_demonstrations_repeat_and_prev_action_columns():
    r = Regime(repeat=3, max_episode_steps=12)
    expert = LinearExpert()
    d = generate_regime_demonstrations(expert, r, 2, seed=4)
    assert d.n_episodes == 2 and len(d) <= 24 and d.observations.shape[1] == 11
    np.testing.assert_array_equal(d.episode_seeds, [4, 5])
    same = np.all(d.actions == d.prev_actions, axis=1)
    t = np.concatenate([np.arange(np.sum(d.episode_ids == e)) for e in range(2)])
    # held rows repeat the previous action exactly; decision rows (t % 3 == 0) are the expert's new action
    assert np.all(same[t % 3 != 0])
    assert not np.any(same[t % 3 == 0])
    assert d.inputs(prev_action=True).shape == (len(d), 14)
    # same seeds, same data
    d2 = generate_regime_demonstrations(LinearExpert(), r, 2, seed=4)
    np.testing.assert_array_equal(d.observations, d2.observations)


def test_regime_demonstrations_noise_expert_sees_clean_state():
    r = Regime(noise=0.2, drop_dims=(2,), max_episode_steps=8)
    expert = LinearExpert()
    ep = rollout_expert(expert, r, seed=1)
    np.testing.assert_allclose(np.concatenate(expert.seen), ep["clean_observations"])
    assert not np.allclose(ep["observations"], ep["clean_observations"])
    d = generate_regime_demonstrations(LinearExpert(), r, 1, seed=1)
    c = generate_regime_demonstrations(LinearExpert(), r, 1, seed=1, clean=True)
    np.testing.assert_allclose(d.observations, ep["observations"])
    np.testing.assert_allclose(c.observations, ep["clean_observations"])
    assert d.dropped_dims == (2,) and c.dropped_dims == ()
    assert d.inputs().shape == (len(d), 10)
    # the learner env at the same reset seed observes the same noisy first state
    o, _ = r.make_env(drop_dims=()).reset(seed=1)
    np.testing.assert_allclose(o, ep["observations"][0])
    assert expert_returns(LinearExpert(), r, 2, seed=0).shape == (2,)


def test_learner_repeat_prev_action_is_the_applied_one():
    r = Regime(repeat=2, learner_repeat=True, max_episode_steps=10)
    env = r.make_env(prev_action=True)
    env.reset(seed=0)
    o1, *_ = env.step(np.full(3, 0.5))   # decision step: applied
    o2, *_ = env.step(np.full(3, -0.5))  # held step: ignored, the previous action stays 0.5
    o3, *_ = env.step(np.full(3, -0.5))  # decision step
    np.testing.assert_allclose(o1[-3:], 0.5)
    np.testing.assert_allclose(o2[-3:], 0.5)
    np.testing.assert_allclose(o3[-3:], -0.5)
    # without learner_repeat every action is applied and appended
    env = Regime(repeat=2, max_episode_steps=10).make_env(prev_action=True)
    env.reset(seed=0)
    env.step(np.full(3, 0.5))
    o2, *_ = env.step(np.full(3, -0.5))
    np.testing.assert_allclose(o2[-3:], -0.5)


def test_presets_and_default_demo_count():
    from deconf.il.regimes import COPYCAT, FEW_DEMOS

    assert FEW_DEMOS.n_demos == 2 and FEW_DEMOS.repeat == 1 and FEW_DEMOS.frame_skip == 4 and FEW_DEMOS.noise == 0
    assert COPYCAT.frame_skip == 1 and COPYCAT.repeat == 4 and COPYCAT.max_episode_steps == 4000
    d = generate_regime_demonstrations(LinearExpert(), Regime(n_demos=2, max_episode_steps=5))
    assert d.n_episodes == 2
