"""Network building blocks of the amortized factor models (VAE, PF, DEF, DMM), kept apart from the models.

- :func:`mlp`: linear layers with tanh between them;
- :class:`MaskedEncoder`: the amortized encoder every static SVI model uses, an MLP from u = [t(x) * m, m]
  (transformed data with unobserved entries zeroed, and the observed-entries mask) to the location and the
  positive scale of q(z | x_obs), with :meth:`MaskedEncoder.init_output` to start it at a fixed q;
- :func:`masked_input`, :func:`loc_scale`, :func:`positive`, :func:`softplus_inv`: the pieces of that encoder,
  also used by the DMM's GRU guide;
- :func:`column_moments`: the per-feature mean and scale of the observed entries (standardisation constants).

Every function performs exactly the floating-point operations the models performed before they were moved
here, in the same order, and creates parameters in the same order (so a seed gives the same fit).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn.functional import softplus

#: added to every softplus scale so that scales stay positive in float32
SCALE_FLOOR = 1e-4


def softplus_inv(y: float) -> float:
    """The raw value whose softplus is ``y`` (> 0): log(exp(y) - 1)."""
    return math.log(math.expm1(y))


def positive(raw: torch.Tensor) -> torch.Tensor:
    """A positive scale from an unconstrained tensor: softplus(raw) + 1e-4."""
    return softplus(raw) + SCALE_FLOOR


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Linear layers of the given widths with tanh between them (a single Linear when len(sizes) == 2)."""
    return nn.Sequential(*_mlp_layers(sizes))


def _mlp_layers(sizes: Sequence[int]) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return layers


def masked_input(u: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Encoder input [u * m, m] (m = 1 everywhere without a mask): (..., p) -> (..., 2p)."""
    m = torch.ones_like(u) if mask is None else mask.to(u.dtype)
    return torch.cat([u * m, m], -1)


def loc_scale(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a (..., 2k) network output into a location and a positive scale, (..., k) each."""
    loc, raw = out.chunk(2, -1)
    return loc, positive(raw)


class MaskedEncoder(nn.Sequential):
    """Amortized encoder q(z | x_obs): an :func:`mlp` from u = [t(x) * m, m] (2p) to (loc, scale) (k each).

    It *is* the ``nn.Sequential`` of its layers (so ``encoder[-1]`` is the output layer and the parameter names
    are those of a plain MLP); calling it on ``(u, mask)`` returns ``(loc, scale)``, scale = softplus + 1e-4.

    Parameters
    ----------
    p : int
        Features of x.
    hidden : sequence of int
        Hidden widths.
    k : int
        Width of the location (and of the scale).
    """

    def __init__(self, p: int, hidden: Sequence[int], k: int) -> None:
        super().__init__(*_mlp_layers([2 * p, *hidden, 2 * k]))

    def forward(self, u: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        """(loc, scale) of q for the transformed data ``u`` (n, p) and its observed-entries ``mask`` (n, p)."""
        h = masked_input(u, mask)
        for layer in self:
            h = layer(h)
        return loc_scale(h)

    def init_output(self, loc: float, scale: float) -> None:
        """Start at q = (loc, scale) for every input: shrink the last weights by 10, set the last biases."""
        last = self[-1]
        k = last.out_features // 2
        with torch.no_grad():
            last.weight.mul_(0.1)
            last.bias[:k] = loc
            last.bias[k:] = softplus_inv(scale)


def column_moments(x: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-feature mean and standard deviation (floored at 1e-6) of the observed entries: (n, p) -> (p,), (p,)."""
    m = torch.ones_like(x) if mask is None else mask.to(x.dtype)
    cnt = m.sum(0).clamp_min(1.0)
    mean = (x * m).sum(0) / cnt
    var = (((x - mean) * m) ** 2).sum(0) / cnt
    return mean, var.sqrt().clamp_min(1e-6)
