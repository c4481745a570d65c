"""Arguments of the IL layer (issue 25, items 1 and 2): the demonstration cache keys everything that changes the
data, and every public function and config of :mod:`deconf.il` refuses a value it cannot use with one clear error
naming the argument, as the factor models do (``tests/test_hardening.py``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import deconf.il.demonstrations as demonstrations
from deconf.il.bc import BCPolicy, refit_bc, train_bc
from deconf.il.controls import HistoryFilter, HistoryStack, PhysicsControl, RandomProjection
from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
from deconf.il.dagger import dagger
from deconf.il.demonstrations import (
    Demonstrations, cached_dataset_id, generate_demonstrations, load_demonstrations,
)
from deconf.il.envs import make_env
from deconf.il.evaluate import EvalResult, evaluate, heldout_r2
from deconf.il.expert_labels import collect_expert_labels, true_state
from deconf.il.mask_intervention import (
    MaskInterventionConfig, energy_posterior_sd, evaluate_masks, fit_energy, guard_choice, imitation_losses,
    mask_intervention,
)
from deconf.il.physics_control import velocity_columns
from deconf.il.regimes import (
    ActionRepeat, ObservationNoise, Regime, expert_returns, generate_regime_demonstrations, rollout_expert,
)

STEPS = 5  # step cap of the cache tests' episodes


# ---------------------------------------------------------------------------------------------- 1. the cache
class Linear(torch.nn.Module):
    """A deterministic torch policy with fixed weights (17 observation dims -> 6 actions)."""

    def __init__(self, p: int = 17, a: int = 6) -> None:
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            self.lin = torch.nn.Linear(p, a)

    @torch.inference_mode()
    def predict(self, obs: np.ndarray) -> np.ndarray:
        return torch.tanh(self.lin(torch.as_tensor(obs, dtype=torch.float32))).numpy()


def _boom(*args, **kwargs):
    raise AssertionError("regenerated instead of loading the cache")


def test_same_policy_on_two_envs_gets_each_envs_episodes(tmp_path):
    """Walker2d-v5 then HalfCheetah-v5 with the same policy and the default dataset id: each gets its own episodes
    (the cache used to return Walker2d's for HalfCheetah)."""
    pol = Linear()
    kw = dict(seed=0, root=tmp_path, max_episode_steps=STEPS, progress=False)
    walker = generate_demonstrations(pol, 2, env_id="Walker2d-v5", **kw)
    cheetah = generate_demonstrations(pol, 2, env_id="HalfCheetah-v5", **kw)
    for env_id, demos in (("Walker2d-v5", walker), ("HalfCheetah-v5", cheetah)):
        env = gym.make(env_id)
        np.testing.assert_array_equal(demos.observations[0], env.reset(seed=0)[0])
        env.close()
    assert not np.array_equal(walker.observations, cheetah.observations)
    assert cached_dataset_id(n_episodes=2, seed=0, policy=pol, max_episode_steps=STEPS, env_id="Walker2d-v5") != \
        cached_dataset_id(n_episodes=2, seed=0, policy=pol, max_episode_steps=STEPS, env_id="HalfCheetah-v5")


def test_two_plain_functions_get_their_own_episodes_and_each_is_cached(tmp_path, monkeypatch):
    """A policy returning 0.5 used to get the zero policy's demonstrations: plain functions share no fingerprint."""
    zero = lambda obs: np.zeros((1, 1))  # noqa: E731
    half = lambda obs: np.full((1, 1), 0.5)  # noqa: E731
    kw = dict(seed=0, env_id="InvertedPendulum-v5", root=tmp_path, max_episode_steps=STEPS, progress=False)
    a, b = generate_demonstrations(zero, 2, **kw), generate_demonstrations(half, 2, **kw)
    np.testing.assert_array_equal(a.actions, 0.0)
    np.testing.assert_array_equal(b.actions, 0.5)

    def zero_again(obs):  # another function object that acts the same: the same demonstrations, from the cache
        return np.zeros((1, 1))

    monkeypatch.setattr(demonstrations, "_rollout", _boom)
    np.testing.assert_array_equal(generate_demonstrations(zero, 2, **kw).observations, a.observations)
    np.testing.assert_array_equal(generate_demonstrations(zero_again, 2, **kw).observations, a.observations)
    with pytest.raises(AssertionError, match="regenerated"):  # another count, seed or step cap is another dataset
        generate_demonstrations(zero, 3, **kw)
    with pytest.raises(AssertionError, match="regenerated"):
        generate_demonstrations(zero, 2, **{**kw, "seed": 1})
    with pytest.raises(AssertionError, match="regenerated"):
        generate_demonstrations(zero, 2, **{**kw, "max_episode_steps": STEPS + 1})


def test_env_kwargs_are_part_of_the_key(tmp_path):
    zero = lambda obs: np.zeros((1, 1))  # noqa: E731
    kw = dict(seed=0, env_id="InvertedPendulum-v5", root=tmp_path, max_episode_steps=STEPS, progress=False)
    plain = generate_demonstrations(zero, 1, **kw)
    wide = generate_demonstrations(zero, 1, env_kwargs={"reset_noise_scale": 0.1}, **kw)
    assert not np.array_equal(plain.observations[0], wide.observations[0])
    env = gym.make("InvertedPendulum-v5", reset_noise_scale=0.1)
    np.testing.assert_array_equal(wide.observations[0], env.reset(seed=0)[0])
    env.close()


def test_torch_policies_are_keyed_by_their_weights_and_attributes_without_being_called():
    a, b = Linear(), Linear()
    with torch.no_grad():
        b.lin.bias += 1e-3
    kw = dict(n_episodes=2, seed=0, env_id="Walker2d-v5")
    assert cached_dataset_id(policy=a, **kw) == cached_dataset_id(policy=Linear(), **kw)
    assert cached_dataset_id(policy=a, **kw) != cached_dataset_id(policy=b, **kw)
    assert cached_dataset_id(policy=a.predict, **kw) == cached_dataset_id(policy=a, **kw)  # what the rollout calls
    p, q = BCPolicy(17, 6, (4,)), BCPolicy(17, 6, (4,), output="tanh")  # the same weights, another output layer
    q.load_state_dict(p.state_dict())
    assert cached_dataset_id(policy=p, **kw) != cached_dataset_id(policy=q, **kw)
    assert cached_dataset_id(**kw, policy=a).startswith("deconf/walker2d-expert-n2-s0-")


def test_a_policy_that_is_not_deterministic_is_not_cached(tmp_path):
    rng = np.random.default_rng(0)
    noisy = lambda obs: rng.normal(size=(1, 1))  # noqa: E731
    with pytest.raises(ValueError, match="not deterministic"):
        generate_demonstrations(noisy, 1, env_id="InvertedPendulum-v5", root=tmp_path, max_episode_steps=STEPS,
                                progress=False)
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------- 2. arguments
RNG = np.random.default_rng(0)
X = RNG.normal(size=(40, 3))
Y = np.tanh(X[:, :2])
IDS = np.repeat(np.arange(4), 10)


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[3, 0] = np.nan
    return a


def _copycat() -> gym.Env:
    return make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True)  # observation [sensor, previous action]


