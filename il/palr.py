"""PALR: behavioral cloning from observation histories with a penalty on the past-action leak (Seo et al. 2023).

BC-OH can read the previous action off the history (through the dynamics) and, because expert actions are smooth,
copy it instead of reacting to the state. PALR asks the history embedding ``phi_t`` of an
:class:`~deconf.il.history_bc.EncoderPolicy` to be conditionally independent of the past action given the current
expert action, ``phi_t _||_ a_{t-1} | a_t``, and penalizes the dependence with HSCIC, the Hilbert-Schmidt
conditional independence criterion (Park & Muandet 2020), estimated on every minibatch of n rows:

.. math::

    \\widehat{\\mathrm{HSCIC}}^2 = \\frac{1}{n} \\sum_{i=1}^n \\Big[ w_i^\\top (K_\\phi \\circ K_y) w_i
        - 2\\, w_i^\\top \\big( (K_\\phi w_i) \\circ (K_y w_i) \\big)
        + (w_i^\\top K_\\phi w_i)(w_i^\\top K_y w_i) \\Big],
    \\qquad w_i = (K_z + n \\lambda I)^{-1} k_z(z_i)

with Gaussian kernels ``k(u, v) = exp(-||u - v||^2 / sigma^2)`` on ``phi`` (as is), ``y = a_{t-1}`` and
``z = a_t`` (both standardized by the training set's mean and std per column). The loss of each member is
``MSE(action) + penalty_weight * HSCIC^2``. ``K_z`` and ``K_y`` hold data only, so the ridge solve is done once
per minibatch in float64 without a gradient; the gradient reaches the encoder through ``K_phi``.

Hyperparameters (:class:`PALRSettings`) and where they come from (KAIST-AILab/palr, ``train.py``,
``imitation/palr.py`` and ``core/hscic.py``, the authors' code): penalty weight 10, ``sigma^2 = 1`` (no median
heuristic), ridge ``lambda = 1e-5`` (times n), the penalty on the embedding, encoder
``Linear(d, 128) -> LeakyReLU(0.2) -> Linear(128, 64)``, head ``LeakyReLU -> Linear(64, 128) -> LeakyReLU ->
Linear(128, a)``, the past action ``a_{t-1}`` only (zeros on an episode's first row) and 30,000 training
transitions. ``regularize="action"`` puts the penalty on the policy's standardized action instead of ``phi``, the
other variant of the authors' code (``BCwithHSCIC(regularize_embedding=False)``). Our choices: the robust BC
recipe of :mod:`deconf.il.history_bc` instead of the code's tanh-Gaussian likelihood (an MSE on a tanh-bounded
mean, AdamW 1e-4, a 3-member ensemble each with its own penalty), ``train_bc``'s 50 epochs of minibatches of 256
at lr 1e-3 instead of 500k Adam steps of 1024 at lr 3e-4, and the last iterate instead of the code's checkpoint
with the best evaluation return (which selects on the environment).

The embedding penalty is escapable: with a fixed bandwidth the encoder can shrink ``phi`` (and the head scale it
back up) until the kernel stops seeing the leak, so the penalty falls while the policy's reliance on the leaked
actuator channel stays. ``regularize="action"`` has no such escape: the penalized quantity is the policy's action,
standardized by the training set's std, and it must match ``a_t``, so its scale is fixed. The returns of both
variants against BC-OH and FCA on :class:`~deconf.il.toys.ActuatorLeakEnv` are in the documentation's
imitation-learning guide.

References
----------
Seo, Hwang, Yang & Kim 2023, "Regularized Behavior Cloning for Blocking the Leakage of Past Action Information",
NeurIPS (code: github.com/KAIST-AILab/palr).
Park & Muandet 2020, "A Measure-Theoretic Approach to Kernel Conditional Mean Embeddings", NeurIPS.
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from deconf.il.history_bc import EncoderBCSettings, EncoderPolicy, check_training_data, train_encoder_policy
from deconf.il.validation import check_flag, check_choice, check_number, check_seed


def _check_tensor(t: Any, name: str) -> torch.Tensor:
    """A 2-d tensor (n, d) of finite numbers (the HSCIC helpers' data); one error naming the argument."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (n, d); got {type(t).__name__} "
                        f"(torch.as_tensor(x) makes one)")
    if t.ndim != 2:
        raise ValueError(f"{name} must have shape (n, d); got shape {tuple(t.shape)}")
    if t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"{name} must hold real numbers; got dtype {t.dtype}")
    if t.is_floating_point() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return t


