"""Behavioral cloning from observation histories: the input layout, BC-SO and BC-OH, and the encoder policy that
FCA (:mod:`deconf.il.fca`) and PALR (:mod:`deconf.il.palr`) regularize.

The benchmark of the copycat literature (Wen et al. 2020; Seo et al. 2023) hides the velocities of a MuJoCo robot
and gives the learner the W most recent observations. :class:`History` owns that input layout: which observation
columns are kept (e.g. :func:`deconf.il.benchmark.positions_only`) and the window W. It builds both the
demonstration inputs (:meth:`History.inputs`) and the online version for rollouts (:meth:`History.wrap_vector`
for :func:`~deconf.il.evaluate.evaluate`, :meth:`History.make_env` for a single gymnasium env), from the same
:class:`~deconf.il.controls.HistoryStack`, so the policy sees the same columns in training and in the env:

    input_t = [o_t, o_{t-1}, ..., o_{t-W+1}]    (N, W p), the current frame first

Before an episode's first frame **the first frame is repeated** (``HistoryStack``'s padding, gymnasium's
``FrameStackObservation(padding_type="reset")``). PALR's code pads with zeros instead (and lists the oldest frame
first, which an MLP does not care about); the padding touches only the first W - 1 steps of an episode.

* **BC-SO** is plain (robust) BC on ``History(window=1)``, **BC-OH** on ``History(window=W)``: both are
  :func:`deconf.il.bc.train_bc` with the robust recipe (3-member tanh ensemble, AdamW 1e-4), settings in
  :class:`HistoryBCSettings`, returning a :class:`~deconf.il.bc.BCPolicy`.
* :class:`EncoderPolicy` splits the network into an encoder ``phi`` of the history and a head on ``phi``, the
  architecture both FCA and PALR regularize; :func:`train_encoder_policy` is its training loop, the loop of
  ``train_bc`` (same seeding, standardization, shuffling, tanh bound, AdamW, ensemble) with a
  :class:`Regularizer` hook that sees each member's embedding of every minibatch.

References
----------
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS.
Seo, Hwang, Yang & Kim 2023, "Regularized Behavior Cloning for Blocking the Leakage of Past Action
Information", NeurIPS.
Pomerleau 1991, "Efficient Training of Artificial Neural Networks for Autonomous Navigation".
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from torch import nn
from tqdm.auto import tqdm

from deconf.il.bc import BCPolicy, train_bc
from deconf.il.controls import HistoryStack
from deconf.il.envs import VectorSubstituteObservation, make_env
from deconf.il.validation import check_array, check_callable, check_flag, check_int, check_number, check_seed


def check_widths(value: Any, name: str, *, allow_empty: bool = False) -> tuple[int, ...]:
    """A tuple of positive layer widths (``(256, 256)``); ``()`` only with ``allow_empty``."""
    if isinstance(value, (str, bytes, int, np.integer)) or not hasattr(value, "__iter__"):
        raise TypeError(f"{name} must be a tuple of positive integers (layer widths); got {value!r}")
    out = tuple(value)
    for h in out:
        if isinstance(h, (bool, np.bool_)) or not isinstance(h, (int, np.integer)):
            raise TypeError(f"{name} must hold positive integers (layer widths); got {value!r}")
        if h < 1:
            raise ValueError(f"{name} must hold positive integers (layer widths); got {value!r}")
    if not out and not allow_empty:
        raise ValueError(f"{name} must hold at least one layer width; got {value!r}")
    return tuple(int(h) for h in out)


# ------------------------------------------------------------------------------------------------ input layout
@dataclass(frozen=True)
class History:
    """The policy input: the last ``window`` frames of the kept observation columns, ``[o_t, ..., o_{t-W+1}]``.

    Parameters
    ----------
    window : int
        W >= 1, frames per input (1: the single current observation, BC-SO's input).
    columns : sequence of int, optional
        0-based observation columns kept (p of them, e.g. ``positions_only("hopper")``), in increasing order
        (the order :class:`~deconf.il.envs.DropObservationDims` keeps them in); all columns when None.

    Raises
    ------
    TypeError, ValueError
        For a window that is not an integer >= 1, or columns that are not distinct increasing integers >= 0.
    """

    window: int = 2
    columns: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        check_int(self.window, "window", minimum=1)
        object.__setattr__(self, "window", int(self.window))
        if self.columns is not None:
            cols = self.columns
            if isinstance(cols, (str, bytes)) or not hasattr(cols, "__iter__"):
                raise TypeError(f"columns must be a sequence of observation indices; got {cols!r}")
            cols = tuple(cols)
            for c in cols:
                if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)):
                    raise TypeError(f"columns must hold integer observation indices; got {self.columns!r}")
            if not cols or any(c < 0 for c in cols) or list(cols) != sorted(set(cols)):
                raise ValueError(f"columns must be distinct non-negative indices in increasing order; got {cols}")
            object.__setattr__(self, "columns", tuple(int(c) for c in cols))

    @property
    def lags(self) -> tuple[int, ...]:
        """The lags of the past frames, ``1 .. W-1`` (empty for W = 1)."""
        return tuple(range(1, self.window))

    def drop_dims(self, obs_dim: int) -> tuple[int, ...]:
        """The observation columns not kept, for an observation of width ``obs_dim``."""
        check_int(obs_dim, "obs_dim", minimum=1)
        if self.columns is None:
            return ()
        if self.columns[-1] >= obs_dim:
            raise ValueError(f"columns {self.columns} are out of range for an observation of width {obs_dim}")
        return tuple(i for i in range(obs_dim) if i not in self.columns)

    def width(self, obs_dim: int) -> int:
        """The input width W p for an observation of width ``obs_dim``."""
        return self.window * (obs_dim - len(self.drop_dims(obs_dim)))

    def stack(self, num_features: int) -> HistoryStack | None:
        """The :class:`~deconf.il.controls.HistoryStack` of the past frames (None for W = 1)."""
        return HistoryStack(num_features, lags=self.lags) if self.window > 1 else None

    def inputs(self, demos: Any) -> np.ndarray:
        """The inputs of every demonstration row, (N, W p): frames never cross an episode boundary.

        Parameters
        ----------
        demos : Demonstrations
            Full observations (N, q) with their episodes (:class:`~deconf.il.demonstrations.Demonstrations`).
        """
        if not callable(getattr(demos, "inputs", None)):
            raise TypeError(f"demos must be Demonstrations; got {type(demos).__name__}")
        drop = self.drop_dims(demos.observations.shape[1])
        p = demos.observations.shape[1] - len(drop)
        return demos.inputs(drop_dims=drop, substitution=self.stack(p))

    def env_fn(self, env_id: str, **make_kwargs: Any) -> Callable[[], gym.Env]:
        """A ``make_env_fn`` for :func:`~deconf.il.evaluate.evaluate`: the env with the kept columns only (the
        frames are stacked by :meth:`wrap_vector`)."""
        drop = self.drop_dims(_obs_dim(env_id, make_kwargs))
        return lambda: make_env(env_id, drop_dims=drop, **make_kwargs)

    def wrap_vector(self) -> Callable[[VectorEnv], VectorEnv] | None:
        """A ``wrap_vector`` for :func:`~deconf.il.evaluate.evaluate` that appends the past frames of every
        sub-env (reset with it, so frames never cross an episode); None for W = 1."""
        if self.window == 1:
            return None

        def wrap(venv: VectorEnv) -> VectorEnv:
            p = venv.single_observation_space.shape[0]
            return VectorSubstituteObservation(venv, self.stack(p), base_dims=range(p))
        return wrap

    def make_env(self, env_id: str, **make_kwargs: Any) -> gym.Env:
        """One gymnasium env whose observation is the policy input (W p,), frames stacked online."""
        q = _obs_dim(env_id, make_kwargs)
        drop = self.drop_dims(q)
        return make_env(env_id, drop_dims=drop, substitution=self.stack(q - len(drop)), **make_kwargs)


def _obs_dim(env_id: str, make_kwargs: dict[str, Any]) -> int:
    """The width of ``env_id``'s flat Box observation."""
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a gymnasium id (str); got {env_id!r}")
    env = gym.make(env_id, **make_kwargs)
    try:
        shape = env.observation_space.shape
    finally:
        env.close()
    if shape is None or len(shape) != 1:
        raise TypeError(f"{env_id} has a {env.observation_space} observation; History needs a flat Box")
    return int(shape[0])


# ------------------------------------------------------------------------------------------------ BC-SO, BC-OH
@dataclass(frozen=True)
class HistoryBCSettings:
    """BC-SO / BC-OH: :func:`deconf.il.bc.train_bc` on the history inputs (the window is the :class:`History`'s).

    Attributes
    ----------
    epochs, batch_size, lr, hidden
        ``train_bc``'s defaults (50 epochs of shuffled minibatches of 256, lr 1e-3, 2 x 256 ReLU).
    robust : bool
        The robust recipe (3-member tanh ensemble, AdamW weight decay 1e-4; :data:`deconf.il.bc.ROBUST_BC`).
    """

    epochs: int = 50
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    robust: bool = True

    def __post_init__(self) -> None:
        check_int(self.epochs, "epochs", minimum=1)
        check_int(self.batch_size, "batch_size", minimum=1)
        check_number(self.lr, "lr", minimum=0.0, strict=True)
        object.__setattr__(self, "hidden", check_widths(self.hidden, "hidden"))
        check_flag(self.robust, "robust")


def train_history_bc(inputs: np.ndarray, actions: np.ndarray, settings: HistoryBCSettings | None = None, *,
                     seed: int, progress: bool = False) -> BCPolicy:
    """BC-SO (inputs of ``History(window=1)``) or BC-OH (``History(window=W)``): plain robust BC on the inputs.

    Parameters
    ----------
    inputs : array-like of shape (n, W p)
        :meth:`History.inputs` of the demonstrations.
    actions : array-like of shape (n, a)
        Expert actions.
    settings : HistoryBCSettings, optional
        Default ``HistoryBCSettings()``.
    seed : int
        Seeds the initialization and the minibatches (keyword-only).
    progress : bool
        A tqdm bar over epochs.

    Returns
    -------
    BCPolicy
        ``predict`` takes history inputs (n, W p); evaluate it with ``wrap_vector=history.wrap_vector()``.

    References
    ----------
    Wen et al. 2020 (BC-SO and BC-OH are their names for these baselines).
    """
    settings = HistoryBCSettings() if settings is None else settings
    if not isinstance(settings, HistoryBCSettings):
        raise TypeError(f"settings must be a HistoryBCSettings; got {type(settings).__name__}")
    check_seed(seed)
    return train_bc(inputs, actions, epochs=settings.epochs, batch_size=settings.batch_size, lr=settings.lr,
                    hidden=settings.hidden, robust=settings.robust, seed=seed, progress=progress)


# ---------------------------------------------------------------------------------------------- encoder policy
def leaky_mlp(width: int, hidden: Sequence[int], out: int, *, leading_activation: bool) -> nn.Sequential:
    """``[LeakyReLU] -> (Linear -> LeakyReLU(0.2)) x len(hidden) -> Linear(out)``."""
    layers: list[nn.Module] = [nn.LeakyReLU(0.2)] if leading_activation else []
    for h in hidden:
        layers += [nn.Linear(width, h), nn.LeakyReLU(0.2)]
        width = h
    layers.append(nn.Linear(width, out))
    return nn.Sequential(*layers)


class EncoderPolicy(nn.Module):
    """An ensemble of (encoder ``phi`` of the history, head on ``phi``) networks, tanh-bounded actions.

    Member m: ``phi_m = E_m(standardized input)`` (``encoder_hidden`` LeakyReLU(0.2) layers, then a linear layer to
    ``embedding_dim``), ``action_m = action_scale * tanh(H_m(phi_m))`` (a LeakyReLU on ``phi``, ``head_hidden``
    LeakyReLU layers, a linear output): the split of Wen et al.'s and Seo et al.'s code, where the regularizer
    acts on ``phi``. The action is the members' mean.

    Parameters
    ----------
    input_dim : int
        d = W p, the history input width.
    action_dim : int
        a.
    encoder_hidden, head_hidden : tuple of int
        Hidden widths of the encoder and of the head (``head_hidden`` may be empty).
    embedding_dim : int
        e, the width of ``phi``.
    members : int
        Ensemble size M.

    Attributes
    ----------
    input_mean, input_std : torch.Tensor
        Buffers (d,), the standardization of the inputs (set by :func:`train_encoder_policy`).
    action_scale : torch.Tensor
        Buffer (a,), the tanh bound.
    """

    def __init__(self, input_dim: int, action_dim: int, *, encoder_hidden: tuple[int, ...] = (128,),
                 embedding_dim: int = 64, head_hidden: tuple[int, ...] = (128,), members: int = 1) -> None:
        super().__init__()
        self.input_dim = check_int(input_dim, "input_dim", minimum=1)
        self.action_dim = check_int(action_dim, "action_dim", minimum=1)
        self.embedding_dim = check_int(embedding_dim, "embedding_dim", minimum=1)
        self.members = check_int(members, "members", minimum=1)
        self.encoder_hidden = check_widths(encoder_hidden, "encoder_hidden", allow_empty=True)
        self.head_hidden = check_widths(head_hidden, "head_hidden", allow_empty=True)
        self.encoders = nn.ModuleList([leaky_mlp(self.input_dim, self.encoder_hidden, self.embedding_dim,
                                            leading_activation=False) for _ in range(self.members)])
        self.heads = nn.ModuleList([leaky_mlp(self.embedding_dim, self.head_hidden, self.action_dim,
                                         leading_activation=True) for _ in range(self.members)])
        self.register_buffer("input_mean", torch.zeros(self.input_dim))
        self.register_buffer("input_std", torch.ones(self.input_dim))
        self.register_buffer("action_scale", torch.ones(self.action_dim))

    def standardize(self, x: torch.Tensor) -> torch.Tensor:
        """Standardized inputs (n, d)."""
        return (x - self.input_mean) / self.input_std

    def embed(self, x: torch.Tensor, member: int = 0) -> torch.Tensor:
        """Member ``member``'s embedding ``phi`` (n, e) of raw inputs (n, d)."""
        return self.encoders[member](self.standardize(x))

    def act(self, phi: torch.Tensor, member: int = 0) -> torch.Tensor:
        """Member ``member``'s actions (n, a) from its embedding (n, e)."""
        return self.action_scale * torch.tanh(self.heads[member](phi))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Actions (n, a) for raw inputs (n, d): the members' mean."""
        h = self.standardize(x)
        return torch.stack([self.act(enc(h), m) for m, enc in enumerate(self.encoders)]).mean(0)

    @torch.inference_mode()
    def predict(self, inputs: np.ndarray) -> np.ndarray:
        """Actions for history inputs (n, d) -> (n, a), or (d,) -> (a,)."""
        arr = np.asarray(inputs)
        if arr.dtype.kind not in "fiub":
            raise TypeError(f"inputs must hold real numbers; got dtype {arr.dtype}")
        x = torch.as_tensor(arr, dtype=torch.float32)
        single = x.ndim == 1
        x = x[None] if single else x
        if x.ndim != 2 or x.shape[-1] != self.input_dim:
            raise ValueError(f"inputs must have {self.input_dim} columns (the history width the policy was trained "
                             f"on); got shape {tuple(np.shape(inputs))}")
        out = self(x).numpy()
        return out[0] if single else out

    def save(self, path: str | Path) -> Path:
        """Write weights and sizes to a deconf file (type ``"encoder_policy"``); :func:`load_encoder_policy`."""
        from deconf import io

        meta = {"version": "1", "input_dim": str(self.input_dim), "action_dim": str(self.action_dim),
                "encoder_hidden": json.dumps(list(self.encoder_hidden)), "embedding_dim": str(self.embedding_dim),
                "head_hidden": json.dumps(list(self.head_hidden)), "members": str(self.members)}
        return io.write(path, self.state_dict(), meta, type="encoder_policy")


def load_encoder_policy(path: str | Path) -> EncoderPolicy:
    """Load an :class:`EncoderPolicy` written by :meth:`EncoderPolicy.save` (no unpickling).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        For a corrupt file, another deconf type, or tensors that do not fit the stored sizes.
    """
    from deconf import io

    tensors, meta = io.read(path, type="encoder_policy")
    try:
        pol = EncoderPolicy(int(meta["input_dim"]), int(meta["action_dim"]),
                            encoder_hidden=tuple(json.loads(meta["encoder_hidden"])),
                            embedding_dim=int(meta["embedding_dim"]),
                            head_hidden=tuple(json.loads(meta["head_hidden"])),
                            members=int(meta["members"]))
        pol.load_state_dict(tensors)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{path} is a corrupt encoder policy file ({type(e).__name__}: {str(e).splitlines()[0]})"
                         ) from None
    return pol.eval()


