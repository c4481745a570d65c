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
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from deconf.il.envs import Substitution, validate_dims
from deconf.il.validation import check_actions, check_flag, check_int, check_policy, check_seed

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

    Examples
    --------
    Two episodes (3 + 2 rows) of a 2-dim state and a 1-dim action, built from arrays:

    >>> import numpy as np
    >>> from deconf.il.demonstrations import Demonstrations
    >>> demos = Demonstrations(observations=np.arange(10.0).reshape(5, 2), actions=np.arange(1.0, 6.0)[:, None],
    ...                        rewards=np.ones(5), episode_ids=np.array([0, 0, 0, 1, 1]),
    ...                        episode_seeds=np.array([0, 1]))
    >>> len(demos), demos.n_episodes, demos.episode_starts.tolist(), demos.episode_returns.tolist()
    (5, 2, [True, False, False, True, False], [3.0, 2.0])
    >>> demos.prev_actions.ravel().tolist()  # zeros at each episode's start
    [0.0, 1.0, 2.0, 0.0, 4.0]
    >>> demos.inputs(drop_dims=(0,), prev_action=True).tolist()  # [x, previous action], state dim 0 hidden
    [[1.0, 0.0], [3.0, 1.0], [5.0, 2.0], [7.0, 0.0], [9.0, 4.0]]
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    episode_ids: np.ndarray
    episode_seeds: np.ndarray
    dropped_dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name, ndim in (("observations", 2), ("actions", 2), ("rewards", 1), ("episode_ids", 1),
                           ("episode_seeds", 1)):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.ndim != ndim:
                raise ValueError(f"{name} must be a numpy array with {ndim} dims; got "
                                 f"{getattr(arr, 'shape', type(arr).__name__)}")
        n = len(self.observations)
        if not (len(self.actions) == len(self.rewards) == len(self.episode_ids) == n):
            raise ValueError("observations, actions, rewards and episode_ids must have the same length")
        if self.episode_ids.dtype.kind not in "iu" or (n and not 0 <= self.episode_ids.min() <= self.episode_ids.max()
                                                        < len(self.episode_seeds)):
            raise ValueError(f"episode_ids must be integers in 0 .. {len(self.episode_seeds) - 1} (one per entry of "
                             "episode_seeds)")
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
        """z for every row, (N, k): a sequential substitution is filtered episode by episode (never across); one
        whose model's transition takes controls is given the actions (row t's a_t drives z_{t+1})."""
        x = self.states(drop_dims)
        if getattr(substitution, "sequential", False):
            kw = {"controls": self.actions} if getattr(getattr(substitution, "model", None), "uses_controls", False) else {}
            return np.asarray(substitution.transform(x, episode_starts=self.episode_starts, **kw))
        return np.asarray(substitution.transform(x))

    def inputs(self, drop_dims: Sequence[int] | None = None, prev_action: bool = False,
               substitution: Substitution | None = None) -> np.ndarray:
        """Policy inputs ``[x, prev_action, z]``, (N, p' + a * prev_action + k), as ``make_env`` builds them."""
        check_flag(prev_action, "prev_action")
        if substitution is not None and not callable(getattr(substitution, "transform", None)):
            raise TypeError(f"substitution must have a transform method (e.g. deconf.substitute(...)); got "
                            f"{type(substitution).__name__}")
        from deconf.il.input_layout import InputLayout

        layout = InputLayout(self.observations.shape[1], self.actions.shape[1], self._drop(drop_dims), prev_action)
        return layout.inputs(self, substitution)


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


#: the probe of a policy whose behaviour has no bytes to hash (a plain function, a lambda, an object with
#: ``predict``): the env's first observation after ``reset(seed=PROBE_SEED + j)`` for j < 8, each as is and with
#: Gaussian noise of std 0.1 and 1 added (24 observations, noise from ``default_rng(PROBE_SEED)``)
PROBE_SEED = 0x5EED
PROBE_NOISE = (0.0, 0.1, 1.0)
PROBE_RESETS = 8


def _hash_tensors(h: Any, named: Any) -> None:
    for k, v in sorted(named, key=lambda kv: kv[0]):
        a = v.detach().cpu().contiguous()
        h.update(f"{k}:{a.dtype}:{tuple(a.shape)}".encode())
        h.update(a.numpy().tobytes())


