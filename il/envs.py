"""Observation wrappers that build the imitation learner's input ``[x, prev_action, z]``.

* :class:`DropObservationDims` removes state dims (they become unobserved confounders).
* :class:`PreviousActionObservation` appends the previous action (an observed confounder).
* :class:`SubstituteObservation` appends a substitute confounder ``z = substitution.transform(x)``.

:func:`make_env` composes them in the order the policy input is laid out everywhere in deconf
(:meth:`deconf.il.demonstrations.Demonstrations.inputs` builds the same columns from demonstrations).

References
----------
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning".
Wang & Blei 2019, "The Blessings of Multiple Causes".

Examples
--------
Hopper-v5 with the thigh angle (index 2) hidden and the previous action appended: 10 state dims and 3 actions.

>>> import numpy as np
>>> from deconf.il.envs import make_env
>>> env = make_env("Hopper-v5", drop_dims=(2,), prev_action=True)
>>> env.observation_space.shape
(13,)
>>> obs, info = env.reset(seed=0)
>>> obs[-3:].tolist()  # no previous action yet
[0.0, 0.0, 0.0]
>>> obs, reward, terminated, truncated, info = env.step(np.array([0.5, -2.0, 0.0], dtype=np.float32))
>>> obs[-3:].tolist()  # the action taken, clipped to the action space
[0.5, -1.0, 0.0]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv, VectorObservationWrapper
from gymnasium.vector.utils import batch_space

from deconf.il.hidden_dims import validate_dims


class Substitution(Protocol):
    """Anything that maps observed rows to substitute confounders (e.g. :class:`deconf.Substitution`).

    A *sequential* one (``sequential = True``: a sequence model's substitution, or the history control) also has
    ``filter(num_envs)``, an online filter (``reset(env_mask)``, ``step(x, env_mask) -> z``) that the wrappers
    below reset with the episode and step once per observation, so z_t depends on the episode's past only.
    """

    latent_dim: int

    def transform(self, x: np.ndarray) -> np.ndarray:  # (m, p) -> (m, k)
        ...


def is_sequential(substitution: Any) -> bool:
    """True when ``substitution``'s z_t depends on the episode's past (it provides ``filter(num_envs)``).

    Examples
    --------
    >>> import deconf
    >>> from deconf.il.envs import is_sequential
    >>> from deconf.testing import lgssm_data
    >>> data = lgssm_data(2, 20, p=3, k=1, seed=0)
    >>> static = deconf.substitute(data.x, "ppca", 1, check=False)
    >>> seq = deconf.substitute(data.x, "lgssm", 1, episode_starts=data.episode_starts, check=False, max_iter=3)
    >>> is_sequential(static), is_sequential(seq)
    (False, True)
    """
    return bool(getattr(substitution, "sequential", False))


def _box(low: np.ndarray, high: np.ndarray, dtype: Any) -> spaces.Box:
    return spaces.Box(low=np.asarray(low, dtype=dtype), high=np.asarray(high, dtype=dtype), dtype=dtype)


def _flat_box(space: spaces.Space, what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise TypeError(f"{what} must be a 1-d gymnasium.spaces.Box, got {space}")
    return space


class DropObservationDims(gym.ObservationWrapper):
    """Remove state dims from a flat Box observation.

    Indices are 0-based. The paper (de Haan et al. 2019) and the study's tables name Hopper dims 1-based: the
    "2nd" dim is index 1 (torso angle), the "3rd" is index 2 (thigh angle), "3rd and 4th" are indices ``(2, 3)``.

    Parameters
    ----------
    env : gymnasium.Env
        Environment with a ``Box`` observation of shape (p,).
    dims : sequence of int
        0-based indices to remove; the observation becomes shape (p - len(dims),).

    Attributes
    ----------
    dims : tuple of int
        Sorted dropped indices.
    kept_dims : tuple of int
        Sorted kept indices, so ``new_obs = obs[kept_dims]``.

    Raises
    ------
    ValueError
        If a dim is out of range, duplicated, or all dims would be dropped.

    Examples
    --------
    >>> import gymnasium as gym
    >>> from deconf.il.envs import DropObservationDims
    >>> env = DropObservationDims(gym.make("Hopper-v5"), (2, 3))
    >>> env.observation_space.shape, env.kept_dims[:4]
    ((9,), (0, 1, 4, 5))
    """

    def __init__(self, env: gym.Env, dims: Sequence[int]) -> None:
        super().__init__(env)
        box = _flat_box(env.observation_space, "observation_space")
        p = box.shape[0]
        self.dims = validate_dims(dims, p)
        self.kept_dims = tuple(i for i in range(p) if i not in self.dims)
        self._keep = np.asarray(self.kept_dims, dtype=np.intp)
        self.observation_space = _box(box.low[self._keep], box.high[self._keep], box.dtype)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation)[self._keep]


class PreviousActionObservation(gym.ObservationWrapper):
    """Append the previous action to a flat Box observation; zeros right after ``reset``.

    The recorded action is clipped to the action space's bounds (what a MuJoCo actuator applies), so the
    observation always lies in ``observation_space``. The observation returned by ``step(a_t)`` is
    ``[obs_{t+1}, clip(a_t)]``, so the policy at time t+1 sees the action it took at time t.

    Parameters
    ----------
    env : gymnasium.Env
        Environment with a Box observation (p,) and a Box action (a,).

    Examples
    --------
    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import deconf.il.copycat  # registers deconf/Copycat-v0, a plant without MuJoCo
    >>> from deconf.il.envs import PreviousActionObservation
    >>> env = PreviousActionObservation(gym.make("deconf/Copycat-v0"))
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape, float(obs[-1])
    ((3,), 0.0)
    >>> obs, *_ = env.step(np.array([0.25], dtype=np.float32))
    >>> float(obs[-1])
    0.25
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        obs = _flat_box(env.observation_space, "observation_space")
        act = _flat_box(env.action_space, "action_space")
        self._act_low, self._act_high = act.low, act.high
        dtype = np.result_type(obs.dtype, np.float32)
        self._prev = np.zeros(act.shape, dtype=dtype)
        self.observation_space = _box(
            np.concatenate([obs.low, act.low]), np.concatenate([obs.high, act.high]), dtype
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self._prev = np.zeros_like(self._prev)
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        a = np.clip(np.asarray(action, dtype=self._prev.dtype).reshape(self._prev.shape),
                    self._act_low, self._act_high)
        self._prev = a
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(observation, dtype=self._prev.dtype), self._prev])


