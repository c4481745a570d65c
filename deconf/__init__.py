"""deconf: substitute confounders with probabilistic factor models, and robust imitation learning.

>>> import deconf
>>> sub = deconf.substitute(x, model="ppca", latent_dim=2, seed=0)   # doctest: +SKIP
>>> sub.z, sub.augmented, sub.transform(x_new)                       # doctest: +SKIP

The public names load on first use (PEP 562), so ``import deconf`` and the CLI's start-up stay fast and a
Ctrl-C while torch loads ends as one line, not a traceback.
"""

from __future__ import annotations

import sys
import types

__version__ = "0.1.0"
__all__ = ["substitute", "Substitution", "compare", "load", "save_model", "estimate_effects", "EffectEstimates",
           "__version__"]

_LAZY = {
    "substitute": "deconf.substitute",
    "Substitution": "deconf.substitute",
    "load": "deconf.substitute",
    "save_model": "deconf.substitute",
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


class _Package(types.ModuleType):
    def __setattr__(self, name: str, value: object) -> None:
        # importing the submodule ``deconf.substitute`` must not shadow the function ``deconf.substitute``
        if name == "substitute" and isinstance(value, types.ModuleType):
            value = value.substitute
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