def _plain(value: Any) -> Any:
    """A JSON-able canonical form of plain data (numbers, strings, None, sequences, dicts, arrays); TypeError else."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        return ["ndarray", a.dtype.str, list(a.shape), hashlib.sha256(a.tobytes()).hexdigest()]
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    raise TypeError(f"{type(value).__name__} is not plain data")


def _module_fingerprint(h: Any, module: Any) -> None:
    """A torch module: its class, train/eval mode, every parameter and buffer, and its plain attributes."""
    cls = type(module)
    h.update(f"module:{cls.__module__}.{cls.__qualname__}:{module.training}".encode())
    _hash_tensors(h, module.named_parameters())
    _hash_tensors(h, module.named_buffers())  # the non-persistent ones too (not in the state dict)
    attrs = {}
    for k, v in vars(module).items():
        if k.startswith("_") or k == "training":
            continue
        try:
            attrs[k] = _plain(v)
        except TypeError:
            continue  # a submodule's state is in the parameters and buffers; other objects are not data
    h.update(json.dumps(attrs, sort_keys=True).encode())


def _probe_fingerprint(h: Any, act: Any, env: gym.Env, name: str) -> None:
    """The actions of ``act`` on the probe observations (:data:`PROBE_SEED`), asked twice: a policy that answers
    differently the second time is not deterministic, and its demonstrations cannot be cached by behaviour."""
    space = env.action_space
    if not isinstance(env.observation_space, gym.spaces.Box):
        raise TypeError(f"cannot probe a policy on {env.spec.id if env.spec else env}'s {env.observation_space}: "
                        "give generate_demonstrations a torch module as policy")
    starts = [np.asarray(env.reset(seed=PROBE_SEED + j)[0]) for j in range(PROBE_RESETS)]
    rng = np.random.default_rng(PROBE_SEED)
    probe = [(o + std * rng.standard_normal(o.shape)).astype(o.dtype) for std in PROBE_NOISE for o in starts]
    answers = []
    for _ in range(2):
        answers.append(np.stack([_env_action(act, o, space, name) for o in probe]))
    if not np.array_equal(answers[0], answers[1], equal_nan=True):
        raise ValueError(f"{name} is not deterministic: it returned different actions for the same observations. "
                         "generate_demonstrations needs a deterministic policy (its episodes are cached by what the "
                         "policy does)")
    h.update(f"probe:{PROBE_SEED}:{len(probe)}:{answers[0].dtype}".encode())
    h.update(np.ascontiguousarray(answers[0]).tobytes())


def _policy_fingerprint(policy: Any, env: gym.Env) -> str:
    """A hash of what the policy does (how: :func:`cached_dataset_id`)."""
    import torch

    h = hashlib.sha256()
    owner = getattr(policy, "__self__", None)  # a bound method, e.g. expert.predict
    if isinstance(policy, torch.nn.Module):
        _module_fingerprint(h, policy)
    elif isinstance(owner, torch.nn.Module):
        name = getattr(policy, "__name__", "")
        if name != "predict":  # module.predict is what the rollout calls for the module itself: the same key
            h.update(f"method:{name}".encode())
        _module_fingerprint(h, owner)
    else:
        act = check_policy(policy, "policy")
        cls = type(policy)
        h.update(f"callable:{cls.__module__}.{cls.__qualname__}".encode())
        _probe_fingerprint(h, act, env, "policy")
    return h.hexdigest()


def _env_fingerprint(env: gym.Env, env_id: str) -> dict[str, Any]:
    """The env's registered entry point, its keyword arguments (registered and given) and its step cap."""
    spec = env.spec
    if spec is None:
        raise ValueError(f"{env_id} has no gymnasium spec; register it with gymnasium.register")
    entry = spec.entry_point if isinstance(spec.entry_point, str) else (
        f"{getattr(spec.entry_point, '__module__', '')}.{getattr(spec.entry_point, '__qualname__', spec.entry_point)}")
    try:
        kwargs = _plain(dict(spec.kwargs))
    except TypeError as e:
        raise ValueError(f"{env_id}'s keyword arguments cannot be part of the cache key ({e}): pass plain values "
                         "(numbers, strings, lists, arrays) in env_kwargs") from None
    return {"id": spec.id, "entry_point": entry, "kwargs": kwargs, "max_episode_steps": spec.max_episode_steps,
            "wrappers": [w.name for w in spec.additional_wrappers]}


def _cache_key(dataset_id: str, env: gym.Env, env_id: str, *, n_episodes: int, seed: int, policy: Any,
               max_episode_steps: int | None) -> str:
    from minari.dataset.minari_dataset import gen_dataset_id, parse_dataset_id

    namespace, name, version = parse_dataset_id(dataset_id)
    key = {"env": _env_fingerprint(env, env_id), "policy": _policy_fingerprint(policy, env),
           "n_episodes": n_episodes, "seed": seed, "max_episode_steps": max_episode_steps}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    parts = [name, f"n{n_episodes}", f"s{seed}", digest]
    if max_episode_steps is not None:
        parts.append(f"t{max_episode_steps}")
    return gen_dataset_id(namespace, "-".join(parts), version)


