"""deconf: substitute confounders with probabilistic factor models, and robust imitation learning.

>>> import deconf
>>> sub = deconf.substitute(x, model="ppca", latent_dim=2, seed=0)   # doctest: +SKIP
>>> sub.z, sub.augmented, sub.transform(x_new)                       # doctest: +SKIP
"""

from __future__ import annotations

from deconf.io import load, save_model
from deconf.substitute import Substitution, substitute

__version__ = "0.1.0"
__all__ = ["substitute", "Substitution", "compare", "load", "save_model", "__version__"]


def __getattr__(name: str):  # PEP 562: ``deconf.compare`` without importing the checks (xarray, scipy) up front
    if name == "compare":
        from deconf.checks import compare

        return compare
    raise AttributeError(f"module 'deconf' has no attribute {name!r}")
