"""FCA: fighting copycat agents with a target-conditioned adversary (Wen et al. 2020).

BC-OH can read the previous action off the observation history and copy it. FCA splits the policy into an encoder
``phi_t = E(o_{t-W+1..t})`` and a head ``a_t = F(phi_t)`` (:class:`~deconf.il.history_bc.EncoderPolicy`) and trains
an adversary ``D`` to predict the previous expert action from the embedding *and the current expert action*,
``D([phi_t, a_t]) ~ a_{t-1}``. Conditioning on the target ``a_t`` means the adversary only scores what ``phi_t``
knows about ``a_{t-1}`` beyond ``a_t`` itself, the copycat shortcut, not the information that any good policy
needs. The encoder and head imitate and fool the adversary, a min-max game played by alternating updates on each
minibatch: first ``adversary_steps`` adversary steps on ``MSE(D([phi, a_t]), a_{t-1})`` with ``phi`` fixed, then
one policy step on

.. math::

    \\mathrm{MSE}(F(\\phi_t), a_t) - \\lambda_{adv}\\, \\mathrm{MSE}(D([\\phi_t, a_t]), a_{t-1})
        + \\beta\\, \\tfrac{1}{2} \\sum_{i \\in \\text{batch}} \\lVert \\phi_i \\rVert^2 .

The last term, an information bottleneck on the embedding, keeps the game bounded: the adversary's error is
unbounded above, and without it the encoder wins by blowing the embedding up.

Hyperparameters (:class:`FCASettings`) and where they come from. From the authors' code
(AlvinWen428/fighting-copycat-agents: ``imitation_learning/models/gan_model``, ``factory.py``): adversary weight
1.0 (``gan_loss_weight``; the README's Hopper command uses 2.0), adversary learning rate twice the policy's
(``discriminator_lr=4e-4`` against ``learning_rate=2e-4``), Adam betas (0.5, 0.999) for the adversary, encoder
``3 x 300`` LeakyReLU(0.2) to a 100-dim embedding, head and adversary ``LeakyReLU -> Linear(300) -> LeakyReLU ->
Linear``, the squared error to the previous action a_{t-1} (zeros on an episode's first row). From PALR's
reimplementation of FCA (KAIST-AILab/palr, ``train.py`` and ``imitation/fca.py``), the FCA of the benchmark we
follow: 5 adversary steps per policy step (``inner_steps = 5``) and the bottleneck ``beta = 0.01`` on the
minibatch *sum* (``info_bottleneck_loss_coef``, ``0.5 * (h ** 2).sum()``). The authors' code takes one adversary
step, at a policy learning rate 5x below ours, and no bottleneck (it keeps the checkpoint with the best
validation loss, which stops before a divergence). We keep PALR's choices because our loop trains for a fixed
number of epochs and keeps the last iterate: with one adversary step, or with the weight 2.0 of the authors' Hopper
command even at 5 steps, the game can diverge, and without the bottleneck the encoder blows the embedding up and
the BC error grows instead of falling (the runs that showed it are in the documentation's imitation-learning
guide). (The bottleneck is on the sum, so its pull grows with the minibatch: 256 rows here, 1024 in PALR's code.)
Our choices: no BatchNorm in the encoder (the code has one after each hidden layer), the robust BC recipe of
:mod:`deconf.il.history_bc` (tanh-bounded output, AdamW 1e-4 for the policy, a 3-member ensemble, each member
with its own adversary), ``train_bc``'s 50 epochs of minibatches of 256 at lr 1e-3 (adversary 2e-3) instead of 300k
steps of 64 at 2e-4 with early stopping and learning-rate decay on a validation loss, and squared errors averaged
over action columns (the code sums them; the ratio of the two terms is the same when a_{t-1} and a_t have the same
width).

References
----------
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS (code: github.com/AlvinWen428/fighting-copycat-agents).
Ganin & Lempitsky 2015, "Unsupervised Domain Adaptation by Backpropagation" (adversarial feature learning).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from deconf.il.history_bc import (EncoderBCSettings, EncoderPolicy, leaky_mlp, check_training_data, check_widths,
                                  train_encoder_policy)
from deconf.il.validation import check_flag, check_int, check_number, check_seed


@dataclass(frozen=True)
class FCASettings(EncoderBCSettings):
    """FCA's settings: the adversary and encoder sizes of the authors' code, our BC loop (module docstring).

    Attributes
    ----------
    adversary_weight : float
        ``lambda_adv`` (1.0); 0 gives plain BC on the same encoder architecture (a control for the adversary).
    adversary_lr : float
        The adversary's Adam learning rate (2e-3: twice ``lr``, the code's ratio).
    adversary_steps : int
        Adversary steps per policy step (5, PALR's reimplementation of FCA).
    adversary_hidden : tuple of int
        (300,).
    embedding_penalty : float
        ``beta`` of the bottleneck ``beta * 0.5 * sum_i ||phi_i||^2`` over the minibatch (0.01).
    encoder_hidden, embedding_dim, head_hidden
        (300, 300, 300), 100, (300,).
    epochs, batch_size, lr, weight_decay, members
        As in :class:`~deconf.il.history_bc.EncoderBCSettings`.
    """

    encoder_hidden: tuple[int, ...] = (300, 300, 300)
    embedding_dim: int = 100
    head_hidden: tuple[int, ...] = (300,)
    adversary_weight: float = 1.0
    adversary_lr: float = 2e-3
    adversary_steps: int = 5
    adversary_hidden: tuple[int, ...] = (300,)
    embedding_penalty: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.adversary_weight, "adversary_weight", minimum=0.0)
        check_number(self.adversary_lr, "adversary_lr", minimum=0.0, strict=True)
        check_int(self.adversary_steps, "adversary_steps", minimum=1)
        check_number(self.embedding_penalty, "embedding_penalty", minimum=0.0)
        object.__setattr__(self, "adversary_hidden", check_widths(self.adversary_hidden, "adversary_hidden",
                                                                  allow_empty=True))


class _Adversaries:
    """One target-conditioned adversary ``D_m([phi, a_t]) -> a_{t-1}`` per ensemble member, with its own Adam."""

    def __init__(self, policy: EncoderPolicy, actions: torch.Tensor, prev_actions: torch.Tensor,
                 settings: FCASettings) -> None:
        self.actions, self.prev, self.settings = actions, prev_actions, settings
        width = policy.embedding_dim + actions.shape[1]
        self.nets = nn.ModuleList([leaky_mlp(width, settings.adversary_hidden, prev_actions.shape[1],
                                        leading_activation=True) for _ in range(policy.members)])
        self.opts = [torch.optim.Adam(net.parameters(), lr=settings.adversary_lr, betas=(0.5, 0.999))
                     for net in self.nets]

    def _error(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        pred = self.nets[member](torch.cat([phi, self.actions[idx]], dim=1))
        return torch.mean((pred - self.prev[idx]) ** 2)

    def update(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> None:
        for _ in range(self.settings.adversary_steps):
            self.opts[member].zero_grad(set_to_none=True)
            self._error(member, phi, idx).backward()
            self.opts[member].step()

    def penalty(self, member: int, phi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        s = self.settings
        return -s.adversary_weight * self._error(member, phi, idx) + s.embedding_penalty * 0.5 * (phi * phi).sum()


def train_fca(inputs: Any, actions: Any, prev_actions: Any, settings: FCASettings | None = None, *, seed: int,
              progress: bool = False) -> EncoderPolicy:
    """Fit FCA: BC on observation histories whose embedding fools a target-conditioned adversary.

    Parameters
    ----------
    inputs : array-like of shape (n, W p)
        History inputs (:meth:`deconf.il.history_bc.History.inputs`).
    actions : array-like of shape (n, a)
        Expert actions a_t.
    prev_actions : array-like of shape (n, a)
        The expert's previous actions a_{t-1}, zeros on an episode's first row
        (:attr:`~deconf.il.demonstrations.Demonstrations.prev_actions`).
    settings : FCASettings, optional
        Default ``FCASettings()``.
    seed : int
        Seeds the policy's and the adversaries' initialization and the minibatches (keyword-only).
    progress : bool
        A tqdm bar over epochs.

    Returns
    -------
    EncoderPolicy
        ``predict`` takes history inputs (n, W p); the adversaries are discarded.

    Raises
    ------
    TypeError
        For non-numeric data, settings that are not an :class:`FCASettings`, no ``prev_actions``, or a ``progress``
        that is not True/False.
    ValueError
        For data with NaN or inf, fewer than 2 rows, or mismatched rows (the message names the argument).

    References
    ----------
    Wen, Lin, Darrell, Jayaraman & Gao 2020, Sec. 4 (the target-conditioned adversary).

    Examples
    --------
    The actuator-leak toy (:class:`~deconf.il.toys.ActuatorLeakEnv`, no MuJoCo), whose two effort readings give the
    previous action away: 10 expert episodes, histories of W = 2 frames, a small FCA for 3 epochs:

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
    >>> from deconf.il.fca import FCASettings, train_fca
    >>> small = FCASettings(epochs=3, members=1, encoder_hidden=(32,), embedding_dim=8, head_hidden=(32,),
    ...                     adversary_hidden=(32,))
    >>> policy = train_fca(x, demos.actions, demos.prev_actions, small, seed=0)
    >>> policy.predict(x[:5]).shape
    (5, 1)
    >>> env_fn, wrap = history.env_fn(ACTUATOR_LEAK_ID), history.wrap_vector()  # the same inputs, online
    >>> evaluate(policy, env_fn, 3, seed=1000, wrap_vector=wrap).returns.shape
    (3,)
    """
    settings = FCASettings() if settings is None else settings
    if not isinstance(settings, FCASettings):
        raise TypeError(f"settings must be an FCASettings; got {type(settings).__name__}")
    check_seed(seed)
    check_flag(progress, "progress")
    if prev_actions is None:
        raise TypeError("prev_actions is required: the expert's previous actions (n, a), zeros on an episode's "
                        "first row (Demonstrations.prev_actions)")
    x, y, prev = check_training_data(inputs, actions, prev_actions)
    reg = None
    if settings.adversary_weight > 0:
        reg = lambda policy: _Adversaries(policy, y, prev, settings)  # noqa: E731
    return train_encoder_policy(x, y, settings, seed=seed, regularizer=reg, progress=progress, desc="FCA")


__all__ = ["FCASettings", "train_fca"]
