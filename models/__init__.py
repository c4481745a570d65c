"""Factor models for substitute confounders, all Pyro models with a shared contract (:class:`FactorModel`)."""

from __future__ import annotations

from .base import FactorModel, NotFittedError
from .deep_exponential import DeepExponentialFamily
from .dmm import DeepMarkovModel
from .lgssm import LinearGaussianSSM
from .poisson import PoissonFactorization, quantile_counts
from .ppca import PPCA
from .vae import VAE

#: registry: name used by ``deconf.substitute(model=...)`` and saved files -> class
MODELS: dict[str, type[FactorModel]] = {m.kind: m for m in (PPCA, VAE, PoissonFactorization, DeepExponentialFamily, DeepMarkovModel, LinearGaussianSSM)}

__all__ = [
    "FactorModel", "NotFittedError", "PPCA", "VAE", "PoissonFactorization", "DeepExponentialFamily",
    "quantile_counts", "MODELS", "DeepMarkovModel", "LinearGaussianSSM",
]  # fmt: skip
