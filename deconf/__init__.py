"""deconf: substitute confounders with probabilistic factor models, and robust imitation learning.

>>> import deconf
>>> sub = deconf.substitute(x, model="ppca", latent_dim=2, seed=0)   # doctest: +SKIP
>>> sub.z, sub.augmented, sub.transform(x_new)                       # doctest: +SKIP
"""

from __future__ import annotations

from deconf.io import load, save_model
from deconf.substitute import Substitution, substitute

__version__ = "0.1.0"
__all__ = ["substitute", "Substitution", "load", "save_model", "__version__"]