def _check_rows(**tensors: torch.Tensor) -> int:
    rows = {name: t.shape[0] for name, t in tensors.items()}
    if len(set(rows.values())) > 1:
        names = list(rows)
        raise ValueError(f"{', '.join(names[:-1])} and {names[-1]} must have the same number of rows; got "
                         f"{', '.join(map(str, rows.values()))}")
    return next(iter(rows.values()))


def gaussian_gram(u: torch.Tensor, bandwidth: float) -> torch.Tensor:
    """``exp(-||u_i - u_j||^2 / bandwidth)``, (n, d) -> (n, n).

    Raises
    ------
    TypeError, ValueError
        For ``u`` that is not a 2-d tensor of finite numbers, or a ``bandwidth`` that is not a finite number > 0.
    """
    _check_tensor(u, "u")
    return _gram(u, check_number(bandwidth, "bandwidth", minimum=0.0, strict=True))


def _gram(u: torch.Tensor, bandwidth: float) -> torch.Tensor:
    sq = (u * u).sum(1)
    d2 = torch.clamp(sq[:, None] + sq[None, :] - 2.0 * u @ u.T, min=0.0)
    return torch.exp(-d2 / bandwidth)


def hscic_weights(z: torch.Tensor, *, bandwidth: float = 1.0, ridge: float = 1e-5) -> torch.Tensor:
    """The conditional-mean-embedding weights ``W = (K_z + n ridge I)^{-1} K_z`` (n, n), column i is ``w_i``;
    computed in float64 without a gradient, returned in ``z``'s dtype.

    Raises
    ------
    TypeError, ValueError
        For ``z`` that is not a 2-d tensor of finite numbers, or a ``bandwidth`` or ``ridge`` that is not a finite
        number > 0 (with ``ridge = 0`` the solve is singular whenever two rows of ``z`` coincide).
    """
    _check_tensor(z, "z")
    return _weights(z, check_number(bandwidth, "bandwidth", minimum=0.0, strict=True),
                    check_number(ridge, "ridge", minimum=0.0, strict=True))


def _weights(z: torch.Tensor, bandwidth: float, ridge: float) -> torch.Tensor:
    with torch.no_grad():
        kz = _gram(z.double(), bandwidth)
        n = kz.shape[0]
        w = torch.linalg.solve(kz + ridge * n * torch.eye(n, dtype=kz.dtype), kz)
    return w.to(z.dtype)


def hscic(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, *, bandwidth: float = 1.0, ridge: float = 1e-5,
          weights: torch.Tensor | None = None) -> torch.Tensor:
    """The empirical HSCIC^2 of ``x _||_ y | z`` with Gaussian kernels (the module's equation).

    Parameters
    ----------
    x : torch.Tensor of shape (n, d_x)
        E.g. the embedding ``phi`` (the gradient flows through it).
    y : torch.Tensor of shape (n, d_y)
    z : torch.Tensor of shape (n, d_z)
    bandwidth : float
        ``sigma^2`` of every kernel.
    ridge : float
        ``lambda``; the ridge is ``n lambda``.
    weights : torch.Tensor of shape (n, n), optional
        Precomputed :func:`hscic_weights` of ``z``.

    Returns
    -------
    torch.Tensor
        A scalar, >= 0 up to rounding; 0 when x and y are independent given z in the sample.

    Raises
    ------
    TypeError, ValueError
        For an argument that is not a 2-d tensor of finite numbers, ``x``, ``y`` and ``z`` with different numbers
        of rows, ``weights`` that are not (n, n), or a ``bandwidth`` or ``ridge`` that is not a finite number > 0.

    References
    ----------
    Park & Muandet 2020, Sec. 5 (HSCIC); Seo et al. 2023, Sec. 4 (its use as PALR's regularizer).
    """
    n = _check_rows(x=_check_tensor(x, "x"), y=_check_tensor(y, "y"), z=_check_tensor(z, "z"))
    bandwidth = check_number(bandwidth, "bandwidth", minimum=0.0, strict=True)
    ridge = check_number(ridge, "ridge", minimum=0.0, strict=True)
    if weights is not None:
        _check_tensor(weights, "weights")
        if tuple(weights.shape) != (n, n):
            raise ValueError(f"weights must have shape ({n}, {n}) (hscic_weights of z); got {tuple(weights.shape)}")
    return _hscic(x, y, z, bandwidth, ridge, weights)


