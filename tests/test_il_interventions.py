"""Interventions on the copycat env: expert query and policy execution find the graph; labels and DAgger.

Pre-registered targets (issue 12): expert query finds the correct graph ``[sensor on, previous action off]``
in >= 9/10 training seeds with <= 2,000 expert labels; policy execution in >= 8/10 seeds with <= 100 episodes.
"""

from __future__ import annotations

import numpy as np
import pytest

from deconf.il.bc import train_bc
from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
from deconf.il.dagger import dagger
from deconf.il.envs import make_env
from deconf.il.evaluate import evaluate
from deconf.il.expert_labels import collect_expert_labels, true_state
from deconf.il.mask_intervention import MaskInterventionConfig, imitation_losses, mask_intervention

SEEDS = range(10)
RIGHT = [1, 0]  # columns: [sensor, previous action]
EXPERT_CFG = MaskInterventionConfig(iterations=4, episodes_per_iteration=4, expert_labels=2000)
POLICY_CFG = MaskInterventionConfig(iterations=6, episodes_per_iteration=5)  # 30 episodes


@pytest.fixture(scope="module")
def policies(copycat_demos):
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    return [train_bc(x, copycat_demos.actions, epochs=20, hidden=(64, 64), seed=s, graph_conditioned=True, progress=False)
            for s in SEEDS]


def _env():
    return make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True)


def test_expert_query_finds_the_graph_in_9_of_10_seeds(policies):
    hits = []
    for s, pol in zip(SEEDS, policies, strict=True):
        res = mask_intervention(pol, _env, EXPERT_CFG, mode="expert", expert=CopycatExpert(), seed=s, progress=False)
        assert res.mode == "expert" and 0 < res.expert_queries <= 2000 and res.episodes == 16
        assert res.graphs.shape == (4, 2) and res.graph_losses.shape == (4,)  # exact: all 2^2 graphs scored
        hits.append(res.mask.tolist() == RIGHT)
    assert sum(hits) >= 9, hits


def test_policy_execution_finds_the_graph_in_8_of_10_seeds(policies):
    hits = []
    for s, pol in zip(SEEDS, policies, strict=True):
        res = mask_intervention(pol, _env, POLICY_CFG, seed=s, progress=False)
        assert res.episodes == 30 and res.expert_queries == 0
        hits.append(res.mask.tolist() == RIGHT)
    assert sum(hits) >= 8, hits


def test_expert_labels_read_the_true_state_within_budget():
    lab = collect_expert_labels(lambda o: -1.5 * o[:, :1], _env, CopycatExpert(), 3, seed=5, max_labels=40)
    assert lab.expert_queries == 40 and lab.inputs.shape == (40, 2) and lab.states.shape == (40, 2)
    np.testing.assert_allclose(lab.expert_actions, CopycatExpert().predict(lab.states))
    np.testing.assert_array_equal(lab.seeds, [5, 6, 7])
    # the learner's sensor is the true state plus noise of std 0.1
    assert np.std(lab.inputs[:, 0] - lab.states[:, 0]) < 0.2
    # true_state of an undropped env equals its observation's state column, and consumes no randomness
    env = make_env(ENV_ID)
    obs, _ = env.reset(seed=3)
    assert true_state(env)[0] == obs[0]
    env2 = make_env(ENV_ID)
    env2.reset(seed=3)
    a = np.array([0.1], dtype=np.float32)
    np.testing.assert_array_equal(env.step(a)[0], env2.step(a)[0])


def test_groups_search_and_map_back(policies, copycat_demos):
    pol = policies[0]
    res = mask_intervention(pol, _env, MaskInterventionConfig(iterations=2, episodes_per_iteration=2,
                                                              expert_labels=200),
                            mode="expert", expert=CopycatExpert(), groups=[[0, 1]], seed=0, progress=False)
    assert res.groups == ((0, 1),) and res.graphs.shape == (2, 1) and res.sampled_masks.shape == (2, 2, 2)
    assert res.mask.tolist() in ([0, 0], [1, 1]) and res.expert_queries <= 200
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)[:300]
    graphs = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    losses = imitation_losses(pol, x, copycat_demos.actions[:300], graphs, ((0,), (1,)))
    for g, loss in zip(graphs, losses, strict=True):
        assert loss == pytest.approx(np.mean((pol.predict(x, mask=g.astype(np.float32)) - copycat_demos.actions[:300]) ** 2),
                                     rel=1e-5)


