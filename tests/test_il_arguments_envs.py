"""Argument checks of deconf.il's env wrappers and expert functions: one clear error naming the argument."""

from __future__ import annotations

import os
import signal

import gymnasium as gym
import numpy as np
import pytest

from deconf.il.envs import (DropObservationDims, PreviousActionObservation, SubstituteObservation, append_z,
                            make_env, validate_dims)
from deconf.il.expert import ExpertActor, load_expert, train_expert


class _Static:
    latent_dim = 1

    def transform(self, x):
        return np.zeros((len(x), 1))


class _SequentialWithoutFilter(_Static):
    sequential = True


@pytest.mark.parametrize("call, exc, match", [
    (lambda: make_env(3), TypeError, "env_id must be a gymnasium id"),
    (lambda: make_env(""), TypeError, "env_id must be a gymnasium id"),
    (lambda: make_env("Hopper-v5", drop_dims=(11,)), ValueError, "dim 11 out of range"),
    (lambda: make_env("Hopper-v5", drop_dims=(1.5,)), ValueError, "drop_dims must be integers"),
    (lambda: make_env("Hopper-v5", drop_dims="2"), ValueError, "drop_dims must be a sequence of integers"),
    (lambda: make_env("Hopper-v5", drop_dims=(2, 2)), ValueError, "duplicate drop_dims"),
    (lambda: make_env("Hopper-v5", drop_dims=tuple(range(11))), ValueError, "cannot drop all 11"),
    (lambda: make_env("Hopper-v5", prev_action="yes"), TypeError, "prev_action must be True or False"),
    (lambda: make_env("Hopper-v5", substitution=3), TypeError, "substitution must have a transform"),
    (lambda: make_env("Hopper-v5", substitution=_SequentialWithoutFilter()), TypeError, "no filter"),
    (lambda: SubstituteObservation(make_env("Hopper-v5"), object()), TypeError, "substitution must have"),
    (lambda: append_z(5), TypeError, "substitution must have a transform"),
    (lambda: append_z(_Static(), base_dims=[-1]), ValueError, "base_dims must be non-negative integers"),
    (lambda: validate_dims(5, 11), ValueError, "dims must be a sequence of integers"),
    (lambda: DropObservationDims(make_env("Hopper-v5"), (True,)), ValueError, "dims must be integers"),
    (lambda: PreviousActionObservation(3), TypeError, "gymnasium.Env"),
    (lambda: load_expert(task="ant"), ValueError, "unknown task 'ant'"),
    (lambda: train_expert(algo="ppo"), ValueError, "algo must be 'sac' or 'tqc'"),
    (lambda: train_expert(total_timesteps=0), ValueError, "total_timesteps must be a positive int"),
    (lambda: train_expert(checkpoint_every=True), ValueError, "checkpoint_every must be a positive int"),
])
def test_bad_arguments_get_one_clear_error(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_good_arguments_still_work():
    env = make_env("Hopper-v5", drop_dims=np.array([2]), prev_action=np.bool_(True), substitution=_Static())
    assert env.observation_space.shape == (10 + 3 + 1,)
    assert append_z(None) is None and callable(append_z(_Static(), base_dims=range(3)))
    assert isinstance(load_expert(), ExpertActor)


@pytest.mark.parametrize("kwargs, match", [
    ({"plant_gain": 0}, "plant_gain must be a finite number > 0"),
    ({"rho": 1.0}, r"rho must be a number in \[0, 1\)"),
    ({"disturbance_std": -1}, "disturbance_std must be a finite number >= 0"),
    ({"sensor_std": float("nan")}, "sensor_std must be a finite number"),
    ({"max_steps": 0}, "max_steps must be a positive integer"),
    ({"s_max": True}, "s_max must be a finite number"),
])
def test_copycat_env_arguments(kwargs, match):
    from deconf.il.copycat import CopycatEnv

    with pytest.raises(ValueError, match=match):
        CopycatEnv(**kwargs)


def test_lean_vector_env_arguments():
    import gymnasium as gym

    from deconf.il.vector_env import LeanVectorEnv

    with pytest.raises(TypeError, match="non-empty sequence of callables"):
        LeanVectorEnv([])
    with pytest.raises(TypeError, match="non-empty sequence of callables"):
        LeanVectorEnv(lambda: gym.make("Hopper-v5"))
    with pytest.raises(TypeError, match=r"env_fns\[0\] returned int"):
        LeanVectorEnv([lambda: 3])
    with pytest.raises(ValueError, match="one observation space"):
        LeanVectorEnv([lambda: gym.make("Hopper-v5"), lambda: gym.make("Walker2d-v5")])


def test_train_expert_resumes_from_a_model_checkpoint_without_its_replay_buffer(tmp_path):
    """A checkpoint folder with only the SB3 model (what fits in version control) resumes: the buffer is refilled
    by the loaded policy (scaled actions, SB3's layout) and training goes on to the requested steps."""
    from stable_baselines3 import SAC

    ckpt = tmp_path / "ckpt"
    kw = dict(env_id="Pendulum-v1", checkpoint_dir=ckpt, checkpoint_every=100, eval_episodes=0, progress_bar=False)
    train_expert(tmp_path / "a.safetensors", total_timesteps=200, **kw)
    (ckpt / "replay_latest.pkl").unlink()
    with pytest.warns(UserWarning, match="without its replay buffer; refilling the buffer with 50 steps"):
        train_expert(tmp_path / "b.safetensors", total_timesteps=300, refill_steps=50, **kw)
    model = SAC.load(ckpt / "sac_latest.zip", device="cpu")
    model.load_replay_buffer(ckpt / "replay_latest.pkl")
    buf = model.replay_buffer
    # the refill, then the 100 steps trained but the last (SB3 calls the callback before it stores that step)
    assert model.num_timesteps == 300 and buf.pos == 50 + 99
    acts = buf.actions[: buf.pos]
    assert np.abs(acts).max() <= 1.0 and acts.std() > 0  # scaled to [-1, 1] (Pendulum's bounds are +-2)
    assert load_expert(tmp_path / "b.safetensors").predict(np.zeros(3)).shape == (1,)
    with pytest.raises(ValueError, match="refill_steps must be a positive int"):
        train_expert(refill_steps=0)


class _SignalAt(gym.Wrapper):
    """Sends ``signum`` to this process during its ``at``-th step, as a user's Ctrl-C or a scheduler's SIGTERM."""

    def __init__(self, env, signum, at):
        super().__init__(env)
        self.signum, self.at, self.steps = signum, at, 0

    def step(self, action):
        self.steps += 1
        if self.steps == self.at:
            os.kill(os.getpid(), self.signum)
        return super().step(action)


@pytest.mark.parametrize("signum, raised", [(signal.SIGTERM, SystemExit), (signal.SIGINT, KeyboardInterrupt)],
                         ids=["SIGTERM", "SIGINT"])
def test_train_expert_saves_the_step_it_was_stopped_at_and_resumes_from_it(tmp_path, signum, raised):
    """A signal between checkpoints loses nothing: the model and buffer of that step are saved (not only the last
    multiple of checkpoint_every), the previous handlers are back, no actor is exported, and the same call resumes."""
    from stable_baselines3 import SAC

    env_id = f"deconf-test/SignalPendulum{int(signum)}-v0"
    gym.register(env_id, entry_point=lambda: _SignalAt(gym.make("Pendulum-v1"), signum, 150))
    ckpt = tmp_path / "ckpt"
    kw = dict(checkpoint_dir=ckpt, checkpoint_every=100, eval_episodes=0, progress_bar=False)
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with pytest.raises(raised) as err:
        train_expert(tmp_path / "a.safetensors", env_id=env_id, total_timesteps=1000, **kw)
    if raised is SystemExit:
        assert err.value.code == 128 + signal.SIGTERM
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert not (tmp_path / "a.safetensors").exists()
    model = SAC.load(ckpt / "sac_latest.zip", device="cpu")
    model.load_replay_buffer(ckpt / "replay_latest.pkl")
    assert model.num_timesteps == 150 and model.replay_buffer.pos == 149  # the callback runs before the store
    train_expert(tmp_path / "b.safetensors", env_id="Pendulum-v1", total_timesteps=250, **kw)
    assert SAC.load(ckpt / "sac_latest.zip", device="cpu").num_timesteps == 250
    assert load_expert(tmp_path / "b.safetensors").predict(np.zeros(3)).shape == (1,)
