"""The task records: lookup, validation, and that each bundled record describes its gymnasium env."""

from __future__ import annotations

import doctest
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from deconf.il import tasks
from deconf.il.tasks import TASKS, Task, get_task, register_task


def test_doctests_run():
    res = doctest.testmod(tasks, raise_on_error=False)
    assert res.attempted >= 5 and res.failed == 0


@pytest.mark.parametrize("name", ["hopper", "Hopper-v5", "HOPPER", " hopper-v5 "])
def test_lookup_by_name_or_id(name):
    assert get_task(name) is TASKS["hopper"]
    assert get_task(TASKS["hopper"]) is TASKS["hopper"]


def test_lookup_errors():
    with pytest.raises(ValueError, match="unknown task 'ant'.*halfcheetah.*hopper.*walker2d"):
        get_task("ant")
    with pytest.raises(TypeError, match="task must be"):
        get_task(3)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_record_matches_the_env(name):
    t = get_task(name)
    env = gym.make(t.env_id)
    assert env.observation_space.shape == (t.obs_dim,)
    assert env.action_space.shape == (t.action_dim,)
    assert env.spec.max_episode_steps == t.max_episode_steps
    assert env.unwrapped.dt == pytest.approx(t.dt)
    assert sorted(t.positions + t.velocities) == list(range(t.obs_dim))


@pytest.mark.parametrize("name", sorted(TASKS))
def test_velocity_of_is_the_positions_derivative(name):
    """Each position's named velocity column integrates (trapezoid, dt) to the position's change better than any
    other velocity column, and closely: the map a physics control relies on. Smooth actions, so the step's
    substeps move little between the observed velocities (contacts and joint limits still blur the walker's legs)."""
    t = get_task(name)
    env = gym.make(t.env_id)
    obs, _ = env.reset(seed=0)
    rows = [obs]
    for s in range(60):
        obs, _, term, trunc, _ = env.step(0.5 * np.sin(0.2 * s + np.arange(t.action_dim)))
        rows.append(obs)
        if term or trunc:
            break
    x = np.asarray(rows)
    for d in t.positions:
        step = np.diff(x[:, d])
        resid = {v: np.sqrt(np.mean((step - t.dt * 0.5 * (x[1:, v] + x[:-1, v])) ** 2)) / np.std(step)
                 for v in t.velocities}
        v = t.velocity_of(d)
        assert v is not None and min(resid, key=resid.get) == v, (name, t.obs_names[d], resid)
        assert resid[v] < 0.6, (name, t.obs_names[d], resid[v])
    assert t.velocity_of(t.velocities[0]) is None


def test_hidden_settings_and_labels():
    h = get_task("hopper")
    assert h.hidden["torso angle hidden"] == (1,) and h.hidden["thigh angle hidden"] == (2,)
    assert h.dims_label((2, 3)) == "thigh and leg angles hidden"
    assert h.dims_label((4,)) == "foot hidden" and h.dims_label(()) == "nothing hidden"
    for name in ("walker2d", "halfcheetah"):  # the robots' settings fixed before any result (issue's list)
        t = get_task(name)
        assert t.hidden["torso angle hidden"] == (1,) and (2,) in t.hidden.values()


def test_normalized_score():
    h = get_task("hopper")
    lo, hi = h.reference_returns
    assert h.normalized_score(lo) == pytest.approx(0) and h.normalized_score(hi) == pytest.approx(100)
    with pytest.raises(ValueError, match="no reference returns"):
        Task("mine", "Mine-v0", ("a",), (0,), (), 1).normalized_score(1.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"name": "My Robot"}, "lower-case identifier"),
    ({"positions": (0, 0)}, "positions must be distinct"),
    ({"velocities": (5,)}, r"velocities must be distinct indices in \[0, 2\)"),
    ({"velocities": (0,)}, "both a position and a velocity"),
    ({"action_dim": 0}, "action_dim must be a positive int"),
    ({"hidden": {"x": (3,)}}, "outside"),
])
def test_task_validation(kwargs, match):
    base = dict(name="mine", env_id="Mine-v0", obs_names=("p", "v"), positions=(0,), velocities=(1,), action_dim=1)
    with pytest.raises(ValueError, match=match):
        Task(**{**base, **kwargs})


def test_register_task():
    mine = Task("pendulum_test", "InvertedPendulum-v5", ("x", "theta", "vx", "vtheta"), (0, 1), (2, 3), 1,
                dt=0.04)
    try:
        assert register_task(mine) is mine and get_task("InvertedPendulum-v5") is mine
        with pytest.raises(ValueError, match="already registered"):
            register_task(mine)
        register_task(mine, overwrite=True)
        with pytest.raises(TypeError, match="must be a Task"):
            register_task("hopper")
    finally:
        TASKS.pop("pendulum_test", None)


@pytest.mark.parametrize("name", ["walker2d", "halfcheetah"])
def test_a_shipped_interim_expert_is_the_kept_report_and_its_measured_return(name):
    """The bundled actor is the report's best checkpoint (same bytes) and the task's expert_return is that
    checkpoint's mean over its 20 evaluation episodes, so the two cannot drift apart when an expert is re-shipped."""
    import hashlib
    import json

    t = get_task(name)
    kept = Path(__file__).resolve().parents[1] / "results" / "experts" / name
    best = json.loads((kept / "best.json").read_text())
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (t.expert_path, kept / "best_actor.safetensors")]
    assert digest[0] == digest[1], f"{t.expert_path} is not results/experts/{name}/best_actor.safetensors"
    assert best["measured"]["episodes"] == 20
    assert t.expert_return == pytest.approx(best["measured"]["mean"], abs=0.05)