def _hscic(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, bandwidth: float, ridge: float,
           weights: torch.Tensor | None) -> torch.Tensor:
    w = _weights(z, bandwidth, ridge) if weights is None else weights
    kx, ky = _gram(x, bandwidth), _gram(y.to(x.dtype), bandwidth)
    kxw, kyw = kx @ w, ky @ w
    term1 = (w * ((kx * ky) @ w)).sum()
    term2 = (w * kxw * kyw).sum()
    term3 = ((w * kxw).sum(0) * (w * kyw).sum(0)).sum()
    return (term1 - 2.0 * term2 + term3) / w.shape[0]


@dataclass(frozen=True)
class PALRSettings(EncoderBCSettings):
    """PALR's settings: the penalty and the encoder sizes of the authors' code, our BC loop (module docstring).

    Attributes
    ----------
    penalty_weight : float
        Weight of HSCIC^2 in the loss (10, ``reg_coef`` in KAIST-AILab/palr); 0 gives plain BC on the same
        encoder architecture (a control for the penalty).
    bandwidth : float
        ``sigma^2`` of the Gaussian kernels (1).
    ridge : float
        ``lambda`` of the conditional mean embedding (1e-5, times the minibatch size).
    regularize : {"embedding", "action"}
        What must be independent of ``a_{t-1}`` given ``a_t``: ``phi`` (the paper's PALR) or the policy's action
        (standardized like ``a_t``).
    encoder_hidden, embedding_dim, head_hidden
        (128,), 64, (128,): ``layer_sizes=[128, 64, 128]``.
    epochs, batch_size, lr, weight_decay, members
        As in :class:`~deconf.il.history_bc.EncoderBCSettings`.
    """

    penalty_weight: float = 10.0
    bandwidth: float = 1.0
    ridge: float = 1e-5
    regularize: str = "embedding"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.penalty_weight, "penalty_weight", minimum=0.0)
        check_number(self.bandwidth, "bandwidth", minimum=0.0, strict=True)
        check_number(self.ridge, "ridge", minimum=0.0, strict=True)
        check_choice(self.regularize, "regularize", ("embedding", "action"))