class SubstituteObservation(gym.ObservationWrapper):
    """Append substitute confounders ``z = substitution.transform(obs[base_dims][None])[0]`` at every step.

    Parameters
    ----------
    env : gymnasium.Env
        Environment with a Box observation (q,).
    substitution : Substitution
        Object with ``transform(x) -> z`` mapping (m, p) -> (m, k), and ``latent_dim`` (k).
    base_dims : sequence of int, optional
        Which observation columns the factor model sees (p of them); all q by default. With
        :class:`PreviousActionObservation` inside, pass the state columns only: the factor model is fit
        on the kept state dims, not on the previous action.

    Notes
    -----
    The new observation is (q + k,) with unbounded ``z`` bounds. A sequential substitution is filtered online:
    its filter is reset with the env, and each observation is one filter step.

    Examples
    --------
    A substitution fitted on the kept state (here on stand-in rows of Hopper's width) appends its z:

    >>> import numpy as np
    >>> import deconf
    >>> from deconf.il.envs import SubstituteObservation, make_env
    >>> sub = deconf.substitute(np.random.default_rng(0).normal(size=(50, 10)), "ppca", 2, check=False)
    >>> env = SubstituteObservation(make_env("Hopper-v5", drop_dims=(2,), prev_action=True), sub, base_dims=range(10))
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape, np.allclose(obs[-2:], sub.transform(obs[None, :10])[0])
    ((15,), True)
    """

    def __init__(self, env: gym.Env, substitution: Substitution,
                 base_dims: Sequence[int] | None = None) -> None:
        _check_substitution(substitution)
        super().__init__(env)
        box = _flat_box(env.observation_space, "observation_space")
        q = box.shape[0]
        if base_dims is None:
            base = tuple(range(q))
        else:
            base = tuple(int(d) for d in base_dims)
            for d in base:
                if not 0 <= d < q:
                    raise ValueError(f"base dim {d} out of range for an observation of width {q}")
            if len(set(base)) != len(base) or not base:
                raise ValueError(f"base_dims must be non-empty and without duplicates, got {tuple(base_dims)}")
        self.substitution = substitution
        self.base_dims = base
        self._base = np.asarray(base, dtype=np.intp)
        k = getattr(substitution, "latent_dim", None)
        if k is None:
            k = np.asarray(substitution.transform(np.zeros((1, len(base))))).shape[-1]
        self.latent_dim = int(k)
        dtype = np.result_type(box.dtype, np.float32)
        inf = np.full(self.latent_dim, np.inf)
        self.observation_space = _box(np.concatenate([box.low, -inf]), np.concatenate([box.high, inf]), dtype)
        self._filter = substitution.filter(1) if is_sequential(substitution) else None
        # a model whose transition takes controls is given the action applied since the previous observation
        self._last_action = _initial_controls(substitution, env, 1)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if self._filter is not None:
            self._filter.reset()
        if self._last_action is not None:
            self._last_action[:] = 0.0  # (not read at an episode's first step)
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        if self._last_action is not None:
            self._last_action = _applied(action, self.env.action_space, 1)
        return super().step(action)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation, dtype=self.observation_space.dtype)
        x = obs[self._base][None]
        if self._filter is not None:
            z = self._filter.step(x, **({} if self._last_action is None else {"controls": self._last_action}))
        else:
            z = self.substitution.transform(x)
        z = np.asarray(z, dtype=obs.dtype)
        if z.shape != (1, self.latent_dim):
            raise ValueError(f"substitution.transform returned shape {z.shape}, expected (1, {self.latent_dim})")
        return np.concatenate([obs, z[0]])


