"""Expert demonstrations: generated once with a deterministic expert, stored as a local Minari dataset.

Episode ``i`` starts from ``reset(seed=seed + i)``; the full clean observations are stored, and
dropping dims (unobserved confounders) or appending the previous action happens afterwards with
:meth:`Demonstrations.inputs`, column for column as :func:`deconf.il.envs.make_env` does online.
Nothing is ever downloaded: datasets are written and read under a local root (``root`` argument, else
``$MINARI_DATASETS_PATH``, else ``~/.cache/deconf/datasets``).

References
----------
Younis et al. 2024, "Minari" (Farama Foundation).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from deconf.il.envs import Substitution, validate_dims

DEFAULT_ROOT = Path("~/.cache/deconf/datasets")


@dataclass(frozen=True)
class Demonstrations:
    """Expert transitions, concatenated over episodes (N rows; no next observations).

    Attributes
    ----------
    observations : numpy.ndarray of shape (N, p)
        Full clean observations (p = 11 on Hopper).
    actions : numpy.ndarray of shape (N, a)
        Expert actions (clipped to the action space).
    rewards : numpy.ndarray of shape (N,)
    episode_ids : numpy.ndarray of shape (N,)
        Episode index of each row (0 .. E-1).
    episode_seeds : numpy.ndarray of shape (E,)
        Reset seed of each episode.
    dropped_dims : tuple of int
        0-based state dims hidden from the learner by :meth:`states` (default for ``drop_dims``).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    episode_ids: np.ndarray
    episode_seeds: np.ndarray
    dropped_dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.observations)
        if not (len(self.actions) == len(self.rewards) == len(self.episode_ids) == n):
            raise ValueError("observations, actions, rewards and episode_ids must have the same length")
        object.__setattr__(self, "dropped_dims", validate_dims(self.dropped_dims, self.observations.shape[1]))

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_seeds)

    @property
    def episode_starts(self) -> np.ndarray:
        """(N,) bool, True at the first row of each episode."""
        starts = np.ones(len(self), dtype=bool)
        starts[1:] = self.episode_ids[1:] != self.episode_ids[:-1]
        return starts

    @property
    def prev_actions(self) -> np.ndarray:
        """(N, a) the action of the previous row within the episode, zeros at episode starts."""
        prev = np.zeros_like(self.actions)
        prev[1:] = self.actions[:-1]
        prev[self.episode_starts] = 0.0
        return prev

    @property
    def episode_returns(self) -> np.ndarray:
        """(E,) undiscounted return per episode."""
        return np.bincount(self.episode_ids, weights=self.rewards, minlength=self.n_episodes)

    def _drop(self, drop_dims: Sequence[int] | None) -> tuple[int, ...]:
        if drop_dims is None:
            return self.dropped_dims
        return validate_dims(drop_dims, self.observations.shape[1])

    def drop(self, dims: Sequence[int]) -> Demonstrations:
        """The same data with ``dropped_dims = dims`` (observations stay complete, for diagnostics)."""
        return replace(self, dropped_dims=tuple(dims))

    def kept_dims(self, drop_dims: Sequence[int] | None = None) -> tuple[int, ...]:
        dropped = self._drop(drop_dims)
        return tuple(i for i in range(self.observations.shape[1]) if i not in dropped)

    def states(self, drop_dims: Sequence[int] | None = None) -> np.ndarray:
        """Observed state x, (N, p - len(drop_dims)); ``drop_dims`` defaults to ``dropped_dims``."""
        return self.observations[:, list(self.kept_dims(drop_dims))]

    def dropped_states(self, drop_dims: Sequence[int] | None = None) -> np.ndarray:
        """True values of the dropped dims, (N, len(drop_dims)), for diagnostics only (e.g. R^2 of z)."""
        return self.observations[:, list(self._drop(drop_dims))]

    def substitute(self, substitution: Substitution, drop_dims: Sequence[int] | None = None) -> np.ndarray:
        """z for every row, (N, k): a sequential substitution is filtered episode by episode (never across)."""
        x = self.states(drop_dims)
        if getattr(substitution, "sequential", False):
            return np.asarray(substitution.transform(x, episode_starts=self.episode_starts))
        return np.asarray(substitution.transform(x))

    def inputs(self, drop_dims: Sequence[int] | None = None, prev_action: bool = False,
               substitution: Substitution | None = None) -> np.ndarray:
        """Policy inputs ``[x, prev_action, z]``, (N, p' + a * prev_action + k), as ``make_env`` builds them."""
        x = self.states(drop_dims)
        cols = [x]
        if prev_action:
            cols.append(self.prev_actions.astype(x.dtype))
        if substitution is not None:
            cols.append(np.asarray(self.substitute(substitution, drop_dims), dtype=x.dtype))
        return np.concatenate(cols, axis=1)


def _resolve_root(root: str | Path | None) -> Path:
    if root is None:
        root = os.environ.get("MINARI_DATASETS_PATH") or DEFAULT_ROOT
    return Path(root).expanduser()


