"""Hopper-v5: bundled expert, demonstrations (generate / cache / load), BC and evaluation smoke runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deconf.il.demonstrations as demonstrations
from deconf.il.bc import train_bc
from deconf.il.demonstrations import Demonstrations, generate_demonstrations, load_demonstrations
from deconf.il.envs import make_env
from deconf.il.evaluate import evaluate
from deconf.il.expert import EXPERT_PATH, load_expert
from deconf.il.mask_intervention import MaskInterventionConfig, mask_intervention

STEPS = 40  # short episodes for the smoke tests


class LinearSub:
    latent_dim = 2

    def __init__(self, p: int) -> None:
        self.w = np.linspace(-1, 1, 2 * p).reshape(p, 2)

    def transform(self, x):
        return np.asarray(x) @ self.w


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("minari")


@pytest.fixture(scope="module")
def demos(hopper_actor, root) -> Demonstrations:
    return generate_demonstrations(hopper_actor, 2, seed=3, root=root, max_episode_steps=STEPS, progress=False)


@pytest.mark.skipif(not EXPERT_PATH.exists(), reason=f"expert weights not shipped yet ({EXPERT_PATH} missing)")
def test_bundled_expert_hops():
    torch.set_num_threads(1)
    res = evaluate(load_expert(), make_env, 3, seed=123)
    assert res.mean > 2500, res


def test_demonstrations_shapes_and_seeds(demos, hopper_actor):
    n = len(demos)
    assert demos.observations.shape == (n, 11) and demos.actions.shape == (n, 3) and demos.rewards.shape == (n,)
    assert demos.n_episodes == 2 and demos.episode_seeds.tolist() == [3, 4]
    assert n <= 2 * STEPS and demos.episode_starts.sum() == 2
    np.testing.assert_array_equal(demos.prev_actions[demos.episode_starts], 0.0)
    first = demos.episode_starts.argmax() + 1
    np.testing.assert_array_equal(demos.prev_actions[first], demos.actions[first - 1])
    env = make_env()
    obs0, _ = env.reset(seed=3)
    np.testing.assert_allclose(demos.observations[0], obs0)
    np.testing.assert_allclose(demos.actions[0], hopper_actor.predict(obs0[None])[0], rtol=1e-6)


def test_demonstrations_are_cached_and_reload(demos, hopper_actor, root, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("regenerated instead of loading the cache")

    monkeypatch.setattr(demonstrations, "_rollout", boom)
    again = generate_demonstrations(hopper_actor, 2, seed=3, root=root, max_episode_steps=STEPS, progress=False)
    cid = demonstrations.cached_dataset_id("deconf/hopper-expert-v0", n_episodes=2, seed=3, policy=hopper_actor,
                                           max_episode_steps=STEPS)
    by_path = load_demonstrations(root / cid)
    by_id = load_demonstrations(cid, root=root)
    for other in (again, by_path, by_id):
        for field in ("observations", "actions", "rewards", "episode_ids", "episode_seeds"):
            np.testing.assert_array_equal(getattr(other, field), getattr(demos, field))
    with pytest.raises(AssertionError, match="regenerated"):  # another seed is another dataset
        generate_demonstrations(hopper_actor, 2, seed=4, root=root, max_episode_steps=STEPS, progress=False)
    with pytest.raises(FileNotFoundError):
        load_demonstrations("deconf/nothing-here-v0", root=root)


def test_inputs_match_the_online_wrappers(demos):
    """Replaying the expert's actions through make_env reproduces Demonstrations.inputs row for row."""
    sub = LinearSub(10)
    offline = demos.inputs((2,), prev_action=True, substitution=sub)
    assert offline.shape == (len(demos), 10 + 3 + 2)
    env = make_env(drop_dims=(2,), prev_action=True, substitution=sub)
    rows = np.flatnonzero(demos.episode_ids == 0)
    obs, _ = env.reset(seed=int(demos.episode_seeds[0]))
    for i in rows:
        np.testing.assert_allclose(obs, offline[i], rtol=1e-6, atol=1e-9)
        obs, *_ = env.step(demos.actions[i])
    d = demos.drop((2,))
    assert d.states().shape == (len(demos), 10)
    np.testing.assert_array_equal(d.dropped_states()[:, 0], demos.observations[:, 2])
    np.testing.assert_array_equal(d.inputs(), demos.states((2,)))
    with pytest.raises(ValueError):
        demos.drop((11,))


def test_bc_and_evaluate_smoke(demos):
    torch.set_num_threads(1)
    x = demos.inputs(prev_action=True)
    pol = train_bc(x, demos.actions, epochs=2, seed=0, graph_conditioned=True, progress=False)
    res = evaluate(pol, lambda: make_env(prev_action=True, max_episode_steps=STEPS), 3, seed=0, num_envs=2)
    assert res.returns.shape == (3,) and np.all(res.lengths <= STEPS)
    assert res.ci_low <= res.mean <= res.ci_high
    assert res.seeds.tolist() == [0, 1, 2]
    cfg = MaskInterventionConfig(iterations=2, episodes_per_iteration=2, eval_episodes=1)
    mi = mask_intervention(pol, lambda: make_env(prev_action=True, max_episode_steps=STEPS), cfg, seed=0,
                           progress=False)
    assert mi.mask.shape == (14,) and mi.sampled_masks.shape == (2, 2, 14) and np.isfinite(mi.mode_returns).all()