class VectorSubstituteObservation(VectorObservationWrapper):
    """Batched :class:`SubstituteObservation` for a vector env: one ``transform`` call per step for all sub-envs.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        Sub-env observations (q,), batched (num_envs, q).
    substitution : Substitution
        ``transform`` maps (num_envs, p) -> (num_envs, k); a sequential one is filtered online, one
        ``filter(num_envs)`` for all sub-envs.
    base_dims : sequence of int, optional
        Observation columns the factor model sees (all q by default).

    Notes
    -----
    A sequential substitution's filter is reset with the sub-envs: ``reset(options={"reset_mask": m})`` resets
    and steps only the sub-envs in ``m``; the others keep their filter state and their last z (the vector env
    returns their previous observation unchanged).

    Examples
    --------
    >>> import numpy as np
    >>> import deconf
    >>> from deconf.il.envs import VectorSubstituteObservation, make_env
    >>> from deconf.il.vector_env import LeanVectorEnv
    >>> sub = deconf.substitute(np.random.default_rng(0).normal(size=(50, 10)), "ppca", 2, check=False)
    >>> venv = LeanVectorEnv([lambda: make_env("Hopper-v5", drop_dims=(2,), prev_action=True)] * 2)
    >>> obs, _ = VectorSubstituteObservation(venv, sub, base_dims=range(10)).reset(seed=[0, 1])
    >>> obs.shape  # two sub-envs, [x, prev_action, z]
    (2, 15)
    """

    def __init__(self, env: VectorEnv, substitution: Substitution, base_dims: Sequence[int] | None = None) -> None:
        super().__init__(env)
        single = SubstituteObservation(_SpaceOnly(env.single_observation_space, env.single_action_space), substitution,
                                       base_dims)
        self.substitution, self.latent_dim = substitution, single.latent_dim
        self._base = single._base
        self.single_observation_space = single.observation_space
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)
        self._filter = substitution.filter(env.num_envs) if is_sequential(substitution) else None
        self._step_mask: np.ndarray | None = None
        self._last_actions = _initial_controls(substitution, env, env.num_envs)

    def step(self, actions: Any) -> tuple[np.ndarray, Any, Any, Any, dict[str, Any]]:
        if self._last_actions is not None:
            self._last_actions = _applied(actions, self.env.single_action_space, self.num_envs)
        return super().step(actions)

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if self._filter is not None:
            mask = None if not options or options.get("reset_mask") is None else np.asarray(options["reset_mask"], bool)
            self._filter.reset(mask)
            self._step_mask = mask
        return super().reset(seed=seed, options=options)

    def observations(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, dtype=self.single_observation_space.dtype)
        x = obs[:, self._base]
        if self._filter is not None:
            kw = {} if self._last_actions is None else {"controls": self._last_actions}
            z, self._step_mask = self._filter.step(x, self._step_mask, **kw), None
        else:
            z = self.substitution.transform(x)
        z = np.asarray(z, dtype=obs.dtype)
        if z.shape != (obs.shape[0], self.latent_dim):
            raise ValueError(f"substitution.transform returned shape {z.shape}, expected ({obs.shape[0]}, {self.latent_dim})")
        return np.concatenate([obs, z], axis=1)


