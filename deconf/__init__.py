"""deconf: substitute confounders with probabilistic factor models, and robust imitation learning.

Fit a factor model to the observed causes x (n, p); its posterior mean z = E[Z | x] (n, k) substitutes for
the unobserved confounders, and a held-out predictive check says whether the model is good enough for that:

>>> import deconf
>>> from deconf.testing import ppca_data
>>> x = ppca_data(300, 6, 2, seed=0).x
>>> sub = deconf.substitute(x, model="ppca", latent_dim=2, seed=0, check_kwargs={"num_samples": 50})
>>> sub.z.shape, sub.augmented.shape, sub.transform(x[:4]).shape
((300, 2), (300, 8), (4, 2))
>>> sub.check.rejected()  # the per-row p-values of the true model are calibrated
False

The public names: :func:`substitute` (returns a :class:`Substitution`), :func:`compare` (models and latent
dimensions side by side), :func:`load` and :func:`save_model` (safetensors files, no pickle),
:func:`estimate_effects` (the effects of several causes with a substitute confounder). They load on first use
(PEP 562), so ``import deconf`` and the CLI's start-up stay fast and a Ctrl-C while torch loads ends as one
line, not a traceback.
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["substitute", "Substitution", "compare", "load", "save_model", "estimate_effects", "EffectEstimates",
           "__version__"]

_LAZY = {
    "substitute": "deconf._substitute",
    "Substitution": "deconf._substitute",
    "load": "deconf._substitute",
    "save_model": "deconf._substitute",
    "compare": "deconf.checks",
    "estimate_effects": "deconf.effects",
    "EffectEstimates": "deconf.effects",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'deconf' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