def _make_env(env_id: str, env_kwargs: dict[str, Any] | None, max_episode_steps: int | None) -> gym.Env:
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gym.make(env_id, **kwargs)


def _default_dataset_id(env_id: str) -> str:
    """``deconf/<env name>-expert-v0``: ``deconf/hopper-expert-v0`` for Hopper-v5."""
    name = env_id.split("/")[-1].rsplit("-v", 1)[0].lower()
    return f"deconf/{''.join(c if c.isalnum() else '-' for c in name)}-expert-v0"


def _check_generation(policy: Any, n_episodes: Any, seed: Any, env_id: Any, dataset_id: Any, env_kwargs: Any,
                      max_episode_steps: Any) -> tuple[str, int, int, int | None]:
    """Check the arguments that define a generation; returns the dataset id (the default filled in), the episode
    count, the seed and the step cap as Python ints."""
    if policy is None:
        raise TypeError("policy is required: the deterministic expert to roll out")
    check_policy(policy, "policy")
    n_episodes = check_int(n_episodes, "n_episodes", minimum=1)
    seed = check_seed(seed)
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a gymnasium id (str); got {env_id!r}")
    if dataset_id is None:
        dataset_id = _default_dataset_id(env_id)
    if not isinstance(dataset_id, str):
        raise TypeError(f"dataset_id must be a Minari id 'namespace/name-vN' (str); got {dataset_id!r}")
    if env_kwargs is not None:
        if not isinstance(env_kwargs, dict):
            raise TypeError(f"env_kwargs must be a dict of gymnasium.make keyword arguments; got {env_kwargs!r}")
        if "max_episode_steps" in env_kwargs:
            raise ValueError("pass the step cap as max_episode_steps=, not in env_kwargs")
    max_episode_steps = check_int(max_episode_steps, "max_episode_steps", minimum=1, allow_none=True)
    return dataset_id, n_episodes, seed, max_episode_steps


def cached_dataset_id(dataset_id: str | None = None, *, n_episodes: int, seed: int, policy: Any = None,
                      max_episode_steps: int | None = None, env_id: str = "Hopper-v5",
                      env_kwargs: dict[str, Any] | None = None) -> str:
    """The Minari id a generation is cached under: ``dataset_id`` with n, seed and a hash of the key inserted.

    The key is everything that changes the episodes:

    * the env: its gymnasium id, registered entry point and keyword arguments (the registered ones and
      ``env_kwargs``) and its step cap (``max_episode_steps``, else the registered one);
    * the episode count and the reset seeds (``seed .. seed + n_episodes - 1``);
    * what the policy does. A torch module (or a bound method of one, e.g. ``expert.predict``) is identified by
      its class, train/eval mode, the bytes of every parameter and buffer and its plain attributes (the bundled
      expert's demonstrations are generated exactly as before; only their cache id changed). Any other policy
      (a plain function, a lambda, an object with ``predict``) has no bytes to hash: it is identified by its
      class and by **its actions on a fixed probe batch** (24 observations of the env, :data:`PROBE_SEED`),
      asked twice; a policy that answers differently the second time is not deterministic and is refused
      (``ValueError``). Two functions that act the same on the probe but differ elsewhere would share a cache
      entry: give such policies their own ``dataset_id``, or pass ``overwrite=True``.

    Package versions (gymnasium, MuJoCo) are not part of the key: clear the cache after upgrading them.

    Parameters
    ----------
    dataset_id : str, optional
        Minari id ``namespace/name-vN``; default ``deconf/<env name>-expert-v0`` (``deconf/hopper-expert-v0``).
    n_episodes, seed, policy, max_episode_steps, env_id, env_kwargs
        As in :func:`generate_demonstrations`.

    Returns
    -------
    str
        ``namespace/name-n{n_episodes}-s{seed}-{hash}[-t{max_episode_steps}]-vN``.
    """
    dataset_id, n_episodes, seed, max_episode_steps = _check_generation(policy, n_episodes, seed, env_id, dataset_id,
                                                                        env_kwargs, max_episode_steps)
    env = _make_env(env_id, env_kwargs, max_episode_steps)
    try:
        return _cache_key(dataset_id, env, env_id, n_episodes=n_episodes, seed=seed, policy=policy,
                          max_episode_steps=max_episode_steps)
    finally:
        env.close()


def _env_action(act: Any, obs: np.ndarray, space: Any, name: str = "policy") -> np.ndarray:
    """The policy's action for one observation, as the env takes it (clipped to the action space)."""
    low, high = space.low, space.high
    a = check_actions(act(np.asarray(obs)[None]), 1, low.shape, name)
    return np.clip(np.asarray(a, dtype=space.dtype).reshape(low.shape), low, high)