def _applied(actions: Any, space: Any, num_envs: int) -> np.ndarray:
    """The actions as the env applies them, (num_envs, a): clipped to a Box action space (as the demonstrations
    record them), the controls a model with ``inputs="controls"`` was fitted on."""
    a = np.asarray(actions, dtype=np.float64).reshape(num_envs, -1)
    if isinstance(space, spaces.Box):
        a = np.clip(a, space.low.reshape(1, -1), space.high.reshape(1, -1))
    return a


def _initial_controls(substitution: Any, env: Any, num_envs: int) -> np.ndarray | None:
    """Zeros (num_envs, action dim) for a substitution whose model's transition takes controls (the actions), else
    None; refuses a model whose control width is not the env's action width."""
    model = getattr(substitution, "model", None)
    if not getattr(model, "uses_controls", False):
        return None
    space = getattr(env, "single_action_space", None) or env.action_space
    width = int(np.prod(space.shape)) if getattr(space, "shape", None) else 1
    if width != model.n_controls_:
        raise ValueError(f"the substitution's model takes controls of width {model.n_controls_}, but the env's actions "
                         f"have {width}: fit it with the actions as controls")
    return np.zeros((num_envs, width))


class _SpaceOnly(gym.Env):
    """A stand-in env that only carries an observation space (to reuse a wrapper's space logic)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space | None = None) -> None:
        self.observation_space = observation_space
        self.action_space = spaces.Discrete(1) if action_space is None else action_space


def _check_substitution(substitution: Any, name: str = "substitution") -> None:
    """A substitution needs ``transform``; a sequential one also ``filter`` (None passes)."""
    if substitution is None:
        return
    if not callable(getattr(substitution, "transform", None)):
        raise TypeError(f"{name} must have a transform(x) method (e.g. a deconf.Substitution), "
                        f"got {type(substitution).__name__}")
    if is_sequential(substitution) and not callable(getattr(substitution, "filter", None)):
        raise TypeError(f"{name} is sequential but has no filter(num_envs) method for online use")


def append_z(substitution: Substitution | None, base_dims: Sequence[int] | None = None):
    """A ``wrap_vector`` for :func:`~deconf.il.evaluate.evaluate` and the interventions: ``venv ->
    VectorSubstituteObservation(venv, substitution, base_dims)`` (z for all sub-envs in one batch); None when
    ``substitution`` is None.

    Examples
    --------
    >>> import numpy as np
    >>> import deconf
    >>> from deconf.il.envs import append_z
    >>> sub = deconf.substitute(np.random.default_rng(0).normal(size=(50, 10)), "ppca", 2, check=False)
    >>> wrap = append_z(sub, range(10))  # e.g. evaluate(policy, make_env_fn, wrap_vector=wrap)
    >>> callable(wrap), append_z(None) is None
    (True, True)
    """
    if substitution is None:
        return None
    _check_substitution(substitution)
    if base_dims is not None:
        base_dims = list(base_dims)
        if any(isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0 for d in base_dims):
            raise ValueError(f"base_dims must be non-negative integers, got {base_dims!r}")
    return lambda venv: VectorSubstituteObservation(venv, substitution, base_dims)


def make_env(
    env_id: str = "Hopper-v5",
    drop_dims: Sequence[int] = (),
    prev_action: bool = False,
    substitution: Substitution | None = None,
    **make_kwargs: Any,
) -> gym.Env:
    """Make an environment whose observation is the policy input ``[x, prev_action, z]``.

    Parameters
    ----------
    env_id : str
        Gymnasium id (``"Hopper-v5"``, or ``"deconf/Copycat-v0"`` once :mod:`deconf.il.copycat` is imported).
    drop_dims : sequence of int
        0-based state dims to remove (paper's "3rd" dim = index 2); ``x`` is the kept state, (p,).
    prev_action : bool
        Append the previous action (a,), zeros after reset.
    substitution : Substitution, optional
        Append ``z = substitution.transform(x)`` (k,), computed from the kept state ``x`` only.
    **make_kwargs
        Passed to :func:`gymnasium.make` (e.g. ``max_episode_steps``).

    Returns
    -------
    gymnasium.Env
        Observation of shape (p + a * prev_action + k,).

    Examples
    --------
    >>> from deconf.il.envs import make_env
    >>> make_env("Hopper-v5").observation_space.shape, make_env("Hopper-v5", drop_dims=(1,)).observation_space.shape
    ((11,), (10,))
    >>> make_env("Hopper-v5", drop_dims=(2, 3), prev_action=True, max_episode_steps=100).spec.max_episode_steps
    100
    """
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a gymnasium id (a non-empty str), got {env_id!r}")
    if not isinstance(prev_action, (bool, np.bool_)):
        raise TypeError(f"prev_action must be True or False, got {prev_action!r}")
    _check_substitution(substitution)
    env = gym.make(env_id, **make_kwargs)
    if drop_dims:
        drop_dims = validate_dims(drop_dims, env.observation_space.shape[0], "drop_dims")
    return wrap_input(env, drop_dims, prev_action, substitution)


def wrap_input(env: gym.Env, hidden: Sequence[int] = (), prev_action: bool = False, substitution: Any = None
               ) -> gym.Env:
    """``env`` (full observations (p,)) wrapped to the policy input ``[x, prev_action, z]``: the ``hidden`` dims
    dropped (:class:`DropObservationDims`), the previous action appended (:class:`PreviousActionObservation`), and
    with ``substitution`` its z of x (:class:`SubstituteObservation`, reading the p' kept columns). The one place
    these wrappers are stacked (:func:`make_env` and :meth:`deconf.il.input_layout.InputLayout.wrap` call it).

    Raises ``TypeError`` if ``env`` is not a ``gymnasium.Env``, ``prev_action`` is not True or False, or
    ``substitution`` has no ``transform``; ``ValueError`` for ``hidden`` dims the observation cannot drop."""
    from deconf.il.validation import check_flag

    if not isinstance(env, gym.Env):
        raise TypeError(f"env must be a gymnasium.Env (e.g. gymnasium.make(...)); got {type(env).__name__}")
    check_flag(prev_action, "prev_action")
    _check_substitution(substitution)
    if hidden is not None and not (hasattr(hidden, "__len__") and len(hidden) == 0):  # arrays too; () hides none
        env = DropObservationDims(env, hidden)
    p = env.observation_space.shape[0]
    if prev_action:
        env = PreviousActionObservation(env)
    if substitution is not None:
        env = SubstituteObservation(env, substitution, base_dims=range(p))
    return env
