"""Factor models for substitute confounders, all Pyro models with a shared contract (:class:`FactorModel`)."""

from __future__ import annotations

from typing import Any

from sklearn.base import clone

from .base import FactorModel, NotFittedError
from .deep_exponential import DeepExponentialFamily
from .dmm import DeepMarkovModel
from .lgssm import LinearGaussianSSM
from .poisson import PoissonFactorization, quantile_counts
from .ppca import PPCA
from .vae import VAE

#: registry: name used by ``deconf.substitute(model=...)`` and saved files -> class
MODELS: dict[str, type[FactorModel]] = {m.kind: m for m in (PPCA, VAE, PoissonFactorization, DeepExponentialFamily, DeepMarkovModel, LinearGaussianSSM)}


def make(model: str | FactorModel, **params: Any) -> FactorModel:
    """A new, unfitted factor model: the one factory of the package.

    Parameters
    ----------
    model : str or FactorModel
        A registry name (a key of :data:`MODELS`, any case), built as ``MODELS[name](**params)``; or an instance,
        copied with :func:`sklearn.base.clone` (its hyperparameters, none of its fitted state) and then
        given ``set_params(**params)``. The instance itself is never changed.
    **params
        Hyperparameters, e.g. ``latent_dim=3``.

    Returns
    -------
    FactorModel

    Raises
    ------
    ValueError
        For an unknown model name, or (from ``set_params``) a hyperparameter the instance does not have.
    TypeError
        For anything that is neither a name nor a :class:`FactorModel`, or (from the constructor) an unknown
        hyperparameter for a name.

    Examples
    --------
    >>> make("ppca", latent_dim=3)
    PPCA(latent_dim=3, ddof=0, solver='auto', init='pca', max_iter=2000, tol=1e-10)
    >>> make(PPCA(2, ddof=1), latent_dim=4).get_params()["ddof"]
    1
    """
    if isinstance(model, FactorModel):
        return clone(model).set_params(**params)
    if isinstance(model, str):
        cls = MODELS.get(model.lower())
        if cls is None:
            raise ValueError(f"model must be one of {sorted(MODELS)} or a FactorModel instance; got {model!r}")
        return cls(**params)
    raise TypeError(f"model must be a name in {sorted(MODELS)} or a FactorModel instance; got {type(model).__name__} {model!r}")


__all__ = [
    "FactorModel", "NotFittedError", "PPCA", "VAE", "PoissonFactorization", "DeepExponentialFamily",
    "quantile_counts", "MODELS", "DeepMarkovModel", "LinearGaussianSSM", "make",
]  # fmt: skip