# ------------------------------------------------------------------------------------------------ training loop
@dataclass(frozen=True)
class EncoderBCSettings:
    """The optimization shared by FCA and PALR: ``train_bc``'s loop and robust recipe on an :class:`EncoderPolicy`.

    Attributes
    ----------
    epochs, batch_size, lr
        50 epochs of shuffled minibatches of 256 at lr 1e-3 (``train_bc``'s defaults: 5,900 steps on 30k
        transitions; the papers' codes run 300k steps of 64 (FCA, 51x ours) and 500k of 1024 (PALR, 85x)).
    weight_decay : float
        AdamW's decoupled weight decay (1e-4, the robust recipe).
    members : int
        Ensemble size (3, the robust recipe); each member has its own regularizer state (e.g. adversary).
    encoder_hidden, embedding_dim, head_hidden
        The :class:`EncoderPolicy` sizes (each method sets its paper's).
    """

    epochs: int = 50
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    members: int = 3
    encoder_hidden: tuple[int, ...] = (128,)
    embedding_dim: int = 64
    head_hidden: tuple[int, ...] = (128,)

    def __post_init__(self) -> None:
        check_int(self.epochs, "epochs", minimum=1)
        check_int(self.batch_size, "batch_size", minimum=2)
        check_number(self.lr, "lr", minimum=0.0, strict=True)
        check_number(self.weight_decay, "weight_decay", minimum=0.0)
        check_int(self.members, "members", minimum=1)
        check_int(self.embedding_dim, "embedding_dim", minimum=1)
        object.__setattr__(self, "encoder_hidden", check_widths(self.encoder_hidden, "encoder_hidden",
                                                                allow_empty=True))
        object.__setattr__(self, "head_hidden", check_widths(self.head_hidden, "head_hidden", allow_empty=True))