def test_expert_query_same_seed_same_numbers(policies):
    runs = [mask_intervention(policies[1], _env, MaskInterventionConfig(iterations=2, episodes_per_iteration=3,
                                                                        expert_labels=300),
                              mode="expert", expert=CopycatExpert(), seed=4, progress=False) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].sampled_masks, runs[1].sampled_masks)
    np.testing.assert_array_equal(runs[0].graph_losses, runs[1].graph_losses)
    with pytest.raises(ValueError):
        mask_intervention(policies[1], _env, mode="expert", progress=False)  # no expert


def test_dagger_beats_confused_bc_within_budget(copycat_demos):
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    kw = {"epochs": 20, "hidden": (64, 64), "members": 1}
    res = dagger(CopycatExpert(), _env, x, copycat_demos.actions, iterations=2, episodes_per_iteration=4,
                 expert_labels=1000, seed=0, train_kwargs=kw)
    assert res.expert_queries <= 1000 and res.episodes == 8 and res.returns.shape == (2, 4)
    bc = train_bc(x, copycat_demos.actions, seed=0, progress=False, robust=True, **kw)
    ours, base = evaluate(res.policy, _env, 6, seed=10_000).mean, evaluate(bc, _env, 6, seed=10_000).mean
    assert ours > 150 > 60 > base, (ours, base)


class _IgnoresColumn1:
    """A graph-conditioned stub that acts on the sensor column only: the previous action cannot change a return."""

    input_dim = 2

    def predict(self, obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        m = np.ones((1, 2)) if mask is None else np.broadcast_to(mask, obs.shape)
        return (-CopycatExpert().plant_gain * obs[:, :1] * m[:, :1]).astype(np.float32)


def test_parsimony_drops_a_group_the_returns_cannot_tell_apart():
    """With parsimony = 1, a column that cannot change the return is dropped in >= 8/10 seeds (the plain mode
    keeps it on a coin flip) and the sensor is always kept; the budget is the same."""
    sparse = MaskInterventionConfig(iterations=6, episodes_per_iteration=5, parsimony=1.0)
    chosen = [mask_intervention(_IgnoresColumn1(), _env, sparse, seed=s, progress=False).mask.tolist() for s in SEEDS]
    assert all(m[0] == 1 for m in chosen), chosen
    assert sum(m == RIGHT for m in chosen) >= 8, chosen


def test_policy_execution_with_parsimony_still_finds_the_graph(policies):
    cfg = MaskInterventionConfig(iterations=6, episodes_per_iteration=5, parsimony=1.0)
    hits = [mask_intervention(pol, _env, cfg, seed=s, progress=False).mask.tolist() == RIGHT
            for s, pol in zip(SEEDS, policies, strict=True)]
    assert sum(hits) >= 8, hits


def test_energy_posterior_sd_is_the_ols_standard_error_without_penalty():
    """alpha -> 0: the posterior sd is the classical OLS standard error (scipy's linregress for one input; the
    uncentered design with an intercept column for three)."""
    from scipy import stats

    from deconf.il.mask_intervention import energy_posterior_sd, fit_energy

    rng = np.random.default_rng(3)
    g = rng.integers(0, 2, size=(60, 1)).astype(float)
    r = 5 + 2 * g[:, 0] + rng.normal(0, 1, 60)
    w = fit_energy(g, r, ridge_alpha=1e-12, standardize=False)
    ref = stats.linregress(g[:, 0], r)
    np.testing.assert_allclose(w, [ref.slope], rtol=1e-9)
    np.testing.assert_allclose(energy_posterior_sd(g, r, w, ridge_alpha=1e-12, standardize=False), [ref.stderr],
                               rtol=1e-6)
    g3 = rng.integers(0, 2, size=(80, 3)).astype(float)
    r3 = g3 @ [1.0, -2.0, 0.0] + rng.normal(0, 0.5, 80)
    w3 = fit_energy(g3, r3, ridge_alpha=1e-12, standardize=False)
    x = np.c_[np.ones(80), g3]
    beta, *_ = np.linalg.lstsq(x, r3, rcond=None)
    s2 = np.sum((r3 - x @ beta) ** 2) / (80 - 4)
    np.testing.assert_allclose(w3, beta[1:], rtol=1e-8)
    np.testing.assert_allclose(energy_posterior_sd(g3, r3, w3, ridge_alpha=1e-12, standardize=False),
                               np.sqrt(s2 * np.diag(np.linalg.inv(x.T @ x)))[1:], rtol=1e-6)
    assert np.isinf(energy_posterior_sd(g3[:4], r3[:4], w3)).all()  # n <= d + 1: no noise estimate


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_bad_parsimony_is_refused(bad):
    with pytest.raises(ValueError, match="parsimony"):
        MaskInterventionConfig(parsimony=bad)