def _full_copycat() -> gym.Env:
    return gym.make(ENV_ID)


def _act(width: int = 1, value: float = 0.0):
    return lambda obs: np.full((len(obs), width), value, dtype=np.float32)


class GraphPolicy:
    """A graph-conditioned stand-in on the copycat env's [sensor, previous action]: with the previous action on it
    is badly wrong, with only the sensor it is the expert's action, so an expert-query search keeps [1, 0]."""

    input_dim = mask_dim = 2
    groups = None

    def predict(self, obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        obs = np.atleast_2d(obs)
        m = np.broadcast_to(np.ones(2) if mask is None else np.asarray(mask), obs.shape)
        return np.where(m[:, 1:2] > 0, 3.0, np.where(m[:, :1] > 0, -2.0 * obs[:, :1], 0.0)).astype(np.float32)


PLAIN = train_bc(X, Y, epochs=1, hidden=(4,), progress=False)
GRAPH = train_bc(X, Y, epochs=1, hidden=(4,), graph_conditioned=True, progress=False)
DEMOS = Demonstrations(X, Y, np.ones(40), IDS, np.arange(4))
CFG = MaskInterventionConfig(iterations=1, episodes_per_iteration=1, expert_labels=20)
HOPPER_SHORT = Regime(max_episode_steps=2)

#: (name, call, expected error, fragment of its message): each value below is one the function cannot use
BAD = [
    # train_bc: data
    ("train_bc inputs NaN", lambda: train_bc(_nan(X), Y), ValueError, "inputs contains NaN"),
    ("train_bc inputs 0 rows", lambda: train_bc(X[:0], Y[:0]), ValueError, "inputs has 0 row"),
    ("train_bc inputs 1 row", lambda: train_bc(X[:1], Y[:1]), ValueError, "inputs has 1 row"),
    ("train_bc inputs 1-d", lambda: train_bc(X[:, 0], Y), ValueError, "inputs must have shape (n, d)"),
    ("train_bc inputs strings", lambda: train_bc(X.astype(str), Y), TypeError, "inputs must hold real numbers"),
    ("train_bc inputs beyond float32", lambda: train_bc(X * 1e39, Y), ValueError, "inputs has values up to"),
    ("train_bc actions NaN", lambda: train_bc(X, _nan(Y)), ValueError, "actions contains NaN"),
    ("train_bc rows differ", lambda: train_bc(X, Y[:-1]), ValueError, "same number of rows"),
    # train_bc: settings
    ("train_bc epochs 0", lambda: train_bc(X, Y, epochs=0), ValueError, "epochs must be at least 1"),
    ("train_bc epochs -1", lambda: train_bc(X, Y, epochs=-1), ValueError, "epochs must be at least 1"),
    ("train_bc epochs 2.5", lambda: train_bc(X, Y, epochs=2.5), TypeError, "epochs must be an integer"),
    ("train_bc batch_size 0", lambda: train_bc(X, Y, batch_size=0), ValueError, "batch_size must be at least 1"),
    ("train_bc lr 0", lambda: train_bc(X, Y, lr=0.0), ValueError, "lr must be > 0"),
    ("train_bc lr nan", lambda: train_bc(X, Y, lr=float("nan")), ValueError, "lr must be finite"),
    ("train_bc hidden 0", lambda: train_bc(X, Y, hidden=(0,)), ValueError, "hidden must hold positive integers"),
    ("train_bc hidden int", lambda: train_bc(X, Y, hidden=256), TypeError, "hidden must be a tuple"),
    ("train_bc weight_decay -1", lambda: train_bc(X, Y, weight_decay=-1.0), ValueError, "weight_decay must be >= 0"),
    ("train_bc seed -1", lambda: train_bc(X, Y, seed=-1), ValueError, "seed must be a non-negative integer"),
    ("train_bc seed 1.5", lambda: train_bc(X, Y, seed=1.5), TypeError, "seed must be a non-negative integer"),
    ("train_bc graph_conditioned str", lambda: train_bc(X, Y, graph_conditioned="yes"), TypeError,
     "graph_conditioned must be True or False"),
    ("train_bc progress 1", lambda: train_bc(X, Y, progress=1), TypeError, "progress must be True or False"),
    ("train_bc robust yes", lambda: train_bc(X, Y, robust="yes"), TypeError, "robust must be True or False"),
    ("train_bc output", lambda: train_bc(X, Y, output="relu"), ValueError, "output must be one of"),
    ("train_bc optimizer", lambda: train_bc(X, Y, optimizer="sgd"), ValueError, "optimizer must be one of"),
    ("train_bc members 0", lambda: train_bc(X, Y, members=0), ValueError, "members must be at least 1"),
    ("train_bc input_noise", lambda: train_bc(X, Y, input_noise=-0.1), ValueError, "input_noise must be >= 0"),
    ("train_bc val_frac 1", lambda: train_bc(X, Y, val_frac=1.0, episode_ids=IDS), ValueError, "val_frac must be < 1"),
    ("train_bc val_frac -0.1", lambda: train_bc(X, Y, val_frac=-0.1), ValueError, "val_frac must be >= 0"),
    ("train_bc val_frac without ids", lambda: train_bc(X, Y, val_frac=0.5), ValueError, "needs episode_ids"),
    ("train_bc episode_ids length", lambda: train_bc(X, Y, val_frac=0.5, episode_ids=IDS[:-1]), ValueError,
     "episode_ids must have one entry per row"),
    ("train_bc episode_ids float", lambda: train_bc(X, Y, val_frac=0.5, episode_ids=IDS * 1.0), TypeError,
     "episode_ids must hold integers"),
    ("train_bc groups", lambda: train_bc(X, Y, graph_conditioned=True, groups=[[0], [1]]), ValueError,
     "groups must partition the 3 input columns"),
    ("train_bc columns repeated", lambda: train_bc(X, Y, columns=[0, 0]), ValueError, "columns repeats [0]"),
    ("train_bc columns out of range", lambda: train_bc(X, Y, columns=[5]), ValueError, "columns: 5 is out of range"),
    ("train_bc columns empty", lambda: train_bc(X, Y, columns=[]), ValueError, "columns is empty"),
    # BCPolicy, refit_bc
    ("BCPolicy input_dim 0", lambda: BCPolicy(0, 2), ValueError, "input_dim must be at least 1"),
    ("BCPolicy action_dim 1.0", lambda: BCPolicy(3, 1.0), TypeError, "action_dim must be an integer"),
    ("BCPolicy graph_conditioned 1", lambda: BCPolicy(3, 2, graph_conditioned=1), TypeError, "graph_conditioned"),
    ("BCPolicy called on numpy", lambda: PLAIN(X), TypeError, "use policy.predict(inputs)"),
    ("BCPolicy predict width", lambda: PLAIN.predict(X[:, :2]), ValueError, "inputs must have 3 columns"),
    ("refit_bc mask length", lambda: refit_bc(X, Y, [1, 0]), ValueError, "mask must be a 0/1 vector with one entry"),
    ("refit_bc mask values", lambda: refit_bc(X, Y, [2, 0, 1]), ValueError, "mask must be a 0/1 vector"),
    ("refit_bc mask empty", lambda: refit_bc(X, Y, [0, 0, 0]), ValueError, "mask keeps no input"),
    # evaluate, EvalResult, heldout_r2
    ("evaluate action width", lambda: evaluate(_act(2), _copycat, 1), ValueError,
     "policy_fn returned actions of shape (1, 2) for 1 observation(s); the environment takes 1 action(s) of shape (1,)"),
    ("evaluate NaN actions", lambda: evaluate(_act(1, np.nan), _copycat, 1), ValueError, "NaN or inf actions"),
    ("evaluate policy_fn", lambda: evaluate(3, _copycat, 1), TypeError, "policy_fn must be callable"),
    ("evaluate make_env_fn", lambda: evaluate(_act(), "Hopper-v5", 1), TypeError, "make_env_fn must be callable"),
    ("evaluate n_episodes 0", lambda: evaluate(_act(), _copycat, 0), ValueError, "n_episodes must be at least 1"),
    ("evaluate n_episodes 2.0", lambda: evaluate(_act(), _copycat, 2.0), TypeError, "n_episodes must be an integer"),
    ("evaluate num_envs 0", lambda: evaluate(_act(), _copycat, 2, num_envs=0), ValueError, "num_envs must be at least"),
    ("evaluate seed -1", lambda: evaluate(_act(), _copycat, 1, seed=-1), ValueError, "seed must be a non-negative"),
    ("evaluate wrap_vector", lambda: evaluate(_act(), _copycat, 1, wrap_vector=3), TypeError, "wrap_vector must be"),
    ("EvalResult returns empty", lambda: EvalResult.from_returns([], [], []), ValueError, "returns has 0 row"),
    ("EvalResult lengths", lambda: EvalResult.from_returns([1.0, 2.0], [1], [0, 1]), ValueError,
     "lengths must have one entry per return"),
    ("heldout_r2 rows", lambda: heldout_r2(X, Y[:-1], IDS), ValueError, "same number of rows"),
    ("heldout_r2 NaN", lambda: heldout_r2(_nan(X), Y, IDS), ValueError, "features contains NaN"),
    ("heldout_r2 constant", lambda: heldout_r2(X, np.ones(40), IDS), ValueError, "target is constant"),
    # MaskInterventionConfig: every field
    ("config iterations 0", lambda: MaskInterventionConfig(iterations=0), ValueError, "iterations must be an integer >= 1"),
    ("config episodes_per_iteration 0", lambda: MaskInterventionConfig(episodes_per_iteration=0), ValueError,
     "episodes_per_iteration must be an integer >= 1"),
    ("config eval_episodes -1", lambda: MaskInterventionConfig(eval_episodes=-1), ValueError, "eval_episodes must be"),
    ("config expert_labels 0", lambda: MaskInterventionConfig(expert_labels=0), ValueError, "expert_labels must be"),
    ("config exact_max_groups", lambda: MaskInterventionConfig(exact_max_groups=-1), ValueError, "exact_max_groups"),
    ("config score_graphs 0", lambda: MaskInterventionConfig(score_graphs=0), ValueError, "score_graphs must be"),
    ("config tau 0", lambda: MaskInterventionConfig(tau=0.0), ValueError, "tau must be a positive number"),
    ("config ridge_alpha 0", lambda: MaskInterventionConfig(ridge_alpha=0.0), ValueError, "ridge_alpha must be"),
    ("config parsimony", lambda: MaskInterventionConfig(parsimony=-1.0), ValueError, "parsimony must be"),
    ("config standardize_returns", lambda: MaskInterventionConfig(standardize_returns="yes"), ValueError,
     "standardize_returns must be True or False"),
    ("config mode", lambda: MaskInterventionConfig(mode="both"), ValueError, "mode must be one of"),
    ("config seed", lambda: MaskInterventionConfig(seed=-1), ValueError, "seed must be an integer >= 0"),
    ("config eval_seed", lambda: MaskInterventionConfig(eval_seed=1.5), ValueError, "eval_seed must be"),
    ("config iterations 2.0", lambda: MaskInterventionConfig(iterations=2.0), ValueError, "iterations must be"),
    ("config expert labels < iterations", lambda: MaskInterventionConfig(mode="expert", iterations=10, expert_labels=5),
     ValueError, "expert_labels (5) must be at least iterations (10)"),
    # mask_intervention, guard_choice and the energy model
    ("search plain policy", lambda: mask_intervention(PLAIN, _copycat, CFG, progress=False), ValueError,
     "policy is not graph-conditioned"),
    ("search policy without predict", lambda: mask_intervention(_act(), _copycat, CFG), TypeError,
     "policy must be a graph-conditioned policy"),
    ("search config", lambda: mask_intervention(GRAPH, _copycat, {"iterations": 1}), TypeError,
     "config must be a MaskInterventionConfig"),
    ("search make_env_fn", lambda: mask_intervention(GRAPH, None, CFG), TypeError, "make_env_fn must be callable"),
    ("search seed", lambda: mask_intervention(GRAPH, _copycat, CFG, seed=-1), ValueError, "seed must be a non-neg"),
    ("search mode", lambda: mask_intervention(GRAPH, _copycat, CFG, mode="expert_query"), ValueError,
     "mode must be one of"),
    ("search expert missing", lambda: mask_intervention(GRAPH, _copycat, CFG, mode="expert"), ValueError,
     "needs an expert"),
    ("search expert labels", lambda: mask_intervention(GRAPH, _copycat, MaskInterventionConfig(iterations=3,
     expert_labels=2), mode="expert", expert=CopycatExpert()), ValueError, "config.expert_labels (2) must be at least"),
    ("search refit not callable", lambda: mask_intervention(GRAPH, _copycat, CFG, refit=np.ones(3)), TypeError,
     "refit must be callable"),
    ("search mode_cache not a dict", lambda: mask_intervention(GRAPH, _copycat, CFG, mode_cache=[1]), TypeError,
     "mode_cache must be a dict"),
    ("search refit returns an array", lambda: mask_intervention(GraphPolicy(), _copycat, CFG, progress=False,
     refit=lambda m: np.zeros(1)), TypeError, "refit must return a policy"),
    ("guard candidates", lambda: guard_choice([3], _copycat), TypeError, "candidates[0] must be callable"),
    ("guard episodes 1.5", lambda: guard_choice([_act()], _copycat, episodes=1.5), TypeError,
     "episodes must be an integer"),
    ("fit_energy rows", lambda: fit_energy(np.ones((4, 2)), np.ones(3)), ValueError, "same number of rows"),
    ("fit_energy NaN", lambda: fit_energy(np.ones((3, 2)), [1.0, np.nan, 2.0]), ValueError, "returns contains NaN"),
    ("fit_energy ridge_alpha", lambda: fit_energy(np.eye(3), np.ones(3), ridge_alpha=-1.0), ValueError,
     "ridge_alpha must be >= 0"),
    ("fit_energy singular", lambda: fit_energy(np.ones((3, 2)), [1.0, 2.0, 3.0], ridge_alpha=0.0), ValueError,
     "singular"),
    ("posterior sd weights", lambda: energy_posterior_sd(np.eye(3), np.ones(3), np.ones(2)), ValueError,
     "weights must have one entry per mask column (3)"),
    ("imitation_losses graphs", lambda: imitation_losses(GRAPH, X, Y, np.ones((2, 2)), ((0,), (1,), (2,))),
     ValueError, "graphs must have 3 columns"),
    ("evaluate_masks width", lambda: evaluate_masks(GRAPH, _copycat, np.ones((2, 2))), ValueError,
     "masks must have 3 columns"),
    # expert labels, DAgger
    ("labels n_episodes", lambda: collect_expert_labels(_act(), _copycat, CopycatExpert(), 0), ValueError,
     "n_episodes must be at least 1"),
    ("labels max_labels", lambda: collect_expert_labels(_act(), _copycat, CopycatExpert(), 1, max_labels=0),
     ValueError, "max_labels must be at least 1"),
    ("labels expert", lambda: collect_expert_labels(_act(), _copycat, "expert", 1), TypeError,
     "expert must be callable"),
    ("labels action width", lambda: collect_expert_labels(_act(3), _copycat, CopycatExpert(), 1), ValueError,
     "policy_fn returned actions of shape (1, 3)"),
    ("labels state_fn", lambda: collect_expert_labels(_act(), _copycat, CopycatExpert(), 1, state_fn=None), TypeError,
     "state_fn must be callable"),
    ("dagger iterations 0", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1], iterations=0), ValueError,
     "iterations must be at least 1"),
    ("dagger episodes 0", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1], episodes_per_iteration=0),
     ValueError, "episodes_per_iteration must be at least 1"),
    ("dagger labels < iterations", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1], expert_labels=2),
     ValueError, "expert_labels (2) must be at least iterations (4)"),
    ("dagger train_kwargs unknown", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1],
     train_kwargs={"epoch": 3}), ValueError, "train_kwargs has settings train_bc does not take: epoch"),
    ("dagger train_kwargs seed", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1],
     train_kwargs={"seed": 1}), ValueError, "train_kwargs must not set seed"),
    ("dagger train_kwargs list", lambda: dagger(CopycatExpert(), _copycat, X[:, :2], Y[:, :1], train_kwargs=[]),
     TypeError, "train_kwargs must be a dict"),
    ("dagger inputs NaN", lambda: dagger(CopycatExpert(), _copycat, _nan(X[:, :2]), Y[:, :1]), ValueError,
     "inputs contains NaN"),
    ("dagger expert", lambda: dagger(None, _copycat, X[:, :2], Y[:, :1]), TypeError, "expert must be callable"),
    # regimes
    ("Regime noise on Walker2d", lambda: Regime(env_id="Walker2d-v5", noise=0.1), ValueError,
     "give the noise scale of Walker2d-v5's observation, one entry per dim: noise_scale="),
    ("Regime noise_scale width", lambda: Regime(env_id="InvertedPendulum-v5", noise=0.1, noise_scale=(1.0, 1.0))
     .make_env(), ValueError, "noise_scale has 2 entries but InvertedPendulum-v5 observes 4 dims"),
    ("Regime noise_scale negative", lambda: Regime(noise_scale=(-1.0,) * 11), ValueError, "noise_scale must be finite"),
    ("Regime repeat 0", lambda: Regime(repeat=0), ValueError, "repeat must be at least 1"),
    ("Regime repeat 1.5", lambda: Regime(repeat=1.5), TypeError, "repeat must be an integer"),
    ("Regime noise", lambda: Regime(noise=-0.1), ValueError, "noise must be >= 0"),
    ("Regime drop_dims", lambda: Regime(drop_dims=(1, 1)), ValueError, "drop_dims repeats a dim"),
    ("Regime frame_skip", lambda: Regime(frame_skip=0), ValueError, "frame_skip must be at least 1"),
    ("Regime max_episode_steps", lambda: Regime(max_episode_steps=0), ValueError, "max_episode_steps must be at least"),
    ("Regime learner_repeat", lambda: Regime(learner_repeat="no"), TypeError, "learner_repeat must be True or False"),
    ("Regime n_demos", lambda: Regime(n_demos=0), ValueError, "n_demos must be at least 1"),
    ("Regime env_id", lambda: Regime(env_id=5), TypeError, "env_id must be a gymnasium id"),
    ("Regime make_env prev_action", lambda: HOPPER_SHORT.make_env(prev_action="yes"), TypeError, "prev_action must be"),
    ("ActionRepeat repeat", lambda: ActionRepeat(_full_copycat(), 0), ValueError, "repeat must be at least 1"),
    ("ObservationNoise std width", lambda: ObservationNoise(_full_copycat(), [0.1, 0.1, 0.1]), ValueError,
     "std must be a number or have one entry per observation dim (2"),
    ("regime demos n_episodes", lambda: generate_regime_demonstrations(_act(3), HOPPER_SHORT, 0), ValueError,
     "n_episodes must be at least 1"),
    ("regime demos regime", lambda: generate_regime_demonstrations(_act(3), "FEW_DEMOS"), TypeError,
     "regime must be a Regime"),
    ("regime rollout action width", lambda: rollout_expert(_act(2), HOPPER_SHORT, 0), ValueError,
     "expert returned actions of shape (1, 2) for 1 observation(s); the environment takes 1 action(s) of shape (3,)"),
    ("regime rollout seed", lambda: rollout_expert(_act(3), HOPPER_SHORT, -1), ValueError, "seed must be a non-neg"),
    ("expert_returns n_episodes", lambda: expert_returns(_act(3), HOPPER_SHORT, 0), ValueError, "n_episodes must be"),
    # controls
    ("RandomProjection k", lambda: RandomProjection(X, 0, seed=0), ValueError, "k must be at least 1"),
    ("RandomProjection x NaN", lambda: RandomProjection(_nan(X), 2, seed=0), ValueError, "x contains NaN"),
    ("RandomProjection seed", lambda: RandomProjection(X, 2, seed=-1), ValueError, "seed must be a non-negative"),
    ("RandomProjection transform", lambda: RandomProjection(X, 2, seed=0).transform(X[:, :2]), ValueError,
     "x must have 3 columns"),
    ("HistoryStack num_features", lambda: HistoryStack(2.5), TypeError, "num_features must be an integer"),
    ("HistoryStack lags", lambda: HistoryStack(2, lags="abc"), ValueError, "lags must be distinct positive integers"),
    ("HistoryFilter num_envs", lambda: HistoryFilter(HistoryStack(2), 0), ValueError, "num_envs must be at least 1"),
    ("PhysicsControl hidden text", lambda: PhysicsControl("hopper", "2"), TypeError,
     "hidden must be a sequence of integers"),
    ("PhysicsControl hidden 1.5", lambda: PhysicsControl("hopper", (1.5,)), TypeError, "hidden must hold integers"),
    ("PhysicsControl hidden repeated", lambda: PhysicsControl("hopper", (2, 2)), ValueError, "hidden repeats [2]"),
    ("PhysicsControl hidden empty", lambda: PhysicsControl("hopper", ()), ValueError, "hidden is empty"),
    ("PhysicsControl hidden range", lambda: PhysicsControl("hopper", (11,)), ValueError,
     "hidden: 11 is out of range for 11 observation dims of hopper"),
    ("velocity_columns hidden 1.5", lambda: velocity_columns("hopper", (1.5,)), TypeError, "hidden must hold"),
    ("true_state env", lambda: true_state("Hopper-v5"), TypeError, "env must be a gymnasium environment"),
    # demonstrations
    ("load dataset id", lambda: load_demonstrations(5), TypeError, "dataset_id_or_path must be a Minari id or a path"),
    ("generate n_episodes", lambda: generate_demonstrations(_act(3), 0), ValueError, "n_episodes must be at least 1"),
    ("generate seed", lambda: generate_demonstrations(_act(3), 1, seed=-1), ValueError, "seed must be a non-negative"),
    ("generate policy None", lambda: generate_demonstrations(None, 1), TypeError, "policy is required"),
    ("generate policy", lambda: generate_demonstrations("expert", 1), TypeError, "policy must be callable"),
    ("generate max_episode_steps", lambda: generate_demonstrations(_act(3), 1, max_episode_steps=0), ValueError,
     "max_episode_steps must be at least 1"),
    ("generate env_kwargs", lambda: generate_demonstrations(_act(3), 1, env_kwargs=[("frame_skip", 2)]), TypeError,
     "env_kwargs must be a dict"),
    ("generate env_kwargs step cap", lambda: generate_demonstrations(_act(3), 1, env_kwargs={"max_episode_steps": 5}),
     ValueError, "pass the step cap as max_episode_steps="),
    ("generate env_id", lambda: generate_demonstrations(_act(3), 1, env_id=None), TypeError, "env_id must be"),
    ("generate dataset_id", lambda: generate_demonstrations(_act(3), 1, dataset_id=7), TypeError,
     "dataset_id must be a Minari id"),
    ("generate overwrite", lambda: generate_demonstrations(_act(3), 1, overwrite="yes"), TypeError, "overwrite must be"),
    ("generate action width", lambda: generate_demonstrations(_act(2), 1, max_episode_steps=STEPS, progress=False),
     ValueError, "policy returned actions of shape (1, 2) for 1 observation(s); the environment takes 1 action(s)"),
    ("Demonstrations shapes", lambda: Demonstrations(X[:, 0], Y, np.ones(40), IDS, np.arange(4)), ValueError,
     "observations must be a numpy array with 2 dims"),
    ("Demonstrations episode_ids", lambda: Demonstrations(X, Y, np.ones(40), IDS + 1, np.arange(4)), ValueError,
     "episode_ids must be integers in 0 .. 3"),
    ("inputs prev_action", lambda: DEMOS.inputs(prev_action="yes"), TypeError, "prev_action must be True or False"),
    ("inputs substitution", lambda: DEMOS.inputs(substitution=np.eye(3)), TypeError,
     "substitution must have a transform method"),
]


