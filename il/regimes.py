"""Regimes where the previous action can confuse behavioral cloning (the copycat problem).

On plain Hopper-v5 the previous action is a harmless extra input to BC. The copycat literature (Wen et al.
2020; de Haan et al. 2019) gets confusion when ``a_{t-1}`` predicts ``a_t`` better than the observed state
does. Two ingredients build such regimes here, both keeping the expert's policy a function of the (clean)
state alone, so the previous action is a nuisance input, never a cause:

* :class:`ActionRepeat` -- the expert acts every ``r`` steps on the state at that step and its action is held
  in between (``a_t = a_{t-1}`` on ``(r - 1) / r`` of the demonstration rows: a near-perfect shortcut). The
  learner acts every step; its previous action is its own.
* :class:`ObservationNoise` -- Gaussian sensor noise on the observed state, in the demonstrations and at test
  time (the expert acts on the clean state; the learner only ever sees the noisy one).

A :class:`Regime` bundles the settings: :meth:`Regime.make_env` builds the learner's environment (observation
``[x, prev_action]`` as :func:`deconf.il.envs.make_env`), :meth:`Regime.make_expert_env` the expert's, and
:func:`generate_regime_demonstrations` rolls out the expert in it and returns
:class:`~deconf.il.demonstrations.Demonstrations` whose ``observations`` are what the learner observes (noisy
if the regime is) and whose ``actions`` are the actions actually applied (held ones included), so
``Demonstrations.inputs(drop_dims, prev_action=True)`` has the same columns as ``Regime.make_env(...)``.

:data:`FEW_DEMOS` (plain Hopper-v5 with 2 demonstrations) is the regime the study uses for its confusing-regime
table; :data:`COPYCAT` holds the expert's actions for 4 steps at frame skip 1, the classic copycat set-up.
``benchmarks/confusing_regime.py`` measures both (BC with and without the previous action, paired over training
seeds); the measured returns are on the remedies results page (``results/remedies/RESULTS.md``).

Example
-------
Two short demonstrations with the expert's action held for 4 steps, and the learner's environment:

>>> import numpy as np
>>> from deconf.il.expert import load_expert
>>> from deconf.il.regimes import Regime, generate_regime_demonstrations
>>> regime = Regime(repeat=4, max_episode_steps=12, n_demos=2)
>>> demos = generate_regime_demonstrations(load_expert(), regime)
>>> demos.observations.shape, demos.actions.shape
((24, 11), (24, 3))
>>> bool((demos.actions[1:4] == demos.actions[0]).all())      # held between decision steps
True
>>> demos.inputs(prev_action=True).shape                       # [x, previous applied action]
(24, 14)
>>> env = regime.make_env(prev_action=True)
>>> env.observation_space.shape
(14,)
>>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from deconf.il.demonstrations import Demonstrations
from deconf.il.envs import DropObservationDims, PreviousActionObservation, validate_dims
from deconf.il.validation import check_actions, check_flag, check_int, check_number, check_policy, check_seed

#: Per-dim std of the bundled expert's Hopper-v5 states (10 episodes, reset seeds 0..9): the noise scale.
HOPPER_STATE_STD = np.array([0.1865, 0.0786, 0.1282, 0.3093, 0.6056, 0.5807, 1.4641, 1.1216, 2.0753, 3.1867,
                             5.4267])


class ActionRepeat(gym.Wrapper):
    """Apply the agent's action only every ``repeat`` steps (counted from reset) and hold it in between.

    At steps ``t = 0, r, 2r, ...`` the given action (clipped to the action space) becomes the held action; at
    the other steps the given action is ignored. ``info["applied_action"]`` is the action applied at the step.

    Parameters
    ----------
    env : gymnasium.Env
        Environment with a Box action.
    repeat : int
        r >= 1 (1: every action applied, the wrapper is transparent).
    """

    def __init__(self, env: gym.Env, repeat: int) -> None:
        super().__init__(env)
        self.repeat = check_int(repeat, "repeat", minimum=1)
        self._t = 0
        self._held: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._t, self._held = 0, None
        return self.env.reset(**kwargs)

    @property
    def decision_step(self) -> bool:
        """True if the next ``step`` applies the given action (a decision time)."""
        return self._t % self.repeat == 0

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        space = self.env.action_space
        if self.decision_step or self._held is None:
            self._held = np.clip(np.asarray(action, dtype=space.dtype).reshape(space.shape), space.low, space.high)
        self._t += 1
        obs, reward, terminated, truncated, info = self.env.step(self._held)
        info = dict(info)
        info["applied_action"] = self._held.copy()
        return obs, reward, terminated, truncated, info


class ObservationNoise(gym.ObservationWrapper):
    """Add Gaussian noise ``N(0, diag(std^2))`` to a flat Box observation; the clean one is in the info.

    The noise generator is reseeded by ``reset(seed=s)`` (a stream derived from ``s``), so an episode's noise
    is a function of its reset seed; ``reset()`` without a seed continues the stream.
    ``info["clean_observation"]`` holds the noise-free observation after ``reset`` and every ``step``.

    Parameters
    ----------
    env : gymnasium.Env
        Environment with a Box observation (p,).
    std : float or array-like of shape (p,)
        Noise std per dim (0 disables a dim's noise).
    """

    _STREAM = 0x0B5E

    def __init__(self, env: gym.Env, std: float | Sequence[float] | np.ndarray) -> None:
        super().__init__(env)
        p = env.observation_space.shape[0]
        arr = np.asarray(std)
        if arr.dtype.kind not in "fiu":
            raise TypeError(f"std must be a number or {p} numbers (one per observation dim); got {std!r}")
        if arr.ndim > 1 or (arr.ndim == 1 and len(arr) != p):
            raise ValueError(f"std must be a number or have one entry per observation dim ({p} for "
                             f"{getattr(env.spec, 'id', 'this env')}); got shape {arr.shape}")
        std = np.broadcast_to(arr.astype(np.float64), (p,)).copy()
        if np.any(std < 0) or not np.all(np.isfinite(std)):
            raise ValueError("noise std must be finite and >= 0")
        self.std = std
        self._rng = np.random.default_rng(self._STREAM)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), self._STREAM])
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["clean_observation"] = np.asarray(obs).copy()
        return self.observation(obs), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["clean_observation"] = np.asarray(obs).copy()
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation)
        noise = self._rng.standard_normal(obs.shape) * self.std
        return (obs + noise).astype(obs.dtype, copy=False)


class PreviousAppliedAction(PreviousActionObservation):
    """:class:`~deconf.il.envs.PreviousActionObservation` that appends the action actually applied.

    Inside :class:`ActionRepeat` the agent's action is ignored between decision steps; the appended previous
    action is then the held one (``info["applied_action"]``), as in demonstrations recorded in the regime.
    """

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        a = np.asarray(info.get("applied_action", action), dtype=self._prev.dtype).reshape(self._prev.shape)
        self._prev = np.clip(a, self._act_low, self._act_high)
        return self.observation(obs), reward, terminated, truncated, info


@dataclass(frozen=True)
class Regime:
    """A Hopper-v5 setting for causal-confusion experiments.

    Parameters
    ----------
    repeat : int
        The expert acts every ``repeat`` steps and holds its action in between (1: every step).
    noise : float
        Observation noise std as a fraction of each dim's scale (``noise_scale``); 0: clean.
    noise_scale : array-like of shape (p,)
        Per-dim scale, one entry per observation dim of ``env_id`` (default: :data:`HOPPER_STATE_STD`, Hopper-v5's
        11 dims). With noise on another env, pass that env's scale, e.g. ``noise_scale=demos.observations.std(0)``
        of its expert demonstrations, or ``noise=1.0, noise_scale=<the absolute per-dim noise std>``.
    drop_dims : tuple of int
        0-based state dims the learner does not observe (the paper's "3rd" dim = index 2).
    env_id : str
        Gymnasium id.
    frame_skip : int
        MuJoCo steps per env step (Hopper-v5's default 4; the bundled expert was trained at 4).
    max_episode_steps : int, optional
        Time limit (default: the env's, 1000).
    learner_repeat : bool
        Also hold the learner's actions for ``repeat`` steps at test time (default: the learner acts every step).
        Then the learner controls at the expert's rate while the demonstrations are logged every step (logging
        rate ``repeat`` times the control rate), and its previous-action input is the held (applied) action.
    n_demos : int
        Demonstration episodes :func:`generate_regime_demonstrations` makes by default.
    """

    repeat: int = 1
    noise: float = 0.0
    noise_scale: tuple[float, ...] = tuple(HOPPER_STATE_STD.tolist())
    drop_dims: tuple[int, ...] = ()
    env_id: str = "Hopper-v5"
    frame_skip: int = 4
    max_episode_steps: int | None = None
    learner_repeat: bool = False
    n_demos: int = 25

    def __post_init__(self) -> None:
        check_int(self.repeat, "repeat", minimum=1)
        check_number(self.noise, "noise", minimum=0.0)
        scale = np.asarray(self.noise_scale)
        if scale.dtype.kind not in "fiu" or scale.ndim != 1 or len(scale) == 0:
            raise ValueError(f"noise_scale must be one number per observation dim; got {self.noise_scale!r}")
        if not (np.isfinite(scale).all() and (scale >= 0).all()):
            raise ValueError("noise_scale must be finite and >= 0")
        object.__setattr__(self, "noise_scale", tuple(float(v) for v in scale))
        if not isinstance(self.env_id, str):
            raise TypeError(f"env_id must be a gymnasium id (str); got {self.env_id!r}")
        if (self.noise > 0 and self.env_id != "Hopper-v5"
                and np.array_equal(self.noise_scale, HOPPER_STATE_STD)):
            raise ValueError(
                f"Regime(env_id={self.env_id!r}, noise={self.noise}) would scale the noise by Hopper-v5's state std "
                "(the default noise_scale, HOPPER_STATE_STD: 11 dims); give the noise scale of "
                f"{self.env_id}'s observation, one entry per dim: noise_scale=<per-dim std of its states> (e.g. "
                "demos.observations.std(0) of its expert demonstrations)")
        if isinstance(self.drop_dims, (str, bytes)) or not hasattr(self.drop_dims, "__iter__"):
            raise TypeError(f"drop_dims must be a tuple of 0-based dims; got {self.drop_dims!r}")
        for d in self.drop_dims:
            check_int(d, "drop_dims", minimum=0)
        object.__setattr__(self, "drop_dims", tuple(int(d) for d in self.drop_dims))
        if len(set(self.drop_dims)) != len(self.drop_dims):
            raise ValueError(f"drop_dims repeats a dim: {self.drop_dims}")
        check_int(self.frame_skip, "frame_skip", minimum=1)
        check_int(self.max_episode_steps, "max_episode_steps", minimum=1, allow_none=True)
        check_flag(self.learner_repeat, "learner_repeat")
        check_int(self.n_demos, "n_demos", minimum=1)

    @property
    def noise_std(self) -> np.ndarray:
        """Absolute noise std per state dim, (p,)."""
        return self.noise * np.asarray(self.noise_scale, dtype=np.float64)

    def _base(self, repeat: bool) -> gym.Env:
        kw: dict[str, Any] = {} if self.frame_skip == 4 else {"frame_skip": self.frame_skip}
        if self.max_episode_steps is not None:
            kw["max_episode_steps"] = self.max_episode_steps
        env = gym.make(self.env_id, **kw)
        if repeat and self.repeat > 1:
            env = ActionRepeat(env, self.repeat)
        if self.noise > 0:
            p = env.observation_space.shape[0]
            if len(self.noise_scale) != p:
                env.close()
                raise ValueError(f"noise_scale has {len(self.noise_scale)} entries but {self.env_id} observes {p} "
                                 f"dims; pass noise_scale with one entry per observation dim")
            env = ObservationNoise(env, self.noise_std)
        return env

    def make_expert_env(self) -> gym.Env:
        """The expert's env: action repeat and noise; the expert reads ``info["clean_observation"]`` if noisy."""
        return self._base(repeat=True)

    def make_env(self, prev_action: bool = False, drop_dims: Sequence[int] | None = None, **_: Any) -> gym.Env:
        """The learner's env: observation ``[x, prev_action]`` with x the (noisy) kept state.

        ``drop_dims`` overrides the regime's; the previous action is the learner's own (zeros after reset).
        """
        check_flag(prev_action, "prev_action")
        env = self._base(repeat=self.learner_repeat)
        drop = self.drop_dims if drop_dims is None else tuple(drop_dims)
        if drop:
            env = DropObservationDims(env, validate_dims(drop, env.observation_space.shape[0]))
        if prev_action:
            env = PreviousAppliedAction(env)
        return env

    def oracle(self) -> Regime:
        """The same physics and expert hold, with a clean full state (oracle BC's regime)."""
        return replace(self, noise=0.0, drop_dims=())


#: The confusing regime: plain Hopper-v5 (frame_skip 4, clean full state) with 2 demonstrations.
FEW_DEMOS = Regime(n_demos=2)
#: The held-action copycat regime: frame_skip 1, the expert's action held 4 steps (its training rate), 4000-step
#: episodes, 2 demonstrations.
COPYCAT = Regime(frame_skip=1, repeat=4, max_episode_steps=4000, n_demos=2)


def rollout_expert(expert: Any, regime: Regime, seed: int) -> dict[str, np.ndarray]:
    """One expert episode in ``regime.make_expert_env()`` from ``reset(seed=seed)``.

    The expert sees the clean full state; rows hold the observed (noisy) state and the applied action.

    Returns
    -------
    dict with ``observations`` (T, p), ``clean_observations`` (T, p), ``actions`` (T, a), ``rewards`` (T,)
    """
    act = check_policy(expert, "expert")
    if not isinstance(regime, Regime):
        raise TypeError(f"regime must be a Regime; got {type(regime).__name__}")
    seed = check_seed(seed)
    env = regime.make_expert_env()
    try:
        space = env.action_space
        obs, info = env.reset(seed=int(seed))
        observations, clean, actions, rewards = [], [], [], []
        while True:
            x = info.get("clean_observation", obs)
            a = np.clip(np.asarray(check_actions(act(np.asarray(x)[None]), 1, space.shape, "expert"),
                                   dtype=space.dtype).reshape(space.shape), space.low, space.high)
            nobs, r, term, trunc, info2 = env.step(a)
            observations.append(np.asarray(obs))
            clean.append(np.asarray(x))
            actions.append(np.asarray(info2.get("applied_action", a)))
            rewards.append(float(r))
            obs, info = nobs, info2
            if term or trunc:
                break
    finally:
        env.close()
    return {"observations": np.asarray(observations), "clean_observations": np.asarray(clean),
            "actions": np.asarray(actions), "rewards": np.asarray(rewards, dtype=np.float64)}


def generate_regime_demonstrations(expert: Any, regime: Regime, n_episodes: int | None = None, *, seed: int = 0,
                                   clean: bool = False) -> Demonstrations:
    """Roll out the expert in the regime for episodes with reset seeds ``seed .. seed + n_episodes - 1``.

    Parameters
    ----------
    expert : object with ``predict`` or callable
        Deterministic policy on the clean full state, (1, p) -> (1, a).
    regime : Regime
    n_episodes : int, optional
        Default ``regime.n_demos``.
    seed : int
    clean : bool
        Store the clean observations instead of the observed (noisy) ones (diagnostics, oracle BC).

    Returns
    -------
    Demonstrations
        ``observations``: what the learner observes (full width; ``dropped_dims`` = the regime's), ``actions``:
        the applied actions, so ``prev_actions`` equals the learner env's previous-action columns. Not cached:
        the episodes are rolled out on every call.
    """
    check_policy(expert, "expert")
    if not isinstance(regime, Regime):
        raise TypeError(f"regime must be a Regime; got {type(regime).__name__}")
    n_episodes = regime.n_demos if n_episodes is None else check_int(n_episodes, "n_episodes", minimum=1)
    seed = check_seed(seed)
    check_flag(clean, "clean")
    obs, acts, rews, ids = [], [], [], []
    for i in range(n_episodes):
        ep = rollout_expert(expert, regime, seed + i)
        obs.append(ep["clean_observations"] if clean else ep["observations"])
        acts.append(ep["actions"])
        rews.append(ep["rewards"])
        ids.append(np.full(len(ep["rewards"]), i, dtype=np.int64))
    return Demonstrations(np.concatenate(obs), np.concatenate(acts), np.concatenate(rews), np.concatenate(ids),
                          seed + np.arange(n_episodes, dtype=np.int64),
                          dropped_dims=() if clean else regime.drop_dims)


def expert_returns(expert: Any, regime: Regime, n_episodes: int, *, seed: int = 10_000) -> np.ndarray:
    """(n,) the expert's returns in the regime, episode j from ``reset(seed=seed + j)``."""
    check_int(n_episodes, "n_episodes", minimum=1)
    seed = check_seed(seed)
    return np.asarray([rollout_expert(expert, regime, seed + j)["rewards"].sum() for j in range(n_episodes)])
