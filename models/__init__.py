"""Factor models for substitute confounders, all Pyro models with a shared contract (:class:`FactorModel`).

Static models of rows x (n, p): :class:`PPCA`, :class:`VAE`, :class:`PoissonFactorization`,
:class:`DeepExponentialFamily`; sequence models of episodes: :class:`LinearGaussianSSM`, :class:`DeepMarkovModel`.
:data:`MODELS` maps the names that :func:`deconf.substitute`, :func:`deconf.compare` and saved files use to the
classes, and :func:`make` builds one by name.

>>> from deconf.models import MODELS, make
>>> sorted(MODELS)
['def', 'dmm', 'lgssm', 'pf', 'ppca', 'vae']
>>> type(make("lgssm", latent_dim=4)).__name__, MODELS["lgssm"].sequential
('LinearGaussianSSM', True)
"""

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

#: registry: name used by ``deconf.substitute(model=...)`` and saved files -> class; the static models, then
#: the sequence ones (``cls.sequential``), in the order the study's tables list them
MODELS: dict[str, type[FactorModel]] = {m.kind: m for m in (PPCA, VAE, PoissonFactorization, DeepExponentialFamily,
                                                             LinearGaussianSSM, DeepMarkovModel)}


def make(model: str | FactorModel, **params: Any) -> FactorModel:
    """A new, unfitted factor model with validated hyperparameters: the one factory of the package.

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
        Its hyperparameters are checked here (:meth:`FactorModel._check_params`), so a bad value fails before
        any data is touched; the constructors themselves only store their arguments (scikit-learn's rule).

    Raises
    ------
    ValueError
        For an unknown model name, a hyperparameter the instance does not have (from ``set_params``), or a bad
        hyperparameter value.
    TypeError
        For anything that is neither a name nor a :class:`FactorModel`, an unknown hyperparameter for a name
        (from the constructor), or a hyperparameter of the wrong type.

    Examples
    --------
    >>> make("ppca", latent_dim=3)
    PPCA(latent_dim=3, ddof=0, solver='auto', init='pca', max_iter=2000, tol=1e-10)
    >>> make(PPCA(2, ddof=1), latent_dim=4).get_params()["ddof"]
    1
    """
    if isinstance(model, FactorModel):
        fm = clone(model).set_params(**params)
    elif isinstance(model, str):
        cls = MODELS.get(model.lower())
        if cls is None:
            raise ValueError(f"model must be one of {sorted(MODELS)} or a FactorModel instance; got {model!r}")
        fm = cls(**params)
    else:
        raise TypeError(
            f"model must be a name in {sorted(MODELS)} or a FactorModel instance; got {type(model).__name__} {model!r}"
        )
    fm._check_params()
    return fm


__all__ = [
    "FactorModel", "NotFittedError", "PPCA", "VAE", "PoissonFactorization", "DeepExponentialFamily",
    "quantile_counts", "MODELS", "DeepMarkovModel", "LinearGaussianSSM", "make",
]  # fmt: skip