class _HSCICPenalty:
    """``penalty_weight * HSCIC^2(phi, std(a_{t-1}) | std(a_t))`` on each minibatch (no state, no update)."""

    def __init__(self, policy: EncoderPolicy, actions: torch.Tensor, prev_actions: torch.Tensor,
                 settings: PALRSettings) -> None:
        self.policy = policy
        self.a_mean, sd = actions.mean(0), actions.std(0)
        self.a_std = torch.where(sd > 1e-6, sd, torch.ones_like(sd))
        sd = prev_actions.std(0)
        self.z = (actions - self.a_mean) / self.a_std
        self.y = (prev_actions - prev_actions.mean(0)) / torch.where(sd > 1e-6, sd, torch.ones_like(sd))
        self.settings = settings
        self._weights: tuple[torch.Tensor, torch.Tensor] | None = None  # (idx, W) of the current minibatch

    def update(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> None:
        if member == 0:  # the members share the minibatch, so they share W
            s = self.settings
            self._weights = (idx, _weights(self.z[idx], s.bandwidth, s.ridge))

    def penalty(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        s = self.settings
        if self._weights is None or self._weights[0] is not idx:
            raise RuntimeError("PALR's penalty was asked before update() saw this minibatch")
        if s.regularize == "action":
            phi = (self.policy.act(phi, member) - self.a_mean) / self.a_std
        return s.penalty_weight * _hscic(phi, self.y[idx], self.z[idx], s.bandwidth, s.ridge, self._weights[1])


def train_palr(inputs: Any, actions: Any, prev_actions: Any, settings: PALRSettings | None = None, *, seed: int,
               progress: bool = False) -> EncoderPolicy:
    """Fit PALR: BC on observation histories with an HSCIC penalty on ``phi _||_ a_{t-1} | a_t``.

    Parameters
    ----------
    inputs : array-like of shape (n, W p)
        History inputs (:meth:`deconf.il.history_bc.History.inputs`).
    actions : array-like of shape (n, a)
        Expert actions a_t.
    prev_actions : array-like of shape (n, a)
        The expert's previous actions a_{t-1}, zeros on an episode's first row
        (:attr:`~deconf.il.demonstrations.Demonstrations.prev_actions`); more past actions side by side
        (n, k a) are accepted and enter the kernel on y together.
    settings : PALRSettings, optional
        Default ``PALRSettings()``.
    seed : int
        Seeds the initialization and the minibatches (keyword-only).
    progress : bool
        A tqdm bar over epochs.

    Returns
    -------
    EncoderPolicy
        ``predict`` takes history inputs (n, W p).

    Raises
    ------
    TypeError
        For non-numeric data, settings that are not a :class:`PALRSettings`, no ``prev_actions``, or a ``progress``
        that is not True/False.
    ValueError
        For data with NaN or inf, fewer than 2 rows, or mismatched rows (the message names the argument).

    References
    ----------
    Seo, Hwang, Yang & Kim 2023, Algorithm 1 (PALR with HSCIC).

    Examples
    --------
    The actuator-leak toy (:class:`~deconf.il.toys.ActuatorLeakEnv`, no MuJoCo), whose two effort readings give the
    previous action away: 10 expert episodes, histories of W = 2 frames, a small PALR for 3 epochs:

    >>> import tempfile
    >>> from deconf.il.demonstrations import generate_demonstrations
    >>> from deconf.il.evaluate import evaluate
    >>> from deconf.il.history_bc import History
    >>> from deconf.il.toys import ACTUATOR_LEAK_COLUMNS, ACTUATOR_LEAK_ID, actuator_leak_expert
    >>> with tempfile.TemporaryDirectory() as root:
    ...     demos = generate_demonstrations(actuator_leak_expert(), 10, seed=0, env_id=ACTUATOR_LEAK_ID,
    ...                                     dataset_id="doc/actuator-leak-v0", root=root, progress=False)
    >>> history = History(2, ACTUATOR_LEAK_COLUMNS)
    >>> x = history.inputs(demos)  # [o_t, e_t, o_{t-1}, e_{t-1}]: sensor and actuator effort, two frames
    >>> x.shape, demos.prev_actions.shape
    ((1000, 4), (1000, 1))
    >>> import numpy as np
    >>> from deconf.il.palr import PALRSettings, train_palr
    >>> small = PALRSettings(epochs=3, members=1, encoder_hidden=(32,), embedding_dim=8, head_hidden=(32,))
    >>> policy = train_palr(x, demos.actions, demos.prev_actions, small, seed=0)
    >>> policy.predict(x[:5]).shape
    (5, 1)
    >>> np.array_equal(train_palr(x, demos.actions, demos.prev_actions, small, seed=0).predict(x), policy.predict(x))
    True

    The variant with the penalty on the policy's action instead of the embedding:

    >>> from dataclasses import replace
    >>> on_action = train_palr(x, demos.actions, demos.prev_actions, replace(small, regularize="action"), seed=0)
    >>> env_fn, wrap = history.env_fn(ACTUATOR_LEAK_ID), history.wrap_vector()  # the same inputs, online
    >>> evaluate(on_action, env_fn, 3, seed=1000, wrap_vector=wrap).returns.shape
    (3,)
    """
    settings = PALRSettings() if settings is None else settings
    if not isinstance(settings, PALRSettings):
        raise TypeError(f"settings must be a PALRSettings; got {type(settings).__name__}")
    check_seed(seed)
    check_flag(progress, "progress")
    if prev_actions is None:
        raise TypeError("prev_actions is required: the expert's previous actions (n, a), zeros on an episode's "
                        "first row (Demonstrations.prev_actions)")
    x, y, prev = check_training_data(inputs, actions, prev_actions)
    reg = None
    if settings.penalty_weight > 0:
        reg = lambda policy: _HSCICPenalty(policy, y, prev, settings)  # noqa: E731
    return train_encoder_policy(x, y, settings, seed=seed, regularizer=reg, progress=progress, desc="PALR")


__all__ = ["PALRSettings", "train_palr", "hscic", "hscic_weights", "gaussian_gram"]
