"""Arguments of the IL layer (issue 25), the functions a later audit found still accepting values they cannot use:
the physics control, ``wrap_input``, ``group_masks``, ``actor_from_sb3`` and the copycat expert. Each row below is
one value a function used to accept silently (or crash on with a plain Python error); now it is one clear error
naming the argument.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from deconf.il.bc import group_masks
from deconf.il.copycat import ENV_ID, CopycatExpert
from deconf.il.toys import actuator_leak_expert
from deconf.il.envs import wrap_input
from deconf.il.expert import actor_from_sb3
from deconf.il.physics_control import VelocityIntegralFilter, velocity_integral

X = np.random.default_rng(0).normal(size=(6, 3))
STARTS = np.array([True, False, False, True, False, False])


def _with(a: np.ndarray, value: float) -> np.ndarray:
    a = a.copy()
    a[2, 1] = value
    return a


def _step(x, env_mask=None, columns=(1,), num_envs=2):
    return VelocityIntegralFilter(columns, num_envs).step(x, env_mask)


def _copycat() -> gym.Env:
    return gym.make(ENV_ID)


#: (name, call, expected error, fragment of its message)
BAD = [
    # velocity_integral: columns, x, dt
    ("velocity_integral columns 1.5", lambda: velocity_integral(X, [1.5]), TypeError, "columns must hold integers"),
    ("velocity_integral columns repeated", lambda: velocity_integral(X, [1, 1]), ValueError, "columns repeats [1]"),
    ("velocity_integral columns bool", lambda: velocity_integral(X, [True]), TypeError, "columns must hold integers"),
    ("velocity_integral columns text", lambda: velocity_integral(X, "1"), TypeError,
     "columns must be a sequence of integers"),
    ("velocity_integral columns empty", lambda: velocity_integral(X, []), ValueError, "columns is empty"),
    ("velocity_integral columns -1", lambda: velocity_integral(X, [-1]), ValueError,
     "columns: -1 is out of range for 3 columns of x"),
    ("velocity_integral x NaN", lambda: velocity_integral(_with(X, np.nan), [1]), ValueError,
     "x contains NaN or inf in 1 row(s) (the first is row 2)"),
    ("velocity_integral x inf", lambda: velocity_integral(_with(X, np.inf), [0]), ValueError, "x contains NaN or inf"),
    ("velocity_integral x 1-d", lambda: velocity_integral(X[:, 0], [0]), ValueError, "x must have shape (n, d)"),
    ("velocity_integral x text", lambda: velocity_integral(X.astype(str), [0]), TypeError,
     "x must hold real numbers"),
    ("velocity_integral dt nan", lambda: velocity_integral(X, [1], dt=float("nan")), ValueError, "dt must be finite"),
    ("velocity_integral dt -1", lambda: velocity_integral(X, [1], dt=-1), ValueError, "dt must be > 0"),
    ("velocity_integral dt 0", lambda: velocity_integral(X, [1], dt=0.0), ValueError, "dt must be > 0"),
    ("velocity_integral dt text", lambda: velocity_integral(X, [1], dt="0.008"), TypeError, "dt must be a number"),
    # VelocityIntegralFilter: columns, num_envs, dt, and step's x
    ("filter columns -1", lambda: VelocityIntegralFilter([-1]), ValueError, "columns: -1 is negative"),
    ("filter columns 1.5", lambda: VelocityIntegralFilter([1.5]), TypeError, "columns must hold integers"),
    ("filter columns repeated", lambda: VelocityIntegralFilter([2, 2]), ValueError, "columns repeats [2]"),
    ("filter columns int", lambda: VelocityIntegralFilter(2), TypeError, "columns must be a sequence of integers"),
    ("filter num_envs 1.5", lambda: VelocityIntegralFilter([0], 1.5), TypeError, "num_envs must be an integer"),
    ("filter dt -1", lambda: VelocityIntegralFilter([0], dt=-1), ValueError, "dt must be > 0"),
    ("filter dt nan", lambda: VelocityIntegralFilter([0], dt=float("nan")), ValueError, "dt must be finite"),
    ("filter step x 1-d", lambda: _step(np.zeros(3), num_envs=1), ValueError, "x must have shape (1, p)"),
    ("filter step x text", lambda: _step(np.zeros((2, 3)).astype(str)), TypeError, "x must hold real numbers"),
    ("filter step x narrow", lambda: _step(np.zeros((2, 1))), ValueError, "the integrated columns [1] among them"),
    ("filter step x NaN", lambda: _step(_with(np.zeros((3, 3)), np.nan), num_envs=3), ValueError,
     "x contains NaN or inf in the row(s) of env(s) [2], which this step advances"),
    # wrap_input: env, prev_action
    ("wrap_input prev_action yes", lambda: wrap_input(_copycat(), prev_action="yes"), TypeError,
     "prev_action must be True or False"),
    ("wrap_input prev_action 1", lambda: wrap_input(_copycat(), prev_action=1), TypeError,
     "prev_action must be True or False"),
    ("wrap_input env 3", lambda: wrap_input(3), TypeError, "env must be a gymnasium.Env"),
    ("wrap_input env 3 hidden", lambda: wrap_input(3, (0,)), TypeError, "env must be a gymnasium.Env"),
    # group_masks: group_mask, groups, d
    ("group_masks 5 entries for 2 groups", lambda: group_masks(np.ones(5), ((0,), (1,)), 2), ValueError,
     "group_mask must have one entry per group on its last axis (2 groups); got shape (5,)"),
    ("group_masks rows of 3 for 2 groups", lambda: group_masks(np.ones((4, 3)), ((0,), (1,)), 2), ValueError,
     "group_mask must have one entry per group"),
    ("group_masks groups miss a column", lambda: group_masks(np.ones(2), ((0,), (1,)), 3), ValueError,
     "groups must partition the 3 input columns"),
    ("group_masks d 2.5", lambda: group_masks(np.ones(2), ((0,), (1,)), 2.5), TypeError, "d must be an integer"),
    ("group_masks text", lambda: group_masks(np.array(["1", "0"]), ((0,), (1,)), 2), TypeError,
     "group_mask must hold real numbers"),
    # actor_from_sb3: sac_model
    ("actor_from_sb3 int", lambda: actor_from_sb3(3), TypeError, "sac_model must be a stable-baselines3 SAC or TQC"),
    ("actor_from_sb3 env", lambda: actor_from_sb3(_copycat()), TypeError, "sac_model must be a stable-baselines3"),
    # CopycatExpert.predict: obs
    ("CopycatExpert obs 5 columns", lambda: CopycatExpert().predict(np.zeros((3, 5))), ValueError,
     "of shape (n, 2) or (2,) (the true state s_t in column 0); got shape (3, 5)"),
    ("CopycatExpert obs_dim 0", lambda: CopycatExpert(obs_dim=0), ValueError, "obs_dim"),
    ("actuator-leak expert on copycat obs", lambda: actuator_leak_expert().predict(np.zeros((3, 2))), ValueError,
     "of shape (n, 3) or (3,)"),
    ("CopycatExpert obs 1 column", lambda: CopycatExpert().predict(np.zeros((3, 1))), ValueError,
     "obs must be full observations"),
    ("CopycatExpert obs 3-vector", lambda: CopycatExpert().predict(np.zeros(3)), ValueError,
     "got shape (3,)"),
    ("CopycatExpert obs text", lambda: CopycatExpert().predict(np.zeros((2, 2)).astype(str)), TypeError,
     "obs must hold real numbers"),
]


@pytest.mark.parametrize("call,exc,fragment", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_value_these_il_functions_cannot_use_is_one_clear_error(call, exc, fragment):
    with pytest.raises(exc) as info:
        call()
    assert fragment in str(info.value), str(info.value)


def test_good_arguments_of_every_kind_are_still_accepted():
    """numpy integers and booleans, lists, tensors and arrays: the checks refuse only what cannot be used."""
    ref = velocity_integral(X, [2, 0], episode_starts=STARTS, dt=0.01)
    np.testing.assert_allclose(velocity_integral(X.tolist(), np.array([2, 0]), episode_starts=STARTS,
                                                 dt=np.float32(0.01)), ref, rtol=1e-6)
    np.testing.assert_array_equal(velocity_integral(torch.as_tensor(X), (np.int64(2), 0), episode_starts=STARTS,
                                                    dt=0.01), ref)
    np.testing.assert_array_equal(ref[[0, 3]], 0.0)
    # the filter gives the same numbers row by row; a NaN row of an env it does not advance is not read
    f = VelocityIntegralFilter(np.array([2, 0]), np.int64(2), dt=0.01)
    rows = np.stack([X[:3], X[3:]], axis=1)  # (3 steps, 2 envs, 3)
    for t in range(3):
        np.testing.assert_allclose(f.step(rows[t]), np.stack([ref[t], ref[3 + t]]))
    before = f.step(X[:2]).copy()
    after = f.step(np.array([[np.nan] * 3, X[2]]), np.array([False, True]))
    np.testing.assert_array_equal(after[0], before[0])
    # wrap_input: hidden as a numpy array (of more than one dim), numpy booleans
    hopper = wrap_input(gym.make("Hopper-v5"), np.array([2, 3]), np.bool_(True))
    assert hopper.observation_space.shape == (9 + 3,)
    assert wrap_input(_copycat(), (), False).observation_space.shape == (2,)
    # group_masks on a batch of masks, torch too
    groups = ((0, 2), (1,))
    np.testing.assert_array_equal(group_masks(np.array([[1, 0], [0, 1]]), groups, np.int64(3)),
                                  [[1, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(group_masks(torch.tensor([1.0, 0.0]), [[0, 2], [1]], 3), [1.0, 0.0, 1.0])
    # the copycat expert on one observation and on a batch
    np.testing.assert_allclose(CopycatExpert(2.0).predict([0.1, 0.3]), [-0.2])
    assert CopycatExpert().predict(np.zeros((0, 2))).shape == (0, 1)


def test_actor_from_sb3_copies_a_sac_actor():
    from stable_baselines3 import SAC

    env = gym.make("Hopper-v5")  # actions in [-1, 1]: SB3's predict returns the actor's tanh output unscaled
    model = SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[8]), device="cpu", seed=0)
    actor = actor_from_sb3(model)
    assert (actor.obs_dim, actor.act_dim, actor.hidden) == (11, 3, (8,))
    obs = np.random.default_rng(1).normal(size=(4, 11)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(np.asarray(actor.predict(obs)).reshape(expected.shape), expected, atol=1e-5)
    env.close()
