"""A lean synchronous vector env for evaluation rollouts: lock-step sub-envs, no autoreset, no infos.

Same stepping and seeding as ``gymnasium.vector.SyncVectorEnv(..., autoreset_mode=AutoresetMode.DISABLED)``
(finished sub-envs are reset explicitly with ``reset(seed=[...], options={"reset_mask": done})``), so the
same seeds give the same numbers, but it skips the per-step work rollouts never read: merging every
sub-env's info dict, the autoreset bookkeeping and batching through the space utilities. Info dicts are
returned empty. It is a :class:`gymnasium.vector.VectorEnv`, so vector wrappers
(:class:`~deconf.il.envs.VectorSubstituteObservation`) wrap it as they wrap ``SyncVectorEnv``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space


class LeanVectorEnv(VectorEnv):
    """Sub-envs ``env_fns[i]()`` stepped in a plain loop; observations (num_envs, q) in one array.

    Parameters
    ----------
    env_fns : sequence of callables
        Each builds one env with a flat Box observation and a Box action.

    Attributes
    ----------
    envs : list of gymnasium.Env
        The sub-envs (e.g. to read their true state).

    Examples
    --------
    The same seeds give the same observations as gymnasium's ``SyncVectorEnv``:

    >>> import gymnasium as gym
    >>> import numpy as np
    >>> from gymnasium.vector import AutoresetMode, SyncVectorEnv
    >>> import deconf.il.copycat  # registers deconf/Copycat-v0
    >>> from deconf.il.vector_env import LeanVectorEnv
    >>> fns = [lambda: gym.make("deconf/Copycat-v0")] * 3
    >>> lean = LeanVectorEnv(fns)
    >>> sync = SyncVectorEnv(fns, autoreset_mode=AutoresetMode.DISABLED)
    >>> obs, infos = lean.reset(seed=[0, 1, 2])
    >>> obs.shape, infos, np.array_equal(obs, sync.reset(seed=[0, 1, 2])[0])
    ((3, 2), {}, True)
    >>> actions = np.zeros((3, 1), dtype=np.float32)
    >>> obs, rewards, terminated, truncated, infos = lean.step(actions)
    >>> np.array_equal(obs, sync.step(actions)[0]), rewards.shape
    (True, (3,))
    >>> obs, _ = lean.reset(seed=[5, None, None], options={"reset_mask": np.array([True, False, False])})
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]) -> None:
        fns = list(env_fns) if not callable(env_fns) else None
        if not fns or not all(callable(fn) for fn in fns):
            raise TypeError("env_fns must be a non-empty sequence of callables that make an env")
        self.envs = [fn() for fn in fns]
        bad = [i for i, e in enumerate(self.envs) if not isinstance(e, gym.Env)]
        if bad:
            raise TypeError(f"env_fns[{bad[0]}] returned {type(self.envs[bad[0]]).__name__}, not a gymnasium.Env")
        if any(e.observation_space != self.envs[0].observation_space or e.action_space != self.envs[0].action_space
               for e in self.envs[1:]):
            raise ValueError("env_fns must make envs with one observation space and one action space")
        self.num_envs = len(self.envs)
        first = self.envs[0]
        self.single_observation_space, self.single_action_space = first.observation_space, first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**getattr(first, "metadata", {}), "autoreset_mode": AutoresetMode.DISABLED}
        self.spec = first.spec
        self.render_mode = None
        self._obs = np.zeros((self.num_envs, *self.single_observation_space.shape),
                             dtype=self.single_observation_space.dtype)

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all sub-envs, or only those with ``options["reset_mask"][i]`` (a bool array (num_envs,))."""
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} sub-envs")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        for i in np.flatnonzero(mask):
            self._obs[i], _ = self.envs[i].reset(seed=seeds[i], options=options or None)
        return self._obs.copy(), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every sub-env with its row of ``actions`` (num_envs, a); infos are not collected."""
        rew = np.zeros(self.num_envs)
        term = np.zeros(self.num_envs, dtype=bool)
        trunc = np.zeros(self.num_envs, dtype=bool)
        for i, env in enumerate(self.envs):
            self._obs[i], rew[i], term[i], trunc[i], _ = env.step(actions[i])
        return self._obs.copy(), rew, term, trunc, {}

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()
