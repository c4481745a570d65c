"""Behavioral cloning: an MLP regressed on expert actions (MSE), optionally graph-conditioned.

A graph-conditioned policy (de Haan et al. 2019, Sec. 4) takes ``[x * G, G]``: the standardized input
``x`` (d,) with each column switched on or off by a binary mask ``G`` (d,), and the mask itself. During
training ``G ~ Bernoulli(0.5)`` independently per sample and per input column, resampled every batch, so
one network represents the policy for all ``2^d`` causal graphs; :mod:`deconf.il.mask_intervention`
then searches over ``G`` at test time. With ``groups`` (a partition of the d columns into K groups, e.g.
kept state | previous action | z) one Bernoulli(0.5) is drawn per group and copied to its columns, so the
network only has to represent the ``2^K`` graphs that will be searched. Masked columns are set to the
training mean (0 after standardization), not to a raw 0.

Robust BC (:meth:`BCConfig.robust`): a 3-member ensemble (mean action) of tanh-squashed MLPs (output scaled to
the action bound) trained with AdamW weight decay 1e-4. How it compares with the plain recipe (linear output,
Adam) over many training seeds is measured by ``benchmarks/robust_bc.py``; the numbers are in
``results/remedies/RESULTS.md`` (section "Robust BC").

References
----------
Pomerleau 1991, "Efficient Training of Artificial Neural Networks for Autonomous Navigation".
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning".
Loshchilov & Hutter 2019, "Decoupled Weight Decay Regularization" (AdamW).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from deconf.il.validation import (check_array, check_choice, check_columns, check_flag, check_hidden, check_int,
                                  check_number, check_seed)

Groups = tuple[tuple[int, ...], ...]



@dataclass(frozen=True)
class BCConfig:
    """The BC recipe: every training setting of :func:`train_bc`, passed whole (``train_bc(x, y, config)``).

    The defaults are the original plain BC; :meth:`robust` is the robust recipe. Per-call arguments (the data,
    ``seed``, ``graph_conditioned``, ``groups``, ``columns``, ``episode_ids``, ``progress``) are not part of it.

    Attributes
    ----------
    epochs : int
        Passes over the training rows (shuffled minibatches, the last partial batch kept).
    batch_size : int
        Rows per minibatch.
    lr : float
        Adam(W) learning rate.
    hidden : tuple of int
        Hidden widths of each member network (ReLU), default 2 x 256.
    weight_decay : float
        The optimizer's weight decay.
    output : {"linear", "tanh"}
        Output layer; the tanh bound per action column (a,) is ``max(1, max |actions|)``.
    optimizer : {"adam", "adamw"}
        Adam (``weight_decay`` is an L2 penalty) or AdamW (decoupled decay).
    members : int
        Ensemble size M (members differ in their initialization only; the action is their mean).
    input_noise : float
        Std of Gaussian noise added to the standardized inputs during training.
    val_frac : float
        If > 0, the fraction of demonstration episodes held out for checkpoint selection (needs
        ``episode_ids``).
    batched : bool or None
        How an ensemble is trained: stacked (True), one by one (False), or stacked where that is exact (None).

    Raises
    ------
    TypeError
        For a count that is not an integer, a number that is not a number, ``hidden`` that is not a sequence
        of integers, or ``batched`` that is not True, False or None.
    ValueError
        For a count below 1 (``epochs``, ``batch_size``, ``members``, a hidden width), a non-positive ``lr``, a
        negative ``weight_decay`` or ``input_noise``, ``val_frac`` outside [0, 1), or an unknown ``output`` /
        ``optimizer``. Each message names the field.

    Examples
    --------
    >>> from deconf.il.bc import BCConfig
    >>> BCConfig.robust(epochs=30).members, BCConfig.robust().output, BCConfig().optimizer
    (3, 'tanh', 'adam')
    >>> BCConfig.from_kwargs(robust=True, members=1) == BCConfig.robust(members=1)
    True
    >>> BCConfig(epochs=0)
    Traceback (most recent call last):
        ...
    ValueError: epochs must be at least 1; got 0
    """

    epochs: int = 50
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    weight_decay: float = 0.0
    output: str = "linear"
    optimizer: str = "adam"
    members: int = 1
    input_noise: float = 0.0
    val_frac: float = 0.0
    batched: bool | None = None

    def __post_init__(self) -> None:
        # every field checked here, once (the checks of deconf.il.validation); counts and widths stored as ints
        for name in ("epochs", "batch_size"):
            object.__setattr__(self, name, check_int(getattr(self, name), name, minimum=1))
        check_number(self.lr, "lr", minimum=0.0, strict=True)
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        check_number(self.weight_decay, "weight_decay", minimum=0.0)
        check_choice(self.output, "output", ("linear", "tanh"))
        check_choice(self.optimizer, "optimizer", ("adam", "adamw"))
        object.__setattr__(self, "members", check_int(self.members, "members", minimum=1))
        check_number(self.input_noise, "input_noise", minimum=0.0)
        check_number(self.val_frac, "val_frac", minimum=0.0, maximum=1.0, strict_max=True)
        if self.batched is not None:
            object.__setattr__(self, "batched", check_flag(self.batched, "batched"))

    @classmethod
    def robust(cls, **overrides: Any) -> "BCConfig":
        """The robust recipe: a 3-member ensemble of tanh-squashed MLPs trained by AdamW with weight decay 1e-4
        (any field can be overridden, e.g. ``BCConfig.robust(epochs=30)``)."""
        return cls(**{"output": "tanh", "optimizer": "adamw", "weight_decay": 1e-4, "members": 3, **overrides})

    @classmethod
    def from_kwargs(cls, config: "BCConfig | None" = None, *, robust: bool | None = None,
                    **settings: Any) -> "BCConfig":
        """The config that :func:`train_bc`'s keyword arguments describe: ``config`` (default: the plain recipe,
        or :meth:`robust` with ``robust=True``) with every setting that is not None applied.

        Raises
        ------
        TypeError
            For a setting :class:`BCConfig` does not have, a ``config`` that is not a BCConfig, or a ``robust``
            that is not True/False.
        ValueError
            For both ``config`` and ``robust``, or a setting the fields refuse.
        """
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(settings) - names)
        if unknown:
            raise TypeError(f"BC has no setting {', '.join(unknown)}; the settings are {', '.join(sorted(names))}")
        if robust is not None:
            check_flag(robust, "robust")
        given = {k: v for k, v in settings.items() if v is not None}
        if config is None:
            return cls.robust(**given) if robust else cls(**given)
        if not isinstance(config, BCConfig):
            raise TypeError(f"config must be a BCConfig; got {type(config).__name__}")
        if robust is not None:
            raise ValueError("give config or robust, not both (BCConfig.robust() is the robust recipe)")
        return replace(config, **given) if given else config

    def to_dict(self) -> dict[str, Any]:
        """The fields as a dict (``hidden`` a tuple)."""
        return asdict(self)


#: The robust recipe (:meth:`BCConfig.robust`).
ROBUST_BC = BCConfig.robust()
#: The original plain BC (``BCConfig()``).
PLAIN_BC = BCConfig()


def validate_groups(groups: Sequence[Sequence[int]], d: int) -> Groups:
    """Check that ``groups`` partitions ``range(d)`` (each column in exactly one non-empty group)."""
    if isinstance(groups, (str, bytes)) or not hasattr(groups, "__iter__"):
        raise TypeError(f"groups must be a sequence of sequences of column indices; got {groups!r}")
    out = []
    for g in groups:
        if isinstance(g, (str, bytes)) or not hasattr(g, "__iter__"):
            raise TypeError(f"groups must be a sequence of sequences of column indices; got {groups!r}")
        if any(isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) for i in g):
            raise TypeError(f"groups must hold integer column indices; got {groups!r}")
        out.append(tuple(int(i) for i in g))
    out = tuple(out)
    flat = sorted(i for g in out for i in g)
    if any(len(g) == 0 for g in out) or flat != list(range(d)):
        raise ValueError(f"groups must partition the {d} input columns into non-empty groups, got {groups}")
    return out


def group_masks(group_mask: np.ndarray, groups: Groups, d: int) -> np.ndarray:
    """Expand per-group masks (..., K) to per-column masks (..., d).

    Raises ``ValueError`` if ``groups`` does not partition ``range(d)`` or ``group_mask``'s last axis does not
    have one entry per group (K = ``len(groups)``); ``TypeError`` for a non-numeric mask or a non-integer ``d``."""
    d = check_int(d, "d", minimum=1)
    groups = validate_groups(groups, d)
    g = np.asarray(group_mask)
    check_array(g, "group_mask", ndim=max(g.ndim, 1), min_rows=0)
    if g.ndim == 0 or g.shape[-1] != len(groups):
        raise ValueError(f"group_mask must have one entry per group on its last axis ({len(groups)} groups); got "
                         f"shape {g.shape}")
    out = np.zeros((*g.shape[:-1], d), dtype=g.dtype)
    for k, cols in enumerate(groups):
        out[..., list(cols)] = g[..., k : k + 1]
    return out


class BCPolicy(nn.Module):
    """MLP policy (or a small ensemble of them) with input standardization stored as buffers.

    Parameters
    ----------
    input_dim : int
        d, width of the policy input (e.g. ``[x, prev_action, z]``).
    action_dim : int
        a, width of the action.
    hidden : tuple of int
        Hidden widths, ReLU activations; default ``(256, 256)``.
    graph_conditioned : bool
        If True the network input is ``[x * G, G]`` (2d',) for a mask ``G`` (d',).
    output : {"linear", "tanh"}
        Output layer: linear, or ``action_scale * tanh(.)`` (actions bounded by ``action_scale``).
    members : int
        Ensemble size M; the action is the mean of the M members' outputs.
    columns : sequence of int, optional
        Use only these input columns (d' of them); the policy still takes all d columns, so it runs in
        the same environment as a policy on every input (a refit on a chosen graph, :func:`refit_bc`).
    groups : sequence of sequence of int, optional
        Column groups (a partition of the d' columns) the masks were sampled over in training; read
        by :func:`~deconf.il.mask_intervention.mask_intervention` as its default search space.

    Attributes
    ----------
    input_mean, input_std : torch.Tensor
        Buffers (d',), set from the training inputs by :func:`train_bc`.
    action_scale : torch.Tensor
        Buffer (a,), the tanh output's bound (ones for a linear output).
    nets : torch.nn.ModuleList
        The M member networks (``net`` is the first).
    """

    def __init__(self, input_dim: int, action_dim: int, hidden: tuple[int, ...] = (256, 256),
                 graph_conditioned: bool = False, *, output: str = "linear", members: int = 1,
                 columns: Sequence[int] | None = None, groups: Sequence[Sequence[int]] | None = None) -> None:
        super().__init__()
        check_int(input_dim, "input_dim", minimum=1)
        check_int(action_dim, "action_dim", minimum=1)
        check_choice(output, "output", ("linear", "tanh"))
        check_int(members, "members", minimum=1)
        check_flag(graph_conditioned, "graph_conditioned")
        self.input_dim, self.action_dim = int(input_dim), int(action_dim)
        self.hidden, self.graph_conditioned = check_hidden(hidden), bool(graph_conditioned)
        self.output, self.members = output, int(members)
        self.columns = None if columns is None else check_columns(columns, "columns", self.input_dim)
        width_in = self.input_dim if self.columns is None else len(self.columns)
        self.groups = None if groups is None else validate_groups(groups, width_in)
        nets = []
        for _ in range(self.members):
            layers: list[nn.Module] = []
            width = 2 * width_in if self.graph_conditioned else width_in
            for h in self.hidden:
                layers += [nn.Linear(width, h), nn.ReLU()]
                width = h
            layers.append(nn.Linear(width, self.action_dim))
            nets.append(nn.Sequential(*layers))
        self.nets = nn.ModuleList(nets)
        self.register_buffer("input_mean", torch.zeros(width_in))
        self.register_buffer("input_std", torch.ones(width_in))
        self.register_buffer("action_scale", torch.ones(self.action_dim))
        self.register_buffer("_cols", torch.as_tensor(self.columns or (), dtype=torch.long), persistent=False)

    @property
    def net(self) -> nn.Sequential:
        """The first (or only) member network."""
        return self.nets[0]

    def network_input(self, x: torch.Tensor, mask: torch.Tensor | None = None, noise_std: float = 0.0,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """The input (n, w) every member network reads, for raw inputs ``x`` (n, d): the used columns,
        standardized, with optional training noise, and for a graph-conditioned policy ``[x * G, G]`` (w = 2d')."""
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"calling a BCPolicy takes a torch tensor, got {type(x).__name__}; use "
                            "policy.predict(inputs) for numpy arrays")
        if self.columns is not None:
            x = x.index_select(-1, self._cols)
        h = (x - self.input_mean) / self.input_std
        if noise_std > 0:
            h = h + noise_std * torch.randn(h.shape, generator=generator)
        if self.graph_conditioned:
            m = torch.ones_like(h) if mask is None else mask.to(h.dtype).expand_as(h)
            h = torch.cat([h * m, m], dim=-1)
        elif mask is not None:
            raise ValueError("mask given to a policy that is not graph-conditioned")
        return h

    def squash(self, out: torch.Tensor) -> torch.Tensor:
        """The output layer's bound: ``action_scale * tanh(out)`` for a tanh output, else ``out`` unchanged."""
        return self.action_scale * torch.tanh(out) if self.output == "tanh" else out

    def members_forward(self, x: torch.Tensor, mask: torch.Tensor | None = None,
                        noise_std: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
        """Each member's actions (M, n, a) for raw inputs ``x`` (n, d) (training uses this)."""
        h = self.network_input(x, mask, noise_std, generator)
        return self.squash(self.net(h)[None] if self.members == 1 else torch.stack([net(h) for net in self.nets]))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Actions (n, a) for raw inputs ``x`` (n, d) and a mask (d',) or (n, d') (all ones if None)."""
        out = self.members_forward(x, mask)
        return out[0] if self.members == 1 else out.mean(0)

    @property
    def mask_dim(self) -> int:
        """Width of a mask (d', the used columns)."""
        return len(self.input_mean)

    @torch.inference_mode()
    def predict(self, inputs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Actions for inputs.

        Parameters
        ----------
        inputs : array-like of shape (n, d) or (d,)
        mask : array-like of shape (d',) or (n, d'), optional
            Binary mask for a graph-conditioned policy (one for all rows, or one per row); all ones
            by default.

        Returns
        -------
        numpy.ndarray of shape (n, a) or (a,)
        """
        x = torch.as_tensor(np.asarray(inputs), dtype=torch.float32)
        single = x.ndim == 1
        if single:
            x = x[None]
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"inputs must have {self.input_dim} columns (the width the policy was trained on); got "
                             f"shape {tuple(x.shape)}: the observations must be laid out as the training inputs")
        m = None
        if mask is not None:
            m = torch.as_tensor(np.asarray(mask), dtype=torch.float32)
            if m.shape not in ((self.mask_dim,), (len(x), self.mask_dim)):
                raise ValueError(f"mask must have shape ({self.mask_dim},) or ({len(x)}, {self.mask_dim}), "
                                 f"got {tuple(m.shape)}")
        out = self(x, m).numpy()
        return out[0] if single else out

    def save(self, path: str | Path) -> Path:
        """Write weights and hyperparameters to a deconf file (:mod:`deconf.io`: safetensors, type
        ``"bc_policy"``, with a checksum); :func:`load_policy` reads it."""
        from deconf import io

        meta = {"version": BC_VERSION, "input_dim": str(self.input_dim),
                "action_dim": str(self.action_dim), "hidden": json.dumps(list(self.hidden)),
                "graph_conditioned": json.dumps(self.graph_conditioned), "output": self.output,
                "members": str(self.members), "columns": json.dumps(self.columns),
                "groups": json.dumps(self.groups)}
        return io.write(path, self.state_dict(), meta, type="bc_policy")


#: the layout of a policy's tensors: "1" one linear network stored as ``net.*`` without ``action_scale``,
#: "2" the ``nets.*`` members and ``action_scale``
BC_VERSION = "2"


def load_policy(path: str | Path) -> BCPolicy:
    """Load a :class:`BCPolicy` written by :meth:`BCPolicy.save` (no unpickling).

    Reads deconf files of type ``"bc_policy"`` and the earlier ``format="deconf.bc"`` files (layout versions
    1 and 2).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file is corrupt (damaged bytes, a checksum mismatch, broken metadata or tensors that do not fit
        the stored hyperparameters), not a BC policy, or from an unknown version.
    """
    from deconf import io

    tensors, meta = io.read(path, type="bc_policy")
    version = meta.get("version")
    if version not in ("1", "2"):
        raise ValueError(f"{path}: unsupported deconf BC policy version {version!r}; this deconf reads 1 and 2")
    try:
        columns, groups = json.loads(meta.get("columns", "null")), json.loads(meta.get("groups", "null"))
        pol = BCPolicy(int(meta["input_dim"]), int(meta["action_dim"]), tuple(json.loads(meta["hidden"])),
                       graph_conditioned=json.loads(meta["graph_conditioned"]), output=meta.get("output", "linear"),
                       members=int(meta.get("members", "1")), columns=columns, groups=groups)
    except (KeyError, TypeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path} is a corrupt BC policy file: invalid metadata ({type(e).__name__}: {e})") from None
    state = tensors
    if version == "1":  # one linear network stored as "net.*", no action_scale
        state = {(f"nets.0.{k[4:]}" if k.startswith("net.") else k): v for k, v in state.items()}
        state.setdefault("action_scale", torch.ones(pol.action_dim))
    try:
        pol.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{path} is a corrupt BC policy file: its tensors do not fit its hyperparameters ({first})"
                         ) from None
    return pol.eval()


class StackedMembers:
    """The M member networks of a :class:`BCPolicy`, stacked for one batched forward and backward per minibatch.

    Layer l's M weight matrices are stacked into one leaf tensor (M, out, in) (the members' own layout) and
    the biases into (M, out). The first layer, whose input every member shares, runs member by member
    (``F.linear``, the arithmetic of the members' own ``nn.Linear``); every later layer is one
    ``torch.baddbmm`` over the stack instead of M matrix products, and the optimizer updates 2L stacked
    tensors instead of 2LM. :meth:`write_back` copies the stacked values into the policy's members.

    Whether this is the sequential members' arithmetic to the last bit depends on the host's matrix kernels
    (a batched product may block its sums differently from M single ones, for some shapes):
    :func:`train_bc` checks it per shape with :func:`batched_is_exact` and falls back to the members one by
    one where it is not.

    Parameters
    ----------
    policy : BCPolicy
        With ``members >= 1``; its members' current values are the starting point.
    """

    def __init__(self, policy: BCPolicy) -> None:
        self.policy = policy
        self.linears = [[m for m in net if isinstance(m, nn.Linear)] for net in policy.nets]
        with torch.no_grad():
            self.weights = [torch.stack([lin[i].weight for lin in self.linears]).requires_grad_()
                            for i in range(len(self.linears[0]))]
            self.biases = [torch.stack([lin[i].bias for lin in self.linears]).requires_grad_()
                           for i in range(len(self.linears[0]))]

    def parameters(self) -> list[torch.Tensor]:
        """The stacked leaves: weight and bias of each layer (2L tensors)."""
        return [t for pair in zip(self.weights, self.biases) for t in pair]

    def members_forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, noise_std: float = 0.0,
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """Each member's actions (M, n, a), as :meth:`BCPolicy.members_forward`."""
        h = self.policy.network_input(x, mask, noise_std, generator)
        w, b = self.weights[0], self.biases[0]
        h = torch.stack([F.linear(h, w[m], b[m]) for m in range(len(w))])
        for w, b in zip(self.weights[1:], self.biases[1:]):
            h = torch.baddbmm(b[:, None], torch.relu(h), w.transpose(1, 2))
        return self.policy.squash(h)

    @torch.no_grad()
    def write_back(self) -> None:
        """Copy the stacked values into the policy's member networks."""
        for m, lins in enumerate(self.linears):
            for lin, w, b in zip(lins, self.weights, self.biases):
                lin.weight.copy_(w[m])
                lin.bias.copy_(b[m])


def _train_step(model: BCPolicy | StackedMembers, opt: torch.optim.Optimizer, xb: torch.Tensor, yb: torch.Tensor,
                mask: torch.Tensor | None, members: int, input_noise: float,
                gen: torch.Generator) -> torch.Tensor:
    """One optimizer step on a minibatch; returns each member's MSE on it (M,), detached."""
    if members == 1 and input_noise == 0:
        out = model(xb, mask)
        loss = torch.mean((out - yb) ** 2)
        out = out[None]
    else:
        out = model.members_forward(xb, mask, input_noise, gen)
        loss = torch.mean((out - yb) ** 2) * members
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return ((out.detach() - yb) ** 2).mean((1, 2))


#: :func:`batched_is_exact`'s answers in this process, by shapes and settings
_EXACT: dict[tuple, bool] = {}


def batched_is_exact(policy: BCPolicy, batch_sizes: Sequence[int], optimizer: str, lr: float,
                     weight_decay: float) -> bool:
    """Whether :class:`StackedMembers` trains members of ``policy``'s shapes bit for bit as the members one by one.

    Runs one optimizer step per batch size (random data, fresh networks of the same widths, the same optimizer
    settings) both ways and compares every weight with ``torch.equal``; the answer is cached per shapes, settings,
    thread count and default dtype. A batched product and M single ones either run the same kernel (identical
    for all data) or block their sums differently (different in the last bits for almost any data), so random
    data decides it.

    Parameters
    ----------
    policy : BCPolicy
        Supplies the shapes: network input width, hidden widths, action width, output layer and M.
    batch_sizes : sequence of int
        The minibatch sizes of the fit (the full one and the last, partial one).
    optimizer : {"adam", "adamw"}
    lr, weight_decay : float
    """
    width = policy.net[0].in_features
    sizes = tuple(int(b) for b in batch_sizes)
    key = (width, policy.hidden, policy.action_dim, policy.output, policy.members, sizes, optimizer, float(lr),
           float(weight_decay), torch.get_num_threads(), str(torch.get_default_dtype()))
    if key not in _EXACT:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            one_by_one = BCPolicy(width, policy.action_dim, policy.hidden, output=policy.output,
                                  members=policy.members)
        stacked = StackedMembers(copy.deepcopy(one_by_one))
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(sum(sizes), width, generator=gen)
        y = torch.randn(sum(sizes), policy.action_dim, generator=gen)
        opt_cls = torch.optim.AdamW if optimizer == "adamw" else torch.optim.Adam
        for model, params in ((one_by_one, list(one_by_one.parameters())), (stacked, stacked.parameters())):
            opt = opt_cls(params, lr=lr, weight_decay=weight_decay)
            start = 0
            for b in sizes:
                _train_step(model, opt, x[start:start + b], y[start:start + b], None, policy.members, 0.0, gen)
                start += b
        stacked.write_back()
        _EXACT[key] = all(torch.equal(p, q) for p, q in zip(one_by_one.parameters(),
                                                              stacked.policy.parameters()))
    return _EXACT[key]


def _validation_split(episode_ids: np.ndarray, val_frac: float, seed: int) -> np.ndarray:
    """(n,) bool, True for the rows of ``ceil(val_frac * E)`` held-out episodes (chosen by ``seed``)."""
    eps = np.unique(episode_ids)
    n_val = int(np.ceil(val_frac * len(eps)))
    if not 0 < n_val < len(eps):
        raise ValueError(f"val_frac={val_frac} leaves no training or no validation episode of {len(eps)}")
    val = np.random.default_rng(seed).choice(eps, n_val, replace=False)
    return np.isin(episode_ids, val)


#: the :func:`train_bc` arguments that are not part of the recipe (:class:`BCConfig`): the data and this fit's own
PER_CALL = ("seed", "graph_conditioned", "progress", "episode_ids", "groups", "columns")


def _check_train_args(inputs: np.ndarray, actions: np.ndarray, args: dict) -> tuple[np.ndarray, np.ndarray]:
    """The data and the per-call :func:`train_bc` arguments, checked before anything is computed (the recipe's
    fields were checked by :class:`BCConfig`); returns the data as numpy arrays."""
    x = check_array(inputs, "inputs", min_rows=2)
    y = check_array(actions, "actions", min_rows=2)
    if len(x) != len(y):
        raise ValueError(f"inputs and actions must have the same number of rows; got {len(x)} and {len(y)}")
    check_seed(args["seed"])
    for flag in ("graph_conditioned", "progress"):
        check_flag(args[flag], flag)
    if args["episode_ids"] is not None:
        ids = check_array(args["episode_ids"], "episode_ids", ndim=1, integer=True)
        if len(ids) != len(x):
            raise ValueError(f"episode_ids must have one entry per row of inputs ({len(x)}); got {len(ids)}")
    if args["columns"] is not None:
        check_columns(args["columns"], "columns", x.shape[1])
    return x, y


def train_bc(
    inputs: np.ndarray,
    actions: np.ndarray,
    config: BCConfig | None = None,
    *,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    hidden: tuple[int, ...] | None = None,
    weight_decay: float | None = None,
    seed: int = 0,
    graph_conditioned: bool = False,
    progress: bool = True,
    robust: bool | None = None,
    output: str | None = None,
    optimizer: str | None = None,
    members: int | None = None,
    input_noise: float | None = None,
    val_frac: float | None = None,
    episode_ids: np.ndarray | None = None,
    groups: Sequence[Sequence[int]] | None = None,
    columns: Sequence[int] | None = None,
    batched: bool | None = None,
) -> BCPolicy:
    """Fit a BC policy by minibatch Adam(W) on the mean squared error to the expert actions.

    The recipe is a :class:`BCConfig`, passed whole (``train_bc(x, y, BCConfig.robust())``) or described by
    keyword arguments (``train_bc(x, y, robust=True, epochs=30)``); a keyword given with a ``config`` overrides
    that field (:meth:`BCConfig.from_kwargs`). A recipe keyword left at None keeps the config's value.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
        Policy inputs, e.g. ``Demonstrations.inputs(...)``.
    actions : array-like of shape (n, a)
        Expert actions.
    config : BCConfig, optional
        The recipe (default: ``BCConfig()``, the plain one, or ``BCConfig.robust()`` with ``robust``).
    epochs, batch_size, lr
        Optimization settings (shuffled minibatches, the last partial batch kept; default 50, 256, 1e-3).
    hidden : tuple of int
        Hidden widths (default 2 x 256 ReLU).
    weight_decay : float, optional
        Adam's L2 penalty, or AdamW's decoupled decay (default: 0, or 1e-4 with ``robust``).
    seed : int
        Seeds weight init, shuffling, masks, noise and the validation split (global torch RNG untouched).
    graph_conditioned : bool
        Train with masks ``G ~ Bernoulli(0.5)`` of shape (batch, d), resampled every batch.
    progress : bool
        Show a tqdm bar over epochs.
    robust : bool, optional
        Start from the robust recipe :meth:`BCConfig.robust` (3-member tanh ensemble, AdamW 1e-4) instead of
        the plain one (not with ``config``).
    output : {"linear", "tanh"}, optional
        Output layer (default: linear, tanh with ``robust``). The tanh bound per action column is
        ``max(1, max |actions|)`` (1 for Hopper's [-1, 1] actions).
    optimizer : {"adam", "adamw"}, optional
        Default: adam, adamw with ``robust``.
    members : int, optional
        Ensemble size (default 1, 3 with ``robust``). Members differ in their initialization only (same
        minibatches; member 0 follows exactly the single network's trajectory); the action is their mean.
    input_noise : float, optional
        Std of Gaussian noise added to the standardized inputs during training (noise injection; default 0).
    val_frac : float, optional
        If > 0, hold out this fraction of the demonstration episodes (needs ``episode_ids``), compute
        their MSE after every epoch and return the checkpoint with the lowest one (early stopping by
        checkpoint selection; default 0). The policy's ``val_losses_`` attribute holds the curve.
    episode_ids : array-like of shape (n,), optional
        Episode of each row, for ``val_frac``.
    groups : sequence of sequence of int, optional
        Partition of the d columns (e.g. ``[state_cols, prev_action_cols, z_cols]``); with
        ``graph_conditioned`` one mask bit is drawn per group and sample. Stored on the policy.
    columns : sequence of int, optional
        Train on these input columns only (the policy still takes all d columns): a plain BC on a
        chosen graph (:func:`refit_bc`).
    batched : bool, optional
        How an ensemble (M > 1) is trained: ``True`` stacks the members into one batched network
        (:class:`StackedMembers`: one ``baddbmm`` per layer after the first, one optimizer update of the stacked
        tensors), ``False`` runs them one by one, and ``None`` (the config's default) stacks them where that gives
        the one-by-one numbers bit for bit (:func:`batched_is_exact`, checked once per shape on this host; the case
        for the study's Hopper policies here) and otherwise runs them one by one. Forced with ``True`` on shapes
        where the check fails, the members' rounding differs in the last bits and so their trajectories drift apart
        (the same recipe, the same numbers in distribution, not the same numbers). Single networks ignore it.

    Returns
    -------
    BCPolicy
        In eval mode, with ``input_mean`` / ``input_std`` from ``inputs`` (std floored at 1e-6 -> 1), and
        ``train_losses_`` (epochs, M): each member's training MSE per epoch (mean over the epoch's minibatches,
        weighted by their rows, measured before each step).

    Raises
    ------
    TypeError
        For non-numeric data, a non-integer count or seed, or a flag (``robust``, ...) that is not True/False.
    ValueError
        For data that is not 2-D, has fewer than 2 rows, NaN or inf, or rows that do not match; a count below 1
        (``epochs``, ``batch_size``, ``members``), a non-positive ``lr``, a negative ``weight_decay`` or
        ``input_noise``, ``val_frac`` outside [0, 1), an unknown ``output`` / ``optimizer``, ``columns`` out of
        range or repeated, ``groups`` that do not partition the columns, both ``config`` and ``robust``. Each
        message names the argument.
    """
    x_in, y_in = _check_train_args(inputs, actions, locals())  # locals() holds the parameters only, here
    cfg = BCConfig.from_kwargs(config, robust=robust, epochs=epochs, batch_size=batch_size, lr=lr, hidden=hidden,
                               weight_decay=weight_decay, output=output, optimizer=optimizer, members=members,
                               input_noise=input_noise, val_frac=val_frac, batched=batched)
    return _fit(x_in, y_in, cfg, seed=seed, graph_conditioned=graph_conditioned, progress=progress,
                episode_ids=episode_ids, groups=groups, columns=columns)


def _fit(x_in: np.ndarray, y_in: np.ndarray, cfg: BCConfig, *, seed: int, graph_conditioned: bool, progress: bool,
         episode_ids: np.ndarray | None, groups: Sequence[Sequence[int]] | None,
         columns: Sequence[int] | None) -> BCPolicy:
    """:func:`train_bc` on checked data and a checked recipe."""
    seed = int(seed)  # a numpy integer too (torch.Generator takes Python ints only)
    epochs, batch_size, lr, hidden = cfg.epochs, cfg.batch_size, cfg.lr, cfg.hidden
    input_noise, val_frac, batched, members = cfg.input_noise, cfg.val_frac, cfg.batched, cfg.members
    x = torch.as_tensor(x_in, dtype=torch.float32)
    y = torch.as_tensor(y_in, dtype=torch.float32)
    for name, raw, t in (("inputs", x_in, x), ("actions", y_in, y)):
        if not bool(torch.isfinite(t).all()):  # finite in float64, but not in the policy's float32
            raise ValueError(f"{name} has values up to {float(np.abs(raw).max()):.3g} in magnitude, beyond float32's "
                             "range; rescale it")
    n, d = x.shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = BCPolicy(d, y.shape[1], hidden, graph_conditioned=graph_conditioned, output=cfg.output,
                          members=members, columns=columns, groups=groups)
    dm = policy.mask_dim
    xs = x if columns is None else x[:, list(policy.columns)]
    std = xs.std(0)
    policy.input_mean.copy_(xs.mean(0))
    policy.input_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
    if cfg.output == "tanh":
        policy.action_scale.copy_(torch.clamp(y.abs().max(0).values, min=1.0))
    val = np.zeros(n, dtype=bool)
    if val_frac > 0:
        if episode_ids is None:
            raise ValueError("val_frac > 0 needs episode_ids")
        val = _validation_split(np.asarray(episode_ids), val_frac, seed)
    train_idx = torch.as_tensor(np.flatnonzero(~val))
    xv, yv = x[torch.as_tensor(val)], y[torch.as_tensor(val)]
    gen = torch.Generator().manual_seed(seed + 1)
    n_train = len(train_idx)
    sizes = [min(batch_size, n_train)] + ([n_train % batch_size] if n_train > batch_size and n_train % batch_size else [])
    stacked = None
    if members > 1 and (batched or (batched is None and batched_is_exact(
            policy, sizes, cfg.optimizer, lr, cfg.weight_decay))):
        stacked = StackedMembers(policy)
    model = policy if stacked is None else stacked
    opt_cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    opt = opt_cls(list(policy.parameters()) if stacked is None else stacked.parameters(), lr=lr,
                  weight_decay=cfg.weight_decay)
    n_groups = len(policy.groups) if policy.groups is not None else dm
    expand = None
    if policy.groups is not None:
        expand = torch.zeros(n_groups, dm)
        for k, cols in enumerate(policy.groups):
            expand[k, list(cols)] = 1.0
    best, best_loss, val_losses, train_losses = None, float("inf"), [], []
    policy.train()
    for _ in tqdm(range(epochs), desc="BC", disable=not progress, leave=False):
        perm = train_idx[torch.randperm(n_train, generator=gen)]
        epoch_loss = torch.zeros(members)
        for start in range(0, n_train, batch_size):
            idx = perm[start:start + batch_size]
            mask = None
            if graph_conditioned:
                mask = torch.bernoulli(torch.full((len(idx), n_groups), 0.5), generator=gen)
                if expand is not None:
                    mask = mask @ expand
            epoch_loss += len(idx) * _train_step(model, opt, x[idx], y[idx], mask, members, input_noise, gen)
        train_losses.append((epoch_loss / n_train).tolist())
        if stacked is not None:
            stacked.write_back()
        if val.any():
            with torch.no_grad():
                vl = float(torch.mean((policy(xv) - yv) ** 2))
            val_losses.append(vl)
            if vl < best_loss:
                best_loss, best = vl, copy.deepcopy(policy.state_dict())
    if best is not None:
        policy.load_state_dict(best)
    policy.val_losses_ = np.asarray(val_losses)
    policy.train_losses_ = np.asarray(train_losses)
    return policy.eval()


def refit_bc(inputs: np.ndarray, actions: np.ndarray, mask: np.ndarray, config: BCConfig | None = None, *,
             robust: bool | None = None, **kwargs) -> BCPolicy:
    """A plain (by default robust) BC on exactly the inputs a chosen graph keeps.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
    actions : array-like of shape (n, a)
    mask : array-like of shape (d,)
        The chosen per-input graph (e.g. ``MaskResult.mask``); columns with a 0 are not used.
    config : BCConfig, optional
        The recipe (default: the robust one, :meth:`BCConfig.robust`).
    robust : bool, optional
        Passed to :func:`train_bc` (True when no ``config`` is given), as are ``kwargs`` (``epochs``, ``seed``,
        ``progress``, ...).

    Returns
    -------
    BCPolicy
        Not graph-conditioned; takes all d columns (so it runs in the same environment) and reads only
        ``columns = flatnonzero(mask)``.
    """
    x = check_array(inputs, "inputs", min_rows=2)
    m = check_array(mask, "mask", ndim=1, width=None)
    if len(m) != x.shape[1] or not np.isin(m, (0, 1)).all():
        raise ValueError(f"mask must be a 0/1 vector with one entry per input column ({x.shape[1]}); got {m!r}")
    cols = np.flatnonzero(m > 0)
    if len(cols) == 0:
        raise ValueError("mask keeps no input: the chosen graph must keep at least one column")
    if config is None and robust is None:
        robust = True
    return train_bc(inputs, actions, config, robust=robust, columns=cols.tolist(), **kwargs)
