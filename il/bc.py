"""Behavioral cloning: an MLP regressed on expert actions (MSE), optionally graph-conditioned.

A graph-conditioned policy (de Haan et al. 2019, Sec. 4) takes ``[x * G, G]``: the standardized input
``x`` (d,) with each column switched on or off by a binary mask ``G`` (d,), and the mask itself. During
training ``G ~ Bernoulli(0.5)`` independently per sample and per input column, resampled every batch, so
one network represents the policy for all ``2^d`` causal graphs; :mod:`deconf.il.mask_intervention`
then searches over ``G`` at test time. Masked columns are set to the training mean (0 after
standardization), not to a raw 0.

References
----------
Pomerleau 1991, "Efficient Training of Artificial Neural Networks for Autonomous Navigation".
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm


class BCPolicy(nn.Module):
    """MLP policy with input standardization stored as buffers.

    Parameters
    ----------
    input_dim : int
        d, width of the policy input (e.g. ``[x, prev_action, z]``).
    action_dim : int
        a, width of the action.
    hidden : tuple of int
        Hidden widths, ReLU activations; default ``(256, 256)``. The output layer is linear.
    graph_conditioned : bool
        If True the network input is ``[x * G, G]`` (2d,) for a mask ``G`` (d,).

    Attributes
    ----------
    input_mean, input_std : torch.Tensor
        Buffers (d,), set from the training inputs by :func:`train_bc`.
    """

    def __init__(self, input_dim: int, action_dim: int, hidden: tuple[int, ...] = (256, 256),
                 graph_conditioned: bool = False) -> None:
        super().__init__()
        self.input_dim, self.action_dim = int(input_dim), int(action_dim)
        self.hidden, self.graph_conditioned = tuple(int(h) for h in hidden), bool(graph_conditioned)
        layers: list[nn.Module] = []
        width = 2 * self.input_dim if self.graph_conditioned else self.input_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, self.action_dim))
        self.net = nn.Sequential(*layers)
        self.register_buffer("input_mean", torch.zeros(self.input_dim))
        self.register_buffer("input_std", torch.ones(self.input_dim))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Actions (n, a) for raw inputs ``x`` (n, d) and a mask (d,) or (n, d) (all ones if None)."""
        h = (x - self.input_mean) / self.input_std
        if self.graph_conditioned:
            m = torch.ones_like(h) if mask is None else mask.to(h.dtype).expand_as(h)
            h = torch.cat([h * m, m], dim=-1)
        elif mask is not None:
            raise ValueError("mask given to a policy that is not graph-conditioned")
        return self.net(h)

    @torch.inference_mode()
    def predict(self, inputs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Actions for inputs.

        Parameters
        ----------
        inputs : array-like of shape (n, d) or (d,)
        mask : array-like of shape (d,) or (n, d), optional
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
            if m.shape not in ((self.input_dim,), (len(x), self.input_dim)):
                raise ValueError(f"mask must have shape ({self.input_dim},) or ({len(x)}, {self.input_dim}), "
                                 f"got {tuple(m.shape)}")
        out = self(x, m).numpy()
        return out[0] if single else out

    def save(self, path: str | Path) -> None:
        """Write weights and hyperparameters to a safetensors file."""
        from safetensors.torch import save_file

        meta = {"format": "deconf.bc", "version": "1", "input_dim": str(self.input_dim),
                "action_dim": str(self.action_dim), "hidden": json.dumps(list(self.hidden)),
                "graph_conditioned": json.dumps(self.graph_conditioned)}
        save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, str(path), metadata=meta)


def load_policy(path: str | Path) -> BCPolicy:
    """Load a :class:`BCPolicy` written by :meth:`BCPolicy.save` (no unpickling)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != "deconf.bc":
        raise ValueError(f"{path} is not a deconf BC policy file (format={meta.get('format')!r})")
    pol = BCPolicy(int(meta["input_dim"]), int(meta["action_dim"]), tuple(json.loads(meta["hidden"])),
                   graph_conditioned=json.loads(meta["graph_conditioned"]))
    pol.load_state_dict(load_file(str(path)))
    return pol.eval()


def train_bc(
    inputs: np.ndarray,
    actions: np.ndarray,
    *,
    epochs: int = 50,
    batch_size: int = 256,
    lr: float = 1e-3,
    hidden: tuple[int, ...] = (256, 256),
    weight_decay: float = 0.0,
    seed: int = 0,
    graph_conditioned: bool = False,
    progress: bool = True,
) -> BCPolicy:
    """Fit a BC policy by minibatch Adam on the mean squared error to the expert actions.

    Parameters
    ----------
    inputs : array-like of shape (n, d)
        Policy inputs, e.g. ``Demonstrations.inputs(...)``.
    actions : array-like of shape (n, a)
        Expert actions.
    epochs, batch_size, lr, weight_decay
        Optimization settings (Adam; shuffled minibatches, the last partial batch kept).
    hidden : tuple of int
        Hidden widths (default 2 x 256 ReLU).
    seed : int
        Seeds weight init, shuffling and masks (global torch RNG state is left untouched).
    graph_conditioned : bool
        Train with masks ``G ~ Bernoulli(0.5)`` of shape (batch, d), resampled every batch.
    progress : bool
        Show a tqdm bar over epochs.

    Returns
    -------
    BCPolicy
        In eval mode, with ``input_mean`` / ``input_std`` from ``inputs`` (std floored at 1e-6 -> 1).
    """
    x = torch.as_tensor(np.asarray(inputs), dtype=torch.float32)
    y = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"inputs (n, d) and actions (n, a) must be 2-d with equal n, got {tuple(x.shape)}, "
                         f"{tuple(y.shape)}")
    n, d = x.shape
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = BCPolicy(d, y.shape[1], hidden, graph_conditioned=graph_conditioned)
    std = x.std(0)
    policy.input_mean.copy_(x.mean(0))
    policy.input_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
    gen = torch.Generator().manual_seed(seed + 1)
    opt = torch.optim.Adam(policy.parameters(), lr=lr, weight_decay=weight_decay)
    policy.train()
    for _ in tqdm(range(epochs), desc="BC", disable=not progress, leave=False):
        perm = torch.randperm(n, generator=gen)
        for start in range(0, n, batch_size):
            idx = perm[start:start + batch_size]
            mask = None
            if graph_conditioned:
                mask = torch.bernoulli(torch.full((len(idx), d), 0.5), generator=gen)
            loss = torch.mean((policy(x[idx], mask) - y[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return policy.eval()