@pytest.mark.parametrize("call,exc,fragment", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_value_the_il_layer_cannot_use_is_one_clear_error(call, exc, fragment, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))  # nothing is written outside the test's folder
    with pytest.raises(exc) as info:
        call()
    assert fragment in str(info.value), str(info.value)


def test_expert_query_with_a_refit_returning_bc_policies_and_the_guard_on(copycat_demos):
    """The refit may return any policy: a BCPolicy (a torch module) is called through its predict. Expert mode
    with the guard on used to raise ``AttributeError: ... index_select`` from calling the module on numpy."""
    x = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True)

    def refit(mask: np.ndarray) -> BCPolicy:
        return refit_bc(x, copycat_demos.actions, mask, robust=False, epochs=1, hidden=(8,), progress=False)

    cfg = MaskInterventionConfig(iterations=1, episodes_per_iteration=1, expert_labels=20, guard_episodes=1,
                                 guard_labels=10, mode="expert")
    res = mask_intervention(GraphPolicy(), _copycat, cfg, expert=CopycatExpert(), refit=refit, progress=False)
    assert res.mask.tolist() == [1, 0] and res.guard_scores.shape == (2,) and np.isfinite(res.guard_scores).all()
    assert isinstance(res.refit_policy, BCPolicy)
    # guard_choice directly, with the modules themselves as candidates (their predict is used)
    g = guard_choice([refit(np.array([1, 0])), refit(np.ones(2))], _copycat, mode="expert", episodes=1,
                     expert_labels=10, expert=CopycatExpert())
    assert np.isfinite(g.scores).all()


