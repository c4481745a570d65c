"""Behavioral cloning: an MLP regressed on expert actions (MSE), optionally graph-conditioned.

A graph-conditioned policy (de Haan et al. 2019, Sec. 4) takes ``[x * G, G]``: the standardized input
``x`` (d,) with each column switched on or off by a binary mask ``G`` (d,), and the mask itself. During
training ``G ~ Bernoulli(0.5)`` independently per sample and per input column, resampled every batch, so
one network represents the policy for all ``2^d`` causal graphs; :mod:`deconf.il.mask_intervention`
then searches over ``G`` at test time. With ``groups`` (a partition of the d columns into K groups, e.g.
kept state | previous action | z) one Bernoulli(0.5) is drawn per group and copied to its columns, so the
network only has to represent the ``2^K`` graphs that will be searched. Masked columns are set to the
training mean (0 after standardization), not to a raw 0.

Robust BC (``robust=True``, measured with ``benchmarks/robust_bc.py``): a 3-member ensemble (mean action)
of tanh-squashed MLPs (output scaled to the action bound) trained with AdamW weight decay 1e-4. On the
bundled expert's 25 Hopper-v5 demonstrations (oracle observation, 20 episodes per seed) the plain recipe
(linear output, Adam) collapsed on seed 3 (906, 28% of the expert) and fell to 1103 on one episode of
seed 4; tanh + AdamW alone had 10-seed mean 3098 (97% of the expert) but seed 0 at 2529 (79%); the
ensemble, whose first member is exactly that single network, lifted seed 0 to 3178.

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
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

Groups = tuple[tuple[int, ...], ...]

#: The settings ``robust=True`` fills in (any of them can still be overridden by keyword).
ROBUST_BC = {"output": "tanh", "optimizer": "adamw", "weight_decay": 1e-4, "members": 3}
#: The settings of the original plain BC (``robust=False``).
PLAIN_BC = {"output": "linear", "optimizer": "adam", "weight_decay": 0.0, "members": 1}


def validate_groups(groups: Sequence[Sequence[int]], d: int) -> Groups:
    """Check that ``groups`` partitions ``range(d)`` (each column in exactly one non-empty group)."""
    out = tuple(tuple(int(i) for i in g) for g in groups)
    flat = sorted(i for g in out for i in g)
    if any(len(g) == 0 for g in out) or flat != list(range(d)):
        raise ValueError(f"groups must partition the {d} input columns into non-empty groups, got {groups}")
    return out


def group_masks(group_mask: np.ndarray, groups: Groups, d: int) -> np.ndarray:
    """Expand per-group masks (..., K) to per-column masks (..., d)."""
    g = np.asarray(group_mask)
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
        if output not in ("linear", "tanh"):
            raise ValueError(f"output must be 'linear' or 'tanh', got {output!r}")
        if members < 1:
            raise ValueError("members must be >= 1")
        self.input_dim, self.action_dim = int(input_dim), int(action_dim)
        self.hidden, self.graph_conditioned = tuple(int(h) for h in hidden), bool(graph_conditioned)
        self.output, self.members = output, int(members)
        self.columns = None if columns is None else tuple(int(c) for c in columns)
        if self.columns is not None and (not self.columns or not all(0 <= c < self.input_dim for c in self.columns)):
            raise ValueError(f"columns must be a non-empty subset of range({self.input_dim}), got {columns}")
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

    def members_forward(self, x: torch.Tensor, mask: torch.Tensor | None = None,
                        noise_std: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
        """Each member's actions (M, n, a) for raw inputs ``x`` (n, d) (training uses this)."""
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
        out = self.net(h)[None] if self.members == 1 else torch.stack([net(h) for net in self.nets])
        return self.action_scale * torch.tanh(out) if self.output == "tanh" else out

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
            raise ValueError(f"expected inputs with {self.input_dim} columns, got shape {tuple(x.shape)}")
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


def _validation_split(episode_ids: np.ndarray, val_frac: float, seed: int) -> np.ndarray:
    """(n,) bool, True for the rows of ``ceil(val_frac * E)`` held-out episodes (chosen by ``seed``)."""
    eps = np.unique(episode_ids)
    n_val = int(np.ceil(val_frac * len(eps)))
    if not 0 < n_val < len(eps):
        raise ValueError(f"val_frac={val_frac} leaves no training or no validation episode of {len(eps)}")
    val = np.random.default_rng(seed).choice(eps, n_val, replace=False)
    return np.isin(episode_ids, val)


