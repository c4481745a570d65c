"""Factor models for substitute confounders, all Pyro models with a shared contract (:class:`FactorModel`)."""

from __future__ import annotations

from .base import FactorModel, NotFittedError
from .ppca import PPCA

#: registry: name used by ``deconf.substitute(model=...)`` and saved files -> class
MODELS: dict[str, type[FactorModel]] = {PPCA.kind: PPCA}

__all__ = ["FactorModel", "NotFittedError", "PPCA", "MODELS"]