def test_regime_noise_on_another_env_with_its_own_scale():
    """The error above names the fix; following it works."""
    env = Regime(env_id="InvertedPendulum-v5", noise=0.5, noise_scale=(1.0, 1.0, 0.0, 0.0),
                 max_episode_steps=3).make_env()
    obs, _ = env.reset(seed=0)
    clean = gym.make("InvertedPendulum-v5").reset(seed=0)[0]
    assert obs.shape == (4,) and not np.allclose(obs[:2], clean[:2]) and np.allclose(obs[2:], clean[2:])
    env.close()


def test_valid_arguments_of_every_kind_are_still_accepted():
    """numpy integers and booleans, lists for tuples: the checks refuse only what cannot be used."""
    pol = train_bc(X.tolist(), Y, epochs=np.int64(1), batch_size=np.int32(16), hidden=[4], seed=np.int64(3),
                   robust=np.bool_(True), columns=np.array([2, 0]), progress=False)
    assert pol.columns == (2, 0) and pol.members == 3
    MaskInterventionConfig(iterations=np.int64(2), tau=np.float32(0.5), seed=np.int64(0))
    assert Regime(noise_scale=np.ones(11), drop_dims=[np.int64(2)]).drop_dims == (2,)
    res = evaluate(_act(), _copycat, np.int64(2), seed=np.int64(5), num_envs=np.int64(9))
    assert res.seeds.tolist() == [5, 6]
