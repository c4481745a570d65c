"""Fit a factor model to the observed causes and return the substitute confounder (:func:`deconf.substitute`).

A private module whose names ``deconf`` exports (as scikit-learn's ``_pca.py`` defines ``PCA``), so no module
shadows the function ``deconf.substitute``.

The deconfounder (Wang & Blei 2019) fits a factor model to the multiple causes x and uses the posterior
mean z = E[Z | x] as a substitute for unobserved confounders; downstream models take [x, z].

This module also creates the saved objects again: :func:`load` (``deconf.load``) and :func:`save_model`
(``deconf.save_model``) turn models and substitutions into tensors and metadata and back, written and read by
the format layer :mod:`deconf.io`, which knows no deconf object.

>>> import deconf
>>> from deconf.testing import ppca_data
>>> x = ppca_data(200, 5, 2, seed=0).x
>>> sub = deconf.substitute(x, "ppca", 2, seed=0, check=False)
>>> sub.z.shape, sub.model
((200, 2), PPCA(latent_dim=2, ddof=0, solver='auto', init='pca', max_iter=2000, tol=1e-10))
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deconf import io
from deconf.models import MODELS, FactorModel, make
from deconf.models.validation import as_data, check_fit_data, check_seed, to_numpy


def _like(values: np.ndarray, template: Any, dim_name: str) -> Any:
    """Return ``values`` as the same kind of array as ``template`` (numpy, torch or xarray)."""
    if isinstance(template, torch.Tensor):
        return torch.as_tensor(values, dtype=template.dtype if template.is_floating_point() else torch.float64)
    try:
        import xarray as xr
    except ImportError:  # pragma: no cover - xarray is a core dependency
        xr = None
    if xr is not None and isinstance(template, xr.DataArray):
        row_dim = template.dims[0]
        coords = {row_dim: template.coords[row_dim]} if row_dim in template.coords else {}
        return xr.DataArray(values, dims=(row_dim, dim_name), coords=coords)
    return values


@dataclass(frozen=True)
class Standardization:
    """Column-wise ``(x - mean) / scale`` learned on the training rows (scale 1 for a constant column).

    :func:`substitute` with ``standardize=True`` fits the model on the standardized rows and keeps this with the
    :class:`Substitution`, so :meth:`Substitution.transform` (and a saved file) applies the same scaling.
    """

    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> "Standardization":
        """Column means and standard deviations of ``x`` (n, p), computed without overflow for huge values."""
        top = np.abs(x).max(0)
        top[top == 0] = 1.0
        mean = top * (x / top).mean(0)
        dev = np.abs(x - mean).max(0)
        dev[~(dev > 0) | ~np.isfinite(dev)] = 1.0
        scale = dev * ((x - mean) / dev).std(0)
        scale[~(scale > 0) | ~np.isfinite(scale)] = 1.0
        return cls(mean=mean, scale=scale)

    def apply(self, x: Any, name: str = "obs") -> Any:
        """(m, p) -> standardized float64 (m, p); a list of (T_i, p) episodes maps element-wise."""
        if isinstance(x, (list, tuple)) and len(x) > 0 and all(np.ndim(e) == 2 for e in x):
            return [self.apply(e, name) for e in x]
        t = as_data(x, name, min_rows=1, n_features=self.mean.shape[0], mask_hint=False)
        return (t.numpy() - self.mean) / self.scale


@dataclass
class Substitution:
    """A fitted substitute confounder.

    Attributes
    ----------
    model : FactorModel
        The fitted factor model.
    obs : ndarray (n, p)
        The observations it was fitted on (float64).
    z_values : ndarray (n, k)
        Posterior means E[z | x] of the training rows.
    check : CheckSummary or None
        The predictive check's scalars (:class:`deconf.checks.CheckSummary`: ``pvalue``, ``calibration``, ...),
        the same type before and after save/load; None when not run.
    episode_starts : ndarray of bool (n,) or None
        For a sequence model: True on each episode's first row of ``obs`` (``z_values`` are filtered means).
    controls : ndarray (n, q) or None
        For a sequence model whose transition takes controls (``inputs="controls"``, LGSSM or DMM): the
        controls of the training rows (row t: the control applied after obs[t]).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> import deconf
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(200, 5, 2, seed=0).x
    >>> sub = deconf.substitute(x, "ppca", 2, seed=0, check_kwargs={"num_samples": 20})
    >>> sub.latent_dim, sub.sequential, sub.check.model
    (2, False, 'ppca')
    >>> np.allclose(sub.transform(x[:3]), sub.z[:3])  # no refit: the same posterior means
    True
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = sub.save(Path(folder) / "sub.safetensors")
    ...     again = deconf.load(path)
    >>> np.array_equal(again.z, sub.z), again.check == sub.check, again.check_result is None
    (True, True, True)
    """

    model: FactorModel
    obs: np.ndarray
    z_values: np.ndarray
    check: Any = None
    episode_starts: np.ndarray | None = None
    #: the full :class:`deconf.checks.CheckResult` (per-row p-values, draws, ``to_inference_data()``) of a fresh
    #: substitution; None after :func:`deconf.load` (files keep only ``check``, the summary)
    check_result: Any = field(default=None, repr=False, compare=False)
    #: the :class:`Standardization` the model was fitted with (``standardize=True``), else None
    standardization: Standardization | None = None
    _template: Any = field(default=None, repr=False, compare=False)
    controls: np.ndarray | None = field(default=None, repr=False)

    def __setattr__(self, name: str, value: Any) -> None:
        # ``check`` always holds one frozen CheckSummary (or None), however it is set: a CheckResult given at
        # construction or assigned later becomes its summary and is kept whole in ``check_result``
        if name == "check":
            value, result = _as_summary(value)
            if result is not None:
                if "check_result" in self.__dict__:  # assigned after construction
                    object.__setattr__(self, "check_result", result)
                else:  # during __init__, before check_result is set: __post_init__ keeps it
                    self.__dict__["_given_result"] = result
        object.__setattr__(self, name, value)

    def __post_init__(self) -> None:
        result = self.__dict__.pop("_given_result", None)
        if result is not None and self.check_result is None:
            self.check_result = result

    @property
    def sequential(self) -> bool:
        """True when z_t depends on the episode's past (a sequence model): use :meth:`filter` online."""
        return bool(getattr(self.model, "sequential", False))

    @property
    def latent_dim(self) -> int:
        return self.model.latent_dim

    @property
    def z(self) -> Any:
        """Posterior means (n, k), as the kind of array given to :func:`substitute`."""
        return _like(self.z_values, self._template, "latent")

    @property
    def augmented(self) -> Any:
        """[obs, z], shape (n, p + k)."""
        return _like(np.concatenate([self.obs, self.z_values], 1), self._template, "feature")

    @property
    def smoothed_z(self) -> np.ndarray:
        """Sequence models: smoothed means E[z_t | x_{1:T}] (n, k) of the training rows (uses the future;
        for analysis, not for a policy). Static models: the same as ``z``."""
        if not self.sequential:
            return self.z_values
        return self.model.smoothed_mean(self.obs, episode_starts=self.episode_starts, **self._controls_of(self.controls))

    def _controls_of(self, controls: Any) -> dict[str, Any]:
        """``{"controls": controls}`` for a model that takes controls (or when some are given: it refuses them)."""
        return {"controls": controls} if controls is not None or getattr(self.model, "uses_controls", False) else {}

    def transform(self, new_obs: Any, *, episode_starts: Any = None, controls: Any = None) -> Any:
        """Posterior means for new rows without refitting: (m, p) -> (m, k), same array kind as ``new_obs``.

        For a sequence model ``new_obs`` holds whole episodes (``episode_starts`` (m,) marks their first rows,
        or pass a list of (T_i, p) arrays; omitted: one episode) and the result is the filtered means. Rows must
        be complete (no NaN): drop or impute the others first. A model that takes controls needs ``controls``
        (m, q) of the new rows.
        """
        from deconf.models.sequence import stack_episodes

        stacked = stack_episodes(new_obs, episode_starts, "new_obs")[0] if self.sequential else new_obs
        as_data(stacked, "new_obs", min_rows=1, n_features=self.obs.shape[1], mask_hint=False)  # no mask= here
        rows = new_obs if self.standardization is None else self.standardization.apply(new_obs, "new_obs")
        if self.sequential:
            return _like(self.model.posterior_mean(rows, episode_starts=episode_starts, **self._controls_of(controls)),
                         new_obs, "latent")
        if controls is not None:
            raise ValueError(f"controls are for a sequence model whose transition takes them; {self.model.kind} "
                             "is static")
        return _like(self.model.posterior_mean(rows), new_obs, "latent")

    def filter(self, num_envs: int = 1) -> Any:
        """An online filter over ``num_envs`` parallel episodes: ``reset(env_mask)``, ``step(x) -> z``.

        Sequence models only (:class:`deconf.models.sequence.OnlineFilter`); a static model's z is
        ``transform`` row by row.

        Examples
        --------
        >>> import numpy as np
        >>> import deconf
        >>> from deconf.testing import lgssm_data
        >>> data = lgssm_data(4, 30, p=4, k=2, seed=0)
        >>> sub = deconf.substitute(data.x, "lgssm", 2, episode_starts=data.episode_starts, seed=0, check=False,
        ...                         max_iter=5)
        >>> f = sub.filter(num_envs=1)
        >>> f.reset()
        >>> online = np.concatenate([f.step(row[None]) for row in data.x[:30]])  # the first episode, step by step
        >>> np.allclose(online, sub.z[:30])  # the filtered means z_t = E[z_t | x_1..x_t]
        True
        """
        if not self.sequential:
            raise TypeError(f"{type(self.model).__name__} is a static model: its z is transform(x) row by row")
        return self.model.filter(num_envs)

    def save(self, path: str | Path) -> Path:
        """Save to a safetensors file (no pickle); :func:`deconf.load` restores it exactly."""
        tensors, meta = model_to_state(self.model)
        tensors["obs"] = torch.from_numpy(np.ascontiguousarray(self.obs))
        tensors["z"] = torch.from_numpy(np.ascontiguousarray(self.z_values))
        if self.episode_starts is not None:
            tensors["episode_starts"] = torch.from_numpy(np.ascontiguousarray(self.episode_starts, dtype=np.uint8))
        if self.controls is not None:
            tensors["controls"] = torch.from_numpy(np.ascontiguousarray(self.controls, dtype=np.float64))
        if self.standardization is not None:
            tensors["standardize.mean"] = torch.from_numpy(np.ascontiguousarray(self.standardization.mean))
            tensors["standardize.scale"] = torch.from_numpy(np.ascontiguousarray(self.standardization.scale))
        meta["check"] = json.dumps(None if self.check is None else self.check.to_dict())
        return io.write(path, tensors, meta, type="substitution")

    @classmethod
    def _from_state(cls, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> "Substitution":
        model = model_from_state(tensors, meta)
        if "obs" not in tensors or "z" not in tensors:
            raise ValueError("saved substitution lacks its obs or z tensors")
        obs, z = tensors["obs"].numpy(), tensors["z"].numpy()
        if obs.ndim != 2 or z.shape != (obs.shape[0], model.latent_dim) or obs.shape[1] != model.n_features_in_:
            raise ValueError(f"saved substitution has inconsistent shapes obs {obs.shape}, z {z.shape}")
        from deconf.checks.heldout import CheckSummary

        try:
            check = json.loads(meta.get("check", "null"))
            check = None if check is None else CheckSummary.from_dict(check)
        except (json.JSONDecodeError, TypeError, ValueError) as e:
            raise ValueError(f"saved substitution has a corrupt check summary: {e}") from None
        scaling = None
        if "standardize.mean" in tensors or "standardize.scale" in tensors:
            mean, scale = (tensors.get(f"standardize.{k}") for k in ("mean", "scale"))
            if mean is None or scale is None or mean.shape != (obs.shape[1],) or scale.shape != (obs.shape[1],):
                raise ValueError("saved substitution has an incomplete or misshapen standardization")
            scaling = Standardization(mean=mean.numpy(), scale=scale.numpy())
        starts = None
        if "episode_starts" in tensors:
            from deconf.models.sequence import as_starts

            starts = as_starts(tensors["episode_starts"].numpy(), obs.shape[0])
        controls = tensors["controls"].numpy() if "controls" in tensors else None
        if getattr(model, "uses_controls", False) != (controls is not None) or (
                controls is not None and controls.shape != (obs.shape[0], model.n_controls_)):  # fmt: skip
            raise ValueError("saved substitution's controls do not match its model (missing, unexpected or misshapen)")
        if controls is not None and (controls.dtype != np.float64 or not np.isfinite(controls).all()):
            raise ValueError("saved substitution's controls must be finite float64 numbers")
        return cls(model=model, obs=obs, z_values=z, check=check, episode_starts=starts, standardization=scaling,
                   controls=controls)


def _as_summary(check: Any) -> tuple[Any, Any]:
    """``(summary, result)`` for what may be set as ``Substitution.check``: None, a CheckSummary, its dict, or a
    CheckResult (then also returned as ``result``); anything else is a ``TypeError``."""
    from deconf.checks.heldout import CheckResult, CheckSummary

    if check is None or isinstance(check, CheckSummary):
        return check, None
    if isinstance(check, CheckResult):
        return check.summary(), check
    if isinstance(check, dict):
        return CheckSummary.from_dict(check), None
    raise TypeError(f"check must be a CheckSummary, a CheckResult, its dict or None; got {type(check).__name__}")


# ---------------------------------------------------------------------------------------------- saving
def model_to_state(model: FactorModel, prefix: str = "model.") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """A fitted model's tensors and metadata, every key prefixed with ``prefix``."""
    tensors, meta = model.state()
    return {prefix + k: v for k, v in tensors.items()}, {prefix + k: v for k, v in meta.items()}


def model_from_state(tensors: dict[str, torch.Tensor], meta: dict[str, str], prefix: str = "model.") -> FactorModel:
    """The model that :func:`model_to_state` described (``ValueError`` for an unknown kind)."""
    kind = meta.get(prefix + "kind")
    if kind not in MODELS:
        raise ValueError(f"saved model kind {kind!r} is unknown; known kinds: {sorted(MODELS)}")
    sub_t = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    sub_m = {k[len(prefix):]: v for k, v in meta.items() if k.startswith(prefix)}
    return MODELS[kind].from_state(sub_t, sub_m)


def save_model(model: FactorModel, path: str | Path) -> Path:
    """Save a fitted factor model (safetensors, no pickle); :func:`deconf.load` restores it exactly.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> import deconf
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(100, 5, 2, seed=0).x
    >>> model = PPCA(2).fit(x)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     again = deconf.load(deconf.save_model(model, Path(folder) / "ppca.safetensors"))
    >>> again
    PPCA(latent_dim=2, ddof=0, solver='auto', init='pca', max_iter=2000, tol=1e-10)
    >>> np.array_equal(again.transform(x), model.transform(x))
    True
    """
    tensors, meta = model_to_state(model)
    return io.write(path, tensors, meta, type="model")


def load(path: str | Path) -> Any:
    """Load a :class:`~deconf.Substitution` or a factor model saved by deconf.

    It reads only what :meth:`Substitution.save` and :func:`save_model` write (see :func:`save_model` for an
    example); a file is never unpickled.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file is corrupt, not a deconf file, from an incompatible format version, or holds another
        object (e.g. a BC policy: :func:`deconf.il.bc.load_policy`).
    """
    tensors, meta = io.read(path, type=("model", "substitution"))
    kind = meta["type"]
    if kind == "model":
        return model_from_state(tensors, meta)
    return Substitution._from_state(tensors, meta)


# ---------------------------------------------------------------------------------------------- fitting
def _model_for(model: str | FactorModel, latent_dim: int | None, model_kwargs: dict[str, Any]) -> FactorModel:
    """The unfitted model :func:`substitute` fits, built by :func:`deconf.models.make`: a registry name with
    ``latent_dim`` (default 1) and ``model_kwargs``, or a clone of an instance (its own k; a ``latent_dim`` that
    differs raises ``ValueError``, and ``model_kwargs`` are refused: configure the instance instead)."""
    if isinstance(model, FactorModel):
        if model_kwargs:
            raise TypeError("model_kwargs are only used with a model name; configure the instance instead")
        if latent_dim is not None and latent_dim != model.latent_dim:
            raise ValueError(
                f"latent_dim={latent_dim!r} conflicts with the model instance's latent_dim={model.latent_dim}; "
                "omit latent_dim or build the instance with it"
            )
        return make(model)
    if not isinstance(model, str):
        raise ValueError(f"model must be one of {sorted(MODELS)} or a FactorModel instance; got {model!r}")
    return make(model, latent_dim=1 if latent_dim is None else latent_dim, **model_kwargs)


def substitute(
    obs: Any,
    model: str | FactorModel = "ppca",
    latent_dim: int | None = None,
    *,
    episode_starts: Any = None,
    standardize: bool = False,
    check: bool = True,
    seed: int = 0,
    check_kwargs: dict[str, Any] | None = None,
    controls: Any = None,
    **model_kwargs: Any,
) -> Substitution:
    """Fit a factor model to ``obs`` and return the substitute confounder z = E[Z | obs].

    Parameters
    ----------
    obs : array-like of shape (n, p), or a list of (T_i, p) episodes
        numpy array, torch tensor or xarray DataArray (rows = samples), complete: drop or impute rows with NaN
        first (a model's own ``fit(x, mask=)`` can leave entries out, but the check here holds out entries itself).
    model : str or FactorModel
        Static: "ppca" (exact), "vae", "pf" (Poisson factorization), "def" (deep exponential family).
        Sequence: "lgssm" (linear-Gaussian state space, exact Kalman filter), "dmm" (deep Markov model).
        Or an instance, used as a template: a clone of it (:func:`sklearn.base.clone`) is fitted and returned as
        ``Substitution.model``, the instance itself is left unfitted.
    latent_dim : int, optional
        k, the number of substitute confounders (1 <= k < p); default 1 for a model name, the instance's own k
        for an instance (a different value raises ``ValueError``).
    episode_starts : bool array-like of shape (n,), optional
        Sequence models: True on each episode's first row (omitted: ``obs`` is one episode). ``z`` then holds
        the *filtered* means E[z_t | x_{1:t}], what a policy can have online; static models ignore it.
    standardize : bool
        Fit on columns scaled to mean 0 and standard deviation 1 (for columns on unequal scales). The scaling is
        kept with the result (``standardization``), so ``transform`` and a saved file apply it; ``obs`` and
        ``augmented`` stay in the original units, and the check runs on the scaled columns.
    check : bool
        Run the held-out predictive check (:func:`deconf.checks.predictive_check`) and attach it.
    seed : int
        Seed for fitting and for the check.
    check_kwargs : dict, optional
        Extra arguments for the predictive check (``heldout_frac``, ``num_samples``).
    controls : array-like of shape (n, q), optional
        For ``"lgssm"`` or ``"dmm"`` with ``inputs="controls"`` (and then required): the control applied after each
        row (e.g. the action a_t), which drives the next state; ``transform`` and the online filter then take
        controls too.
    **model_kwargs
        Hyperparameters for the named model.

    Returns
    -------
    Substitution
        ``z`` (n, k), ``augmented`` (n, p + k), ``transform(new_obs)``, ``model``, ``check`` (a
        :class:`~deconf.checks.CheckSummary`) and ``check_result`` (the full :class:`~deconf.checks.CheckResult`).

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528).

    Examples
    --------
    A static model, checked:

    >>> import numpy as np
    >>> import deconf
    >>> from deconf.testing import lgssm_data, ppca_data
    >>> x = ppca_data(300, 6, 2, seed=0).x
    >>> sub = deconf.substitute(x, "ppca", latent_dim=2, seed=0, check_kwargs={"num_samples": 50})
    >>> sub.z.shape, sub.augmented.shape
    ((300, 2), (300, 8))
    >>> 0 <= sub.check.pvalue <= 1, sub.check.rejected()
    (True, False)

    Columns on unequal scales: the scaling is kept, and ``transform`` applies it.

    >>> scaled = deconf.substitute(x * [1, 10, 100, 1000, 1, 1], latent_dim=2, standardize=True, check=False)
    >>> scaled.standardization.scale.shape
    (6,)

    A sequence model: ``z`` holds the filtered means of each episode.

    >>> data = lgssm_data(4, 30, p=4, k=2, seed=0)
    >>> seq = deconf.substitute(data.x, "lgssm", 2, episode_starts=data.episode_starts, seed=0, check=False,
    ...                         max_iter=5)
    >>> seq.sequential, seq.z.shape, seq.smoothed_z.shape
    (True, (120, 2), (120, 2))
    """
    from deconf.models.sequence import as_starts, stack_episodes

    seed = check_seed(seed)
    if not isinstance(standardize, bool):
        raise TypeError(f"standardize must be True or False; got {standardize!r}")
    rows, episode_starts = stack_episodes(obs, episode_starts, "obs")
    x = as_data(rows, "obs", mask_hint=False)  # validates before anything is fitted
    fm = _model_for(model, latent_dim, model_kwargs)
    scaling = Standardization.fit(x.numpy()) if standardize else None
    x_fit = x if scaling is None else torch.from_numpy(scaling.apply(x))
    with warnings.catch_warnings():  # only the errors here; the fit itself warns about degenerate shapes
        warnings.simplefilter("ignore")
        check_fit_data(x_fit, "obs")  # constant, overflowing or underflowing data: one clear error before fitting
    seq: dict[str, Any] = {}
    if fm.sequential:
        seq["episode_starts"] = as_starts(episode_starts, x.shape[0])
    if controls is not None or getattr(fm, "uses_controls", False):
        if not fm.sequential:
            raise ValueError(f"controls are for a sequence model whose transition takes them; {fm.kind} is static")
        if controls is not None and getattr(fm, "uses_controls", False):
            controls = fm._controls(controls, x.shape[0], True).double().numpy()  # validated once, kept as float64
        seq["controls"] = controls
    fm.fit(x_fit, seed=seed, **seq)
    z = fm.posterior_mean(x_fit, **seq)
    if not np.isfinite(z).all():
        raise ValueError(
            f"the {fm.kind} fit gave non-finite z for {int((~np.isfinite(z)).any(1).sum())} row(s) of obs; its columns' "
            "scales are likely extreme or very unequal: try standardize=True"
        )
    result = None
    if check:
        from deconf.checks import predictive_check

        result = predictive_check(fm, x_fit, seed=seed, **seq, **(check_kwargs or {}))
    return Substitution(model=fm, obs=to_numpy(x).astype(np.float64), z_values=z, check=result,
                        episode_starts=seq.get("episode_starts"), standardization=scaling, _template=rows,
                        controls=seq.get("controls"))
