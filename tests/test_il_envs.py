"""Observation wrappers: spaces, values across reset/step/reset, composition, bad dims."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from deconf.il.envs import (
    DropObservationDims,
    PreviousActionObservation,
    SubstituteObservation,
    make_env,
    validate_dims,
)


class LinearSub:
    """Stand-in for deconf.Substitution: a fixed linear map (m, p) -> (m, k)."""

    def __init__(self, p: int, k: int = 2) -> None:
        self.latent_dim = k
        self.w = np.arange(p * k, dtype=np.float64).reshape(p, k) / (p * k)
        self.calls: list[np.ndarray] = []

    def transform(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        self.calls.append(x.copy())
        return x @ self.w + 1.0


@pytest.fixture
def hopper():
    env = gym.make("Hopper-v5")
    yield env
    env.close()


def test_drop_dims_space_and_values(hopper):
    env = DropObservationDims(hopper, (2, 3))
    assert env.observation_space.shape == (9,)
    assert env.kept_dims == (0, 1, 4, 5, 6, 7, 8, 9, 10)
    full, _ = hopper.unwrapped.reset(seed=3), None
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, np.delete(full[0], [2, 3]))
    assert env.observation_space.contains(obs)
    obs2, *_ = env.step(env.action_space.sample())
    assert obs2.shape == (9,)


@pytest.mark.parametrize("dims", [(11,), (-1,), (2, 2), tuple(range(11)), (1.5,)])
def test_drop_dims_rejects_bad_dims(hopper, dims):
    with pytest.raises(ValueError):
        DropObservationDims(hopper, dims)


def test_validate_dims_sorts():
    assert validate_dims([3, 2], 11) == (2, 3)
    assert validate_dims((), 11) == ()


def test_previous_action_zero_after_reset_and_updates(hopper):
    env = PreviousActionObservation(hopper)
    assert env.observation_space.shape == (14,)
    np.testing.assert_array_equal(env.observation_space.low[11:], hopper.action_space.low)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[11:], 0.0)
    a1 = np.array([0.5, -0.25, 0.1], dtype=np.float32)
    obs, *_ = env.step(a1)
    np.testing.assert_allclose(obs[11:], a1)
    a2 = np.array([3.0, -3.0, 0.0], dtype=np.float32)  # out of bounds: clipped like the actuator
    obs, *_ = env.step(a2)
    np.testing.assert_allclose(obs[11:], [1.0, -1.0, 0.0])
    assert env.observation_space.contains(obs)
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs[11:], 0.0)


def test_substitute_appends_exactly_transform(hopper):
    sub = LinearSub(10, k=2)
    env = SubstituteObservation(DropObservationDims(hopper, (2,)), sub)
    assert env.observation_space.shape == (12,)
    assert np.all(np.isinf(env.observation_space.high[10:]))
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        x = obs[:10]
        np.testing.assert_allclose(obs[10:], sub.transform(x[None])[0])
        obs, *_ = env.step(env.action_space.sample())
    assert all(c.shape == (1, 10) for c in sub.calls)


def test_make_env_composition_order():
    sub = LinearSub(10, k=2)
    env = make_env("Hopper-v5", drop_dims=(2,), prev_action=True, substitution=sub)
    assert env.observation_space.shape == (10 + 3 + 2,)
    obs, _ = env.reset(seed=5)
    raw, _ = gym.make("Hopper-v5").reset(seed=5)
    np.testing.assert_allclose(obs[:10], np.delete(raw, 2))
    np.testing.assert_array_equal(obs[10:13], 0.0)
    a = np.array([0.2, 0.3, -0.4], dtype=np.float32)
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs[10:13], a)
    # z is computed from the kept state only, never from the previous action
    np.testing.assert_allclose(obs[13:], sub.transform(obs[None, :10])[0])
    assert sub.calls[-1].shape == (1, 10)
    obs, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs[10:13], 0.0)
    assert env.observation_space.contains(obs.astype(env.observation_space.dtype))


def test_make_env_plain_is_unwrapped_hopper():
    env = make_env()
    assert env.observation_space.shape == (11,)


def test_vector_substitution_matches_per_env_wrapper():
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from deconf.il.envs import VectorSubstituteObservation, make_env

    class Lin:
        latent_dim = 2

        def transform(self, x):
            return np.asarray(x)[:, :2] * 3.0 - 1.0

    single = [make_env(drop_dims=(2,), prev_action=True, substitution=Lin()) for _ in range(3)]
    venv = VectorSubstituteObservation(
        SyncVectorEnv([lambda: make_env(drop_dims=(2,), prev_action=True)] * 3, autoreset_mode=AutoresetMode.DISABLED),
        Lin(), base_dims=range(10))
    assert venv.single_observation_space == single[0].observation_space
    obs, _ = venv.reset(seed=[1, 2, 3])
    ref = np.stack([e.reset(seed=s)[0] for e, s in zip(single, [1, 2, 3])])
    np.testing.assert_allclose(obs, ref)
    act = np.full((3, 3), 0.3, dtype=np.float32)
    for _ in range(5):
        obs, *_ = venv.step(act)
        ref = np.stack([e.step(a)[0] for e, a in zip(single, act)])
        np.testing.assert_allclose(obs, ref, rtol=1e-6)
    assert obs.shape == (3, 10 + 3 + 2)


def test_one_input_layout_builds_the_env_and_the_demonstration_inputs(copycat_demos):
    """The layout's env observes exactly the columns its demonstration rows hold, named and grouped by it."""
    from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS
    from deconf.il.input_layout import InputLayout

    p, a = copycat_demos.observations.shape[1], copycat_demos.actions.shape[1]
    layout = InputLayout(p, a, LEAK_DROP_DIMS, prev_action=True)
    rows = layout.inputs(copycat_demos)
    np.testing.assert_array_equal(rows, copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True))
    env = layout.make_env(ENV_ID)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (layout.width,) == rows.shape[1:] and len(layout.names) == layout.width
    np.testing.assert_array_equal(obs, rows[0])  # the first row is the reset observation of episode 0 (seed 0)
    assert [c for g in layout.groups for c in g] == list(range(layout.width)) and len(layout.groups) == 2
    assert layout.with_latent(LinearSub(layout.state_dim, 2)).groups[-1] == (layout.width, layout.width + 1)
    with pytest.raises(ValueError, match="prev_actions must have"):
        layout.assemble(rows[:, :layout.state_dim])
