"""Interventions on the copycat env: expert query and policy execution find the graph; labels and DAgger.

Pre-registered targets (issue 12): expert query finds the correct graph ``[sensor on, previous action off]``
in >= 9/10 training seeds with <= 2,000 expert labels; policy execution in >= 8/10 seeds with <= 100 episodes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deconf.il.bc import refit_bc, train_bc
from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
from deconf.il.dagger import dagger
from deconf.il.envs import make_env
from deconf.il.evaluate import evaluate
from deconf.il.expert_labels import collect_expert_labels, true_state
from deconf.il.mask_intervention import (
    MODES, MaskInterventionConfig, guard_choice, imitation_losses, mask_intervention,
)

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


def _refit_on(copycat_demos, seed: int):
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    return lambda m: refit_bc(x, copycat_demos.actions, m, robust=False, epochs=20, hidden=(64, 64), seed=seed,
                              progress=False).predict


GUARD = {"guard_episodes": 4, "guard_labels": 400}


@pytest.mark.parametrize("mode", MODES)
def test_guard_keeps_the_right_graph_and_counts_its_budget(policies, copycat_demos, mode):
    """On the copycat env the refit on all inputs is confused, so the guard keeps the search's graph as often as
    the search finds it (the targets above); its episodes and labels are added to the budget."""
    cfg = replace(EXPERT_CFG if mode == "expert" else POLICY_CFG, **GUARD)
    hits = []
    for s, pol in zip(SEEDS, policies, strict=True):
        res = mask_intervention(pol, _env, cfg, mode=mode, expert=CopycatExpert(), seed=s, progress=False,
                                refit=_refit_on(copycat_demos, s))
        search = cfg.iterations * cfg.episodes_per_iteration
        if res.mask.tolist() == [1, 1]:
            assert res.guard_scores is None and res.episodes == search  # nothing to compare with
        else:
            assert res.guard_scores.shape == (2,) and res.episodes == search + 2 * cfg.guard_episodes
        assert res.expert_queries <= (cfg.expert_labels + 2 * cfg.guard_labels if mode == "expert" else 0)
        assert res.refit_mask.tolist() in (res.mask.tolist(), [1, 1]) and callable(res.refit_policy)
        hits.append(res.refit_mask.tolist() == RIGHT)
    assert sum(hits) >= (9 if mode == "expert" else 8), hits


class _GoodOnlyWithEverything:
    """Refits for the stub search: only the refit on all inputs acts (the expert's law on the sensor); any other
    graph's refit outputs zero, which the unstable plant punishes."""

    def __call__(self, mask: np.ndarray):
        gain = CopycatExpert().plant_gain if np.all(mask == 1) else 0.0
        return lambda obs: (-gain * np.asarray(obs)[:, :1]).astype(np.float32)


@pytest.mark.parametrize("mode", MODES)
def test_guard_overrules_a_search_whose_refit_is_worse_than_all_inputs(mode):
    """The search on a stub whose previous-action column cannot change anything drops it (parsimony; the
    expert query's loss cannot tell it apart either, so it may go either way); when the refit at that graph is
    worse than the refit on all inputs, the guard returns all inputs, by returns or by the on-policy loss."""
    cfg = MaskInterventionConfig(iterations=6, episodes_per_iteration=5, parsimony=1.0, expert_labels=600, **GUARD)
    overruled = 0
    for s in range(5):
        res = mask_intervention(_IgnoresColumn1(), _env, cfg, mode=mode, expert=CopycatExpert(), seed=s,
                                progress=False, refit=_GoodOnlyWithEverything())
        assert res.refit_mask.tolist() == [1, 1]
        if res.guard_scores is not None:
            better = res.guard_scores[1] > res.guard_scores[0] if mode == "policy" else \
                res.guard_scores[1] < res.guard_scores[0]
            assert better, res.guard_scores
            overruled += 1
    assert overruled >= 1  # the stub search did leave all inputs in at least one seed's graph


@pytest.mark.parametrize("mode", MODES)
def test_guard_choice_scores_candidates_on_the_same_episodes(copycat_demos, mode):
    """guard_choice prefers the refit on the sensor alone to the confused refit on [sensor, previous action],
    whichever comes first, and is deterministic for a seed."""
    fit = _refit_on(copycat_demos, 0)
    confused, sensor = fit(np.array([1, 1])), fit(np.array([1, 0]))
    kw = {"mode": mode, "episodes": 4, "expert_labels": 400, "expert": CopycatExpert()}
    a = guard_choice([confused, sensor], _env, seed=7, **kw)
    b = guard_choice([sensor, confused], _env, seed=7, **kw)
    assert (a.best, b.best) == (1, 0)
    np.testing.assert_array_equal(a.scores, b.scores[::-1])
    assert a.episodes == 8  # episodes that fall end early, so they spend fewer labels
    assert (400 < a.expert_queries <= 800) if mode == "expert" else a.expert_queries == 0


def test_guard_settings_and_inputs_are_checked():
    for bad in ({"guard_episodes": -1}, {"guard_labels": 1.5}, {"guard_episodes": True}):
        with pytest.raises(ValueError, match="guard"):
            MaskInterventionConfig(**bad)
    act = lambda o: np.zeros((len(o), 1), dtype=np.float32)  # noqa: E731
    with pytest.raises(ValueError, match="expert"):
        guard_choice([act], _env, mode="expert")
    with pytest.raises(ValueError, match="candidate"):
        guard_choice([], _env)
    with pytest.raises(ValueError, match="episodes"):
        guard_choice([act], _env, episodes=0)


def test_the_refit_on_all_inputs_is_plain_bc_bit_for_bit(copycat_demos):
    """When the guard falls back to all inputs, the final policy *is* plain BC of the same seed (the cells' "plain
    BC" row), whatever the mask search did to torch's global random state before."""
    import torch

    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    kw = {"epochs": 3, "hidden": (32,), "seed": 2, "progress": False, "robust": True}
    plain = train_bc(x, copycat_demos.actions, **kw)
    torch.randn(1000)  # as a graph-conditioned training would leave it
    refit = refit_bc(x, copycat_demos.actions, np.ones(x.shape[1]), **kw)
    np.testing.assert_array_equal(plain.predict(x), refit.predict(x))
