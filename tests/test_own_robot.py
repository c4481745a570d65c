"""Your own robot: a gymnasium env that deconf does not bundle, a scripted expert, the whole pipeline.

InvertedPendulum-v5 (obs: cart x, pole angle, their velocities) with a PD controller as the expert; the pole's
angle is hidden and the previous action appended. Every stage runs through the public API (wrappers,
demonstrations, robust BC, static and sequence substitutes with the online filter, both mask searches with the
guarded refit, DAgger, evaluation), then through the study's cell with a registered task.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

ENV_ID = "InvertedPendulum-v5"
HIDE = (1,)  # the pole angle


def pd_expert(obs: np.ndarray) -> np.ndarray:
    """A deterministic PD controller on the true state, (n, 4) -> (n, 1) (or (4,) -> (1,))."""
    obs = np.asarray(obs, dtype=np.float64)
    a = obs[..., 0:1] + 10.0 * obs[..., 1:2] + obs[..., 2:3] + 2.0 * obs[..., 3:4]
    return np.clip(a, -3.0, 3.0).astype(np.float32)


@pytest.fixture(scope="module")
def pendulum():
    from deconf.il.tasks import TASKS, Task, register_task

    task = register_task(Task("pendulum", ENV_ID, ("x", "theta", "v_x", "v_theta"), (0, 1), (2, 3), 1, dt=0.04,
                              hidden={"pole angle hidden": HIDE}), overwrite=True)
    yield task
    TASKS.pop("pendulum", None)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from deconf.il.demonstrations import generate_demonstrations

    return generate_demonstrations(pd_expert, 4, seed=0, env_id=ENV_ID, root=tmp_path_factory.mktemp("minari"),
                                   dataset_id="pendulum/pd-v0", max_episode_steps=120, progress=False)


def test_public_api_end_to_end(demos, pendulum):
    import deconf
    from deconf.il.bc import train_bc
    from deconf.il.dagger import dagger
    from deconf.il.envs import append_z, make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.mask_intervention import MaskInterventionConfig, mask_intervention

    assert demos.observations.shape[1] == pendulum.obs_dim and np.all(demos.episode_returns == 120)
    x = demos.states(HIDE)
    env_fn = lambda: make_env(ENV_ID, drop_dims=HIDE, prev_action=True, max_episode_steps=120)  # noqa: E731
    expert_res = evaluate(pd_expert, lambda: make_env(ENV_ID, max_episode_steps=120), 2, seed=100)
    assert expert_res.returns.tolist() == [120.0, 120.0]

    static = deconf.substitute(x, "ppca", 1, seed=0, check=False)
    seq = deconf.substitute(x, "lgssm", 2, episode_starts=demos.episode_starts, seed=0, check=False, max_iter=10)
    for sub in (static, seq):
        inputs = demos.inputs(HIDE, prev_action=True, substitution=sub)
        assert inputs.shape == (len(demos), 3 + 1 + sub.z.shape[1])
        pol = train_bc(inputs, demos.actions, epochs=3, seed=0, robust=True, progress=False)
        wrap = append_z(sub, range(3))
        res = evaluate(pol, env_fn, 2, seed=200, wrap_vector=wrap)
        assert res.returns.shape == (2,) and np.all(np.isfinite(res.returns))
    # the online filter equals the batch transform on a demonstration episode
    f = seq.filter(1)
    f.reset()
    ep0 = x[: int(np.flatnonzero(demos.episode_starts)[1])]
    online = np.stack([f.step(row[None])[0] for row in ep0])
    np.testing.assert_allclose(online, seq.z[: len(ep0)], rtol=1e-5, atol=1e-6)

    inputs = demos.inputs(HIDE, prev_action=True, substitution=seq)
    groups = [[0, 1, 2], [3], [4, 5]]
    gc = train_bc(inputs, demos.actions, epochs=3, seed=0, robust=True, graph_conditioned=True, groups=groups,
                  progress=False)
    wrap = append_z(seq, range(3))

    def refit(graph):
        if not graph.any():  # a graph that keeps no input: the mean action (as the study's cells do)
            mean = demos.actions.mean(0)
            return lambda obs: np.broadcast_to(mean, (len(obs), len(mean)))
        return train_bc(inputs, demos.actions, epochs=2, seed=0, columns=np.flatnonzero(graph).tolist(),
                        progress=False).predict

    for mode in ("policy", "expert"):
        cfg = MaskInterventionConfig(mode=mode, iterations=2, episodes_per_iteration=2, expert_labels=60,
                                     eval_episodes=1, guard_episodes=1, guard_labels=30)
        out = mask_intervention(gc, env_fn, cfg, seed=0, progress=False, wrap_vector=wrap, groups=groups,
                                expert=pd_expert if mode == "expert" else None, refit=refit)
        assert out.mask.shape == (inputs.shape[1],) and out.group_mask.shape == (3,) and out.refit_policy is not None
        assert (out.expert_queries > 0) == (mode == "expert")
    dag = dagger(pd_expert, env_fn, inputs, demos.actions, iterations=2, episodes_per_iteration=1, expert_labels=80,
                 seed=0, train_kwargs={"epochs": 2}, wrap_vector=wrap)
    assert 0 < dag.expert_queries <= 80


def test_study_cells_on_a_registered_task(demos, pendulum):
    from deconf.il.paper.cell import run_cell
    from deconf.il.paper.protocol import PROFILES, CellConfig, Choices, table_cells

    prof = replace(PROFILES["smoke"], task="pendulum", max_episode_steps=120, demo_episodes=4)
    assert prof.task_record is pendulum
    ch = Choices({"ppca": 1, "vae": 1, "lgssm": 2, "dmm": 2}, "ppca", "lgssm")
    keys = [c.key for c in table_cells("1", {(2,): ch}, prof)]
    assert keys[:3] == ["expert", "oracle", "drop2-none"] and "drop2-lgssm2-maskexp" in keys
    for cell in (CellConfig(deconfounder="expert"), CellConfig(HIDE, "lgssm", 2, True, mask_mode="expert"),
                 CellConfig(HIDE, "none", dagger=True)):
        res = run_cell(cell, demos, prof, seed=0, expert=pd_expert)
        assert res.returns.shape == (prof.eval_episodes,) and np.all(np.isfinite(res.returns))
    # a task without a bundled expert says so when the study would load one
    from deconf.il.expert import load_expert

    with pytest.raises(ValueError, match="'pendulum' has no bundled expert"):
        load_expert(task="pendulum")
