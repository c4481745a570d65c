"""Vectorized evaluation: the right episodes, seeded per episode, independent of num_envs."""

from __future__ import annotations

import numpy as np
import pytest

from deconf.il.copycat import ENV_ID
from deconf.il.envs import make_env
from deconf.il.evaluate import EvalResult, evaluate


def _manual_return(policy, seed: int) -> tuple[float, int]:
    env = make_env(ENV_ID)
    obs, _ = env.reset(seed=seed)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, _ = env.step(policy.predict(obs[None])[0])
        total, steps = total + r, steps + 1
        if term or trunc:
            return total, steps


class SensorPolicy:
    """Proportional control on the noisy sensor: some episodes terminate early, so lengths differ."""

    def predict(self, obs):
        return -1.2 * np.asarray(obs)[..., 1:2]


@pytest.mark.parametrize("num_envs", [1, 3, 7])
def test_episodes_match_manual_rollouts(num_envs):
    pol = SensorPolicy()
    res = evaluate(pol, lambda: make_env(ENV_ID), 7, seed=40, num_envs=num_envs)
    manual = [_manual_return(pol, 40 + j) for j in range(7)]
    np.testing.assert_array_equal(res.seeds, 40 + np.arange(7))
    np.testing.assert_allclose(res.returns, [m[0] for m in manual])
    np.testing.assert_array_equal(res.lengths, [m[1] for m in manual])
    assert len(set(res.lengths.tolist())) > 1  # the test exercises unequal episode lengths


def test_interval():
    res = EvalResult.from_returns(np.array([1.0, 2.0, 3.0, 4.0]), np.ones(4), np.arange(4))
    assert res.mean == 2.5
    half = 3.182446305284263 * np.std([1, 2, 3, 4], ddof=1) / 2  # t_{0.975, 3}
    assert res.ci_low == pytest.approx(2.5 - half) and res.ci_high == pytest.approx(2.5 + half)
    one = EvalResult.from_returns(np.array([5.0]), np.ones(1), np.zeros(1))
    assert one.ci_low == one.ci_high == 5.0