class Regularizer(Protocol):
    """What :func:`train_encoder_policy` adds to the BC loss of each ensemble member.

    ``update(member, phi, idx)`` runs first on every minibatch, with the member's embedding detached (an
    adversary's own step); ``penalty(member, phi, idx)`` is then added to the member's BC loss, and its gradient
    reaches the encoder through ``phi`` (n, e). ``idx`` (n,) are the minibatch's rows of the training data.
    """

    def update(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> None: ...

    def penalty(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor: ...


def check_training_data(inputs: Any, actions: Any, prev_actions: Any | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The training arrays as float32 tensors: inputs (n, d), actions (n, a), prev_actions (n, a') if given; one
    ``ValueError`` naming the argument for NaN, wrong shapes or mismatched rows."""
    x = check_array(inputs, "inputs", min_rows=2)
    y = check_array(actions, "actions", min_rows=2)
    if len(x) != len(y):
        raise ValueError(f"inputs and actions must have the same number of rows; got {len(x)} and {len(y)}")
    out = [x, y]
    if prev_actions is not None:
        z = check_array(prev_actions, "prev_actions", min_rows=2)
        if len(z) != len(x):
            raise ValueError(f"prev_actions must have one row per row of inputs ({len(x)}); got {len(z)}")
        out.append(z)
    tensors = []
    for name, raw in zip(("inputs", "actions", "prev_actions"), out):
        t = torch.as_tensor(np.asarray(raw, dtype=np.float64), dtype=torch.float32)
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} has values beyond float32's range; rescale it")
        tensors.append(t)
    return tensors[0], tensors[1], (tensors[2] if prev_actions is not None else None)


def train_encoder_policy(inputs: Any, actions: Any, settings: EncoderBCSettings, *, seed: int,
                         regularizer: Callable[[EncoderPolicy], Regularizer] | None = None,
                         progress: bool = False, desc: str = "BC") -> EncoderPolicy:
    """Fit an :class:`EncoderPolicy` by minibatch AdamW on the MSE to the expert actions, plus a regularizer.

    The loop of :func:`deconf.il.bc.train_bc`: the network is initialized under ``torch.manual_seed(seed)``
    (global RNG restored), minibatches come from ``torch.Generator().manual_seed(seed + 1)``, inputs are
    standardized by their mean and std (std below 1e-6 -> 1), the tanh bound per action column is
    ``max(1, max |actions|)``, and every member sees the same minibatches.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
        History inputs (:meth:`History.inputs`).
    actions : array-like of shape (n, a)
        Expert actions.
    settings : EncoderBCSettings
    seed : int
    regularizer : callable, optional
        ``regularizer(policy) -> Regularizer``, built after the policy under the same seeded RNG (an adversary's
        initialization is seeded too); None for plain BC on the encoder architecture.
    progress : bool
    desc : str
        The progress bar's label.

    Returns
    -------
    EncoderPolicy
        In eval mode.

    Raises
    ------
    TypeError, ValueError
        As :func:`check_training_data`, for settings that are not an :class:`EncoderBCSettings`, a regularizer
        that is not callable, a progress that is not True/False, or a desc that is not a str.
    """
    if not isinstance(settings, EncoderBCSettings):
        raise TypeError(f"settings must be an EncoderBCSettings (or a method's subclass); got "
                        f"{type(settings).__name__}")
    seed = check_seed(seed)
    check_callable(regularizer, "regularizer", allow_none=True)
    check_flag(progress, "progress")
    if not isinstance(desc, str):
        raise TypeError(f"desc must be a str (the progress bar's label); got {type(desc).__name__}")
    x, y, _ = check_training_data(inputs, actions)
    n, d = x.shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = EncoderPolicy(d, y.shape[1], encoder_hidden=settings.encoder_hidden,
                               embedding_dim=settings.embedding_dim, head_hidden=settings.head_hidden,
                               members=settings.members)
        reg = regularizer(policy) if regularizer is not None else None
    std = x.std(0)
    policy.input_mean.copy_(x.mean(0))
    policy.input_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
    policy.action_scale.copy_(torch.clamp(y.abs().max(0).values, min=1.0))
    gen = torch.Generator().manual_seed(seed + 1)
    opt = torch.optim.AdamW(policy.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    policy.train()
    for _ in tqdm(range(settings.epochs), desc=desc, disable=not progress, leave=False):
        perm = torch.randperm(n, generator=gen)
        for start in range(0, n, settings.batch_size):
            idx = perm[start:start + settings.batch_size]
            if len(idx) < 2:  # a kernel or adversary penalty needs two rows; the rest of an epoch is one row
                continue
            h = policy.standardize(x[idx])
            loss = torch.zeros(())
            for m in range(policy.members):
                phi = policy.encoders[m](h)
                loss = loss + torch.mean((policy.act(phi, m) - y[idx]) ** 2)
                if reg is not None:
                    reg.update(m, phi.detach(), idx)
                    loss = loss + reg.penalty(m, phi, idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return policy.eval()
