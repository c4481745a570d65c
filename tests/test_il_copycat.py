"""Causal confusion on the synthetic copycat env: BC with the leaking previous action fails, mask search fixes it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deconf.il.bc import train_bc
from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS
from deconf.il.envs import make_env
from deconf.il.evaluate import evaluate
from deconf.il.mask_intervention import MaskInterventionConfig, fit_energy, mask_intervention

SEEDS = (0, 1, 2)
EPOCHS = 30
EVAL_SEED = 10_000  # demonstrations use reset seeds 0..19


def _env(prev_action: bool):
    return lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=prev_action)


def test_previous_action_leaks_on_demonstrations(copycat_demos):
    a, prev = copycat_demos.actions[:, 0], copycat_demos.prev_actions[:, 0]
    keep = ~copycat_demos.episode_starts
    assert np.corrcoef(a[keep], prev[keep])[0, 1] > 0.9
    assert copycat_demos.episode_returns.mean() > 180


def test_bc_with_previous_action_is_confused(copycat_demos):
    clean_x = copycat_demos.inputs(LEAK_DROP_DIMS)
    conf_x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    clean, conf = [], []
    for s in SEEDS:
        pol = train_bc(clean_x, copycat_demos.actions, epochs=EPOCHS, seed=s, progress=False)
        clean.append(evaluate(pol, _env(False), 8, seed=EVAL_SEED).mean)
        pol = train_bc(conf_x, copycat_demos.actions, epochs=EPOCHS, seed=s, progress=False)
        conf.append(evaluate(pol, _env(True), 8, seed=EVAL_SEED).mean)
    # the confounded policy fits the demonstrations better but drives worse, for every seed
    assert min(clean) > 80, clean
    assert max(conf) < 40, conf
    assert min(clean) > 2 * max(conf)


@pytest.mark.parametrize("seed", SEEDS)
def test_mask_intervention_drops_the_leaking_input(copycat_demos, seed):
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)  # columns: [sensor, prev_action]
    pol = train_bc(x, copycat_demos.actions, epochs=EPOCHS, seed=seed, graph_conditioned=True, progress=False)
    cfg = MaskInterventionConfig(iterations=15, eval_episodes=4)
    res = mask_intervention(pol, _env(True), cfg, seed=seed, progress=False)
    np.testing.assert_array_equal(res.mask, [1, 0])
    assert res.sampled_masks.shape == (15, 1, 2) and res.returns.shape == (15, 1)
    assert res.mode_masks.shape == (15, 2) and np.all(np.isfinite(res.mode_returns))
    assert res.mode_returns[-1] > 50  # the confounded mask [1, 1] gets about 10
    assert res.weights[0] > 0 > res.weights[1]


def test_same_seed_same_numbers(copycat_demos):
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    p1 = train_bc(x[:1000], copycat_demos.actions[:1000], epochs=2, seed=7, graph_conditioned=True, progress=False)
    p2 = train_bc(x[:1000], copycat_demos.actions[:1000], epochs=2, seed=7, graph_conditioned=True, progress=False)
    p3 = train_bc(x[:1000], copycat_demos.actions[:1000], epochs=2, seed=8, graph_conditioned=True, progress=False)
    for (k, v1), v2 in zip(p1.state_dict().items(), p2.state_dict().values(), strict=True):
        assert torch.equal(v1, v2), k
    assert not torch.equal(p1.net[0].weight, p3.net[0].weight)
    cfg = MaskInterventionConfig(iterations=4, episodes_per_iteration=2)
    r1 = mask_intervention(p1, _env(True), cfg, seed=3, progress=False)
    r2 = mask_intervention(p1, _env(True), cfg, seed=3, progress=False)
    np.testing.assert_array_equal(r1.sampled_masks, r2.sampled_masks)
    np.testing.assert_array_equal(r1.returns, r2.returns)
    np.testing.assert_array_equal(r1.episode_seeds, r2.episode_seeds)
    e1 = evaluate(p1.predict, _env(True), 3, seed=5)
    e2 = evaluate(p2, _env(True), 3, seed=5)
    np.testing.assert_array_equal(e1.returns, e2.returns)


def test_fit_energy_recovers_linear_effects():
    rng = np.random.default_rng(0)
    g = rng.integers(0, 2, size=(200, 3))
    r = 100 + 50 * g[:, 0] - 80 * g[:, 2] + rng.normal(0, 1, 200)
    w = fit_energy(g, r, ridge_alpha=1e-6, standardize=False)
    np.testing.assert_allclose(w, [50, 0, -80], atol=1.0)