def train_bc(
    inputs: np.ndarray,
    actions: np.ndarray,
    *,
    epochs: int = 50,
    batch_size: int = 256,
    lr: float = 1e-3,
    hidden: tuple[int, ...] = (256, 256),
    weight_decay: float | None = None,
    seed: int = 0,
    graph_conditioned: bool = False,
    progress: bool = True,
    robust: bool = False,
    output: str | None = None,
    optimizer: str | None = None,
    members: int | None = None,
    input_noise: float = 0.0,
    val_frac: float = 0.0,
    episode_ids: np.ndarray | None = None,
    groups: Sequence[Sequence[int]] | None = None,
    columns: Sequence[int] | None = None,
) -> BCPolicy:
    """Fit a BC policy by minibatch Adam(W) on the mean squared error to the expert actions.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
        Policy inputs, e.g. ``Demonstrations.inputs(...)``.
    actions : array-like of shape (n, a)
        Expert actions.
    epochs, batch_size, lr
        Optimization settings (shuffled minibatches, the last partial batch kept).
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
    robust : bool
        Use the robust recipe :data:`ROBUST_BC` (3-member tanh ensemble, AdamW 1e-4) for every setting
        not given.
    output : {"linear", "tanh"}, optional
        Output layer (default: linear, tanh with ``robust``). The tanh bound per action column is
        ``max(1, max |actions|)`` (1 for Hopper's [-1, 1] actions).
    optimizer : {"adam", "adamw"}, optional
        Default: adam, adamw with ``robust``.
    members : int, optional
        Ensemble size (default 1, 3 with ``robust``). Members differ in their initialization only (same
        minibatches; member 0 follows exactly the single network's trajectory); the action is their mean.
    input_noise : float
        Std of Gaussian noise added to the standardized inputs during training (noise injection).
    val_frac : float
        If > 0, hold out this fraction of the demonstration episodes (needs ``episode_ids``), compute
        their MSE after every epoch and return the checkpoint with the lowest one (early stopping by
        checkpoint selection). The policy's ``val_losses_`` attribute holds the curve.
    episode_ids : array-like of shape (n,), optional
        Episode of each row, for ``val_frac``.
    groups : sequence of sequence of int, optional
        Partition of the d columns (e.g. ``[state_cols, prev_action_cols, z_cols]``); with
        ``graph_conditioned`` one mask bit is drawn per group and sample. Stored on the policy.
    columns : sequence of int, optional
        Train on these input columns only (the policy still takes all d columns): a plain BC on a
        chosen graph (:func:`refit_bc`).

    Returns
    -------
    BCPolicy
        In eval mode, with ``input_mean`` / ``input_std`` from ``inputs`` (std floored at 1e-6 -> 1).
    """
    preset = {**(ROBUST_BC if robust else PLAIN_BC)}
    for key, val in (("output", output), ("optimizer", optimizer), ("weight_decay", weight_decay),
                     ("members", members)):
        if val is not None:
            preset[key] = val
    if preset["optimizer"] not in ("adam", "adamw"):
        raise ValueError(f"optimizer must be 'adam' or 'adamw', got {preset['optimizer']!r}")
    members = int(preset["members"])
    x = torch.as_tensor(np.asarray(inputs), dtype=torch.float32)
    y = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"inputs (n, d) and actions (n, a) must be 2-d with equal n, got {tuple(x.shape)}, "
                         f"{tuple(y.shape)}")
    n, d = x.shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = BCPolicy(d, y.shape[1], hidden, graph_conditioned=graph_conditioned, output=preset["output"],
                          members=members, columns=columns, groups=groups)
    dm = policy.mask_dim
    xs = x if columns is None else x[:, list(policy.columns)]
    std = xs.std(0)
    policy.input_mean.copy_(xs.mean(0))
    policy.input_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
    if preset["output"] == "tanh":
        policy.action_scale.copy_(torch.clamp(y.abs().max(0).values, min=1.0))
    val = np.zeros(n, dtype=bool)
    if val_frac > 0:
        if episode_ids is None:
            raise ValueError("val_frac > 0 needs episode_ids")
        val = _validation_split(np.asarray(episode_ids), val_frac, seed)
    train_idx = torch.as_tensor(np.flatnonzero(~val))
    xv, yv = x[torch.as_tensor(val)], y[torch.as_tensor(val)]
    gen = torch.Generator().manual_seed(seed + 1)
    opt_cls = torch.optim.AdamW if preset["optimizer"] == "adamw" else torch.optim.Adam
    opt = opt_cls(policy.parameters(), lr=lr, weight_decay=preset["weight_decay"])
    n_groups = len(policy.groups) if policy.groups is not None else dm
    expand = None
    if policy.groups is not None:
        expand = torch.zeros(n_groups, dm)
        for k, cols in enumerate(policy.groups):
            expand[k, list(cols)] = 1.0
    best, best_loss, val_losses = None, float("inf"), []
    n_train = len(train_idx)
    policy.train()
    for _ in tqdm(range(epochs), desc="BC", disable=not progress, leave=False):
        perm = train_idx[torch.randperm(n_train, generator=gen)]
        for start in range(0, n_train, batch_size):
            idx = perm[start:start + batch_size]
            mask = None
            if graph_conditioned:
                mask = torch.bernoulli(torch.full((len(idx), n_groups), 0.5), generator=gen)
                if expand is not None:
                    mask = mask @ expand
            if members == 1 and input_noise == 0:
                loss = torch.mean((policy(x[idx], mask) - y[idx]) ** 2)
            else:
                out = policy.members_forward(x[idx], mask, input_noise, gen)
                loss = torch.mean((out - y[idx]) ** 2) * members
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if val.any():
            with torch.no_grad():
                vl = float(torch.mean((policy(xv) - yv) ** 2))
            val_losses.append(vl)
            if vl < best_loss:
                best_loss, best = vl, copy.deepcopy(policy.state_dict())
    if best is not None:
        policy.load_state_dict(best)
    policy.val_losses_ = np.asarray(val_losses)
    return policy.eval()


def refit_bc(inputs: np.ndarray, actions: np.ndarray, mask: np.ndarray, *, robust: bool = True,
             **kwargs) -> BCPolicy:
    """A plain (by default robust) BC on exactly the inputs a chosen graph keeps.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
    actions : array-like of shape (n, a)
    mask : array-like of shape (d,)
        The chosen per-input graph (e.g. ``MaskResult.mask``); columns with a 0 are not used.
    robust : bool
        Passed to :func:`train_bc`, as are ``kwargs`` (``epochs``, ``seed``, ``progress``, ...).

    Returns
    -------
    BCPolicy
        Not graph-conditioned; takes all d columns (so it runs in the same environment) and reads only
        ``columns = flatnonzero(mask)``.
    """
    cols = np.flatnonzero(np.asarray(mask) > 0)
    if len(cols) == 0:
        raise ValueError("the chosen graph keeps no input")
    return train_bc(inputs, actions, robust=robust, columns=cols.tolist(), **kwargs)