@contextlib.contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    # Minari reads its datasets directory from the environment; set it only for the call (not thread-safe).
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _fingerprint(policy: Any) -> str:
    """Short hash of a torch policy's weights, else of its class and attributes' repr."""
    h = hashlib.sha256()
    state_dict = getattr(policy, "state_dict", None)
    if callable(state_dict):
        for k, v in sorted(state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    else:
        h.update(type(policy).__qualname__.encode())
        h.update(repr(sorted(getattr(policy, "__dict__", {}).items())).encode())
    return h.hexdigest()[:10]


def cached_dataset_id(dataset_id: str, *, n_episodes: int, seed: int, policy: Any = None,
                      max_episode_steps: int | None = None) -> str:
    """The Minari id a generation is cached under: ``dataset_id`` with n, seed and a policy hash inserted."""
    from minari.dataset.minari_dataset import gen_dataset_id, parse_dataset_id

    namespace, name, version = parse_dataset_id(dataset_id)
    parts = [name, f"n{n_episodes}", f"s{seed}", _fingerprint(policy)]
    if max_episode_steps is not None:
        parts.append(f"t{max_episode_steps}")
    return gen_dataset_id(namespace, "-".join(parts), version)


def _rollout(policy: Any, env: gym.Env, seed: int, episode_id: int):
    from minari.data_collector.episode_buffer import EpisodeBuffer

    act = policy.predict if callable(getattr(policy, "predict", None)) else policy
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    while True:
        a = np.clip(np.asarray(act(np.asarray(obs)[None]), dtype=env.action_space.dtype).reshape(low.shape),
                    low, high)
        obs, r, term, trunc, _ = env.step(a)
        observations.append(obs)
        actions.append(a)
        rewards.append(r)
        terms.append(term)
        truncs.append(trunc)
        if term or trunc:
            break
    return EpisodeBuffer(id=episode_id, seed=seed, observations=np.asarray(observations),
                         actions=np.asarray(actions), rewards=np.asarray(rewards, dtype=np.float64),
                         terminations=np.asarray(terms), truncations=np.asarray(truncs), infos={})


def generate_demonstrations(
    policy: Any,
    n_episodes: int = 25,
    *,
    seed: int = 0,
    env_id: str = "Hopper-v5",
    dataset_id: str = "deconf/hopper-expert-v0",
    root: str | Path | None = None,
    max_episode_steps: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Demonstrations:
    """Roll out a deterministic expert and store the episodes as a local Minari dataset (cached).

    Parameters
    ----------
    policy : object with ``predict`` or callable
        Maps observations (1, p) to actions (1, a), deterministically (e.g. :class:`ExpertActor`).
    n_episodes : int
        Number of episodes E.
    seed : int
        Episode i starts from ``reset(seed=seed + i)``.
    env_id : str
        Gymnasium id.
    dataset_id : str
        Minari id ``namespace/name-vN``; the cache id adds n, seed and a hash of the policy weights
        (see :func:`cached_dataset_id`), so a different expert never hits a stale cache.
    root : path, optional
        Datasets directory (else ``$MINARI_DATASETS_PATH``, else ``~/.cache/deconf/datasets``).
    max_episode_steps : int, optional
        Override the env's time limit (short smoke runs); part of the cache key.
    overwrite : bool
        Regenerate even if cached.
    progress : bool
        tqdm bar over episodes.

    Returns
    -------
    Demonstrations
    """
    import minari

    root = _resolve_root(root)
    cid = cached_dataset_id(dataset_id, n_episodes=n_episodes, seed=seed, policy=policy,
                            max_episode_steps=max_episode_steps)
    path = root / cid
    if (path / "data").exists() and not overwrite:
        return load_demonstrations(path)
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(env_id, **kwargs)
    try:
        buffers = [_rollout(policy, env, seed + i, i)
                   for i in tqdm(range(n_episodes), desc="demonstrations", disable=not progress, leave=False)]
        with _minari_root(root), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # minari nags about author/permalink metadata
            if overwrite and path.exists():
                minari.delete_dataset(cid)
            minari.create_dataset_from_buffers(
                cid, buffers, env=env.spec, algorithm_name=type(policy).__name__, author="deconf",
                description=f"{n_episodes} deterministic expert episodes, reset seeds {seed}..{seed + n_episodes - 1}",
                data_format="hdf5",
            )
    finally:
        env.close()
    return load_demonstrations(path)


def load_demonstrations(dataset_id_or_path: str | Path, *, root: str | Path | None = None) -> Demonstrations:
    """Load any local Minari dataset (flat Box observations and actions) as :class:`Demonstrations`.

    Parameters
    ----------
    dataset_id_or_path : str or path
        A dataset directory (containing ``data/``), its ``data/`` directory, or a Minari id resolved
        under ``root`` (default as in :func:`generate_demonstrations`). Never downloads.
    """
    from minari import MinariDataset

    path = Path(dataset_id_or_path).expanduser()
    candidates = [path / "data", path, _resolve_root(root) / str(dataset_id_or_path) / "data"]
    data_path = next((c for c in candidates if (c / "metadata.json").exists()), None)
    if data_path is None:
        raise FileNotFoundError(f"no local Minari dataset at {dataset_id_or_path!r} (looked in "
                                f"{', '.join(str(c) for c in candidates)}); nothing is downloaded")
    ds = MinariDataset(data_path)
    obs, acts, rews, ids, seeds = [], [], [], [], []
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    for j, (ep, meta) in enumerate(zip(ds.iterate_episodes(), metas, strict=True)):
        t = len(ep.actions)
        obs.append(np.asarray(ep.observations)[:t])
        acts.append(np.asarray(ep.actions).reshape(t, -1))
        rews.append(np.asarray(ep.rewards, dtype=np.float64))
        ids.append(np.full(t, j, dtype=np.int64))
        seeds.append(-1 if meta.get("seed") is None else int(meta["seed"]))
    return Demonstrations(np.concatenate(obs), np.concatenate(acts), np.concatenate(rews),
                          np.concatenate(ids), np.asarray(seeds, dtype=np.int64))
