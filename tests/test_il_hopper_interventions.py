"""Hopper-v5 smoke runs of the interventions: grouped expert query, refit and DAgger on short episodes."""

from __future__ import annotations

import numpy as np
import pytest

from deconf.il.bc import refit_bc, train_bc
from deconf.il.dagger import dagger
from deconf.il.demonstrations import generate_demonstrations
from deconf.il.envs import make_env
from deconf.il.expert_labels import collect_expert_labels
from deconf.il.mask_intervention import MaskInterventionConfig, mask_intervention

STEPS, DROP = 30, (2,)
GROUPS = [list(range(10)), [10, 11, 12]]  # kept state | previous action


@pytest.fixture(scope="module")
def demos(hopper_actor, tmp_path_factory):
    return generate_demonstrations(hopper_actor, 2, seed=3, root=tmp_path_factory.mktemp("minari"),
                                   max_episode_steps=STEPS, progress=False)


def _env():
    return make_env(drop_dims=DROP, prev_action=True, max_episode_steps=STEPS)


def test_labels_come_from_the_full_state(hopper_actor):
    lab = collect_expert_labels(lambda o: np.zeros((len(o), 3)), _env, hopper_actor, 2, seed=3, max_labels=10)
    env = make_env()
    obs0, _ = env.reset(seed=3)
    np.testing.assert_allclose(lab.states[0], obs0)  # the dropped 3rd dim is in the expert's state
    np.testing.assert_allclose(lab.inputs[0, :10], np.delete(obs0, 2))
    np.testing.assert_allclose(lab.expert_actions, hopper_actor.predict(lab.states), rtol=1e-6)


def test_grouped_expert_query_refit_and_dagger(demos, hopper_actor):
    x = demos.inputs(DROP, prev_action=True)
    pol = train_bc(x, demos.actions, epochs=2, hidden=(32,), seed=0, graph_conditioned=True, groups=GROUPS,
                   robust=True, progress=False)
    cfg = MaskInterventionConfig(iterations=2, episodes_per_iteration=2, expert_labels=60)
    res = mask_intervention(pol, _env, cfg, mode="expert", expert=hopper_actor, seed=0, progress=False)
    assert res.groups == tuple(tuple(g) for g in GROUPS) and res.graphs.shape == (4, 2)
    assert res.expert_queries <= 60 and res.episodes == 4 and res.mask.shape == (13,)
    assert res.mask.tolist() == [res.group_mask[0]] * 10 + [res.group_mask[1]] * 3
    refit = refit_bc(x, demos.actions, np.r_[np.ones(10), np.zeros(3)], epochs=1, hidden=(16,), seed=0,
                     progress=False)
    assert refit.columns == tuple(range(10))
    dag = dagger(hopper_actor, _env, x, demos.actions, iterations=1, episodes_per_iteration=2, expert_labels=40,
                 train_kwargs={"epochs": 1, "hidden": (16,), "members": 1})
    assert dag.expert_queries <= 40 and dag.policy.predict(x[:3]).shape == (3, 3)