def _rollout(policy: Any, env: gym.Env, seed: int, episode_id: int):
    from minari.data_collector.episode_buffer import EpisodeBuffer

    act = policy.predict if callable(getattr(policy, "predict", None)) else policy
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    while True:
        a = _env_action(act, obs, env.action_space)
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
    dataset_id: str | None = None,
    root: str | Path | None = None,
    max_episode_steps: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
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
    dataset_id : str, optional
        Minari id ``namespace/name-vN`` (default ``deconf/<env name>-expert-v0``, e.g. ``deconf/hopper-expert-v0``);
        the cache id adds n, seed and a hash of everything that changes the episodes: the env and its settings,
        the policy's behaviour, the count, the seeds and the step cap (see :func:`cached_dataset_id`, also for how
        a policy that is not a torch module is identified), so another env or policy never hits a stale cache.
    root : path, optional
        Datasets directory (else ``$MINARI_DATASETS_PATH``, else ``~/.cache/deconf/datasets``).
    max_episode_steps : int, optional
        Override the env's time limit (short smoke runs); part of the cache key.
    env_kwargs : dict, optional
        Keyword arguments of ``gymnasium.make`` (e.g. ``{"frame_skip": 2}``); part of the cache key.
    overwrite : bool
        Regenerate even if cached.
    progress : bool
        tqdm bar over episodes.

    Returns
    -------
    Demonstrations

    Raises
    ------
    TypeError
        If ``policy`` is missing or not callable, a count or seed is not an integer, or ``env_id``,
        ``dataset_id`` or ``env_kwargs`` has the wrong type.
    ValueError
        For ``n_episodes`` or ``max_episode_steps`` below 1, a negative seed, a malformed ``dataset_id``, a policy
        that is not deterministic or returns actions of the wrong width or NaN.

    Examples
    --------
    Two 50-step episodes of the copycat env's expert (:mod:`deconf.il.copycat`, no MuJoCo) in a temporary root:

    >>> import tempfile
    >>> import numpy as np
    >>> from deconf.il.copycat import ENV_ID, CopycatExpert
    >>> from deconf.il.demonstrations import generate_demonstrations
    >>> with tempfile.TemporaryDirectory() as root:
    ...     kw = dict(seed=0, env_id=ENV_ID, dataset_id="doc/copycat-v0", root=root, max_episode_steps=50,
    ...               progress=False)
    ...     demos = generate_demonstrations(CopycatExpert(), 2, **kw)
    ...     cached = generate_demonstrations(CopycatExpert(), 2, **kw)  # the same key: loaded, not rolled out
    >>> len(demos), demos.episode_seeds.tolist(), demos.observations.shape, demos.actions.shape
    (100, [0, 1], (100, 2), (100, 1))
    >>> expert_actions = CopycatExpert().predict(demos.observations)
    >>> np.array_equal(cached.observations, demos.observations), np.allclose(demos.actions, expert_actions)
    (True, True)
    """
    import minari

    dataset_id, n_episodes, seed, max_episode_steps = _check_generation(policy, n_episodes, seed, env_id, dataset_id,
                                                                        env_kwargs, max_episode_steps)
    check_flag(overwrite, "overwrite")
    check_flag(progress, "progress")
    root = _resolve_root(root)
    env = _make_env(env_id, env_kwargs, max_episode_steps)
    try:
        cid = _cache_key(dataset_id, env, env_id, n_episodes=n_episodes, seed=seed, policy=policy,
                         max_episode_steps=max_episode_steps)
        path = root / cid
        if (path / "data").exists() and not overwrite:
            return load_demonstrations(path)
        buffers = [_rollout(policy, env, seed + i, i)
                   for i in tqdm(range(n_episodes), desc="demonstrations", disable=not progress, leave=False)]
        # written under a private folder and moved into place in one rename, so a reader (or a second process
        # generating the same data, e.g. two sweep workers) never sees a half-written dataset
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=root))
        try:
            with _minari_root(staging), warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # minari nags about author/permalink metadata
                minari.create_dataset_from_buffers(
                    cid, buffers, env=env.spec, algorithm_name=type(policy).__name__, author="deconf",
                    description=f"{n_episodes} deterministic expert episodes, reset seeds {seed}..{seed + n_episodes - 1}",
                    data_format="hdf5",
                )
            if overwrite and path.exists():
                shutil.rmtree(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(staging / cid, path)
            except OSError:
                if not (path / "data").exists():  # not another writer's identical dataset: a real failure
                    raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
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

    if not isinstance(dataset_id_or_path, (str, os.PathLike)):
        raise TypeError("dataset_id_or_path must be a Minari id or a path (str or pathlib.Path); got "
                        f"{type(dataset_id_or_path).__name__}")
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
