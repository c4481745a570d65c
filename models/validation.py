"""Input checks shared by every factor model: one place that turns array-likes into tensors or fails clearly."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import torch


def to_numpy(x: Any, name: str = "x") -> np.ndarray:
    """Return ``x`` (numpy, torch, xarray, nested lists) as a numpy array without copying when possible."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if hasattr(x, "toarray") and hasattr(x, "nnz"):  # scipy.sparse: np.asarray would give a 0-d object array
        raise TypeError(f"{name} is a sparse matrix; the factor models need dense data, e.g. {name}.toarray().")
    values = getattr(x, "values", None)  # xarray.DataArray, pandas
    if values is not None and not callable(values):
        x = values
    try:
        return np.asarray(x)
    except Exception as e:  # ragged lists and the like
        raise TypeError(f"{name} must be array-like of shape (n_samples, n_features); got {type(x).__name__}: {e}") from None


def as_data(
    x: Any,
    name: str = "x",
    *,
    dtype: torch.dtype = torch.float64,
    mask: torch.Tensor | None = None,
    min_rows: int = 2,
    n_features: int | None = None,
    check_finite: bool = True,
    mask_hint: bool = True,
    owner: str = "the model",
) -> torch.Tensor:
    """Validate a data matrix and return it as a 2-D floating tensor.

    The shape errors use scikit-learn's wording (``check_array`` and ``validate_data``: "Reshape your data",
    "0 feature(s) (shape=(12, 0)) while a minimum of 2 is required", "X has 3 features, but PPCA is expecting
    4 features as input"), so its ``check_estimator`` recognises them; NaN, inf and overflow get deconf's own.

    Parameters
    ----------
    x : array-like of shape (n, p)
        numpy array, torch tensor, xarray DataArray or nested list of numbers.
    name : str
        Argument name used in error messages.
    mask : bool tensor of shape (n, p), optional
        Observed entries; unobserved entries may hold NaN (they are replaced by 0).
    min_rows : int
        Fewest rows accepted (2 for fitting, 1 for transforming new rows).
    n_features : int, optional
        Required number of columns (the width the model was fitted on).
    check_finite : bool
        Set False only when the caller proves finiteness another way (see ``PPCA.posterior_mean``).
    mask_hint : bool
        Whether the NaN error suggests ``mask=``: True for the models' own methods, which take it; False for
        callers that need complete rows (``deconf.substitute``, ``transform``, ``compare``, the CLI).
    owner : str
        What was fitted on ``n_features`` columns, for the width error (a model's class name).

    Raises
    ------
    TypeError
        For non-numeric data (strings, booleans, objects that are not all numbers).
    ValueError
        For complex numbers, wrong ndim, too few rows or columns, a width mismatch, NaN or inf.
    """
    arr = to_numpy(x, name)
    if arr.dtype.kind == "O":  # numbers stored as objects (a pandas frame of mixed dtypes) are numbers
        arr = _object_numbers(arr, name)
    if arr.dtype.kind == "c":
        raise ValueError(f"Complex data not supported: {name} must hold real numbers; got dtype {arr.dtype}.")
    if arr.dtype.kind not in "fiu":
        raise TypeError(
            f"{name} must hold real numbers; got dtype {arr.dtype}. Convert it first, e.g. np.asarray({name}, dtype=float)."
        )
    if arr.ndim != 2:
        hint = (f" Reshape your data: {name}.reshape(-1, 1) for a single feature or {name}.reshape(1, -1) for a "
                "single row." if arr.ndim < 2 else "")
        raise ValueError(f"{name} must be 2-D of shape (n_samples, n_features); got shape {arr.shape}.{hint}")
    n, p = arr.shape
    if n == 0 or p == 0:
        what, need = ("sample", min_rows) if n == 0 else ("feature", n_features or 2)
        raise ValueError(f"{name} is empty: found array with 0 {what}(s) (shape={arr.shape}) while a minimum of "
                         f"{need} is required.")
    if n < min_rows:
        raise ValueError(f"{name} has {n} sample(s) (shape={arr.shape}) while a minimum of {min_rows} is required: "
                         f"a factor model needs at least {min_rows} rows.")
    if n_features is None and p < 2:
        raise ValueError(f"{name} has {p} feature(s) (shape={arr.shape}) while a minimum of 2 is required: a factor "
                         "model needs at least 2 columns.")
    if n_features is not None and p != n_features:
        raise ValueError(f"{name} has {p} features, but {owner} is expecting {n_features} features as input (it was "
                         f"fitted on {n_features}); pass the same columns.")
    if not arr.flags.writeable:  # pandas .values, memory maps: torch would warn (and share read-only memory)
        arr = np.array(arr, dtype=torch.empty((), dtype=dtype).numpy().dtype)
    t = torch.as_tensor(arr, dtype=dtype)
    if mask is not None:
        if not bool(torch.isfinite(t[mask]).all()):
            raise ValueError(f"{name} has NaN or inf in observed entries; drop those rows or mark the entries as missing in mask.")
        return torch.where(mask, t, torch.zeros((), dtype=dtype))
    if not check_finite:
        return t
    # A finite sum proves every entry finite (one cheap pass); only otherwise look entry by entry,
    # which also clears a sum that merely overflowed.
    if not bool(torch.isfinite(t.sum())):
        finite = torch.isfinite(t)
        if not bool(finite.all()):
            bad = int((~finite).any(1).sum())
            if arr.dtype.kind in "iu" or bool(np.isfinite(arr).all()):  # finite, but beyond the model's dtype
                raise ValueError(
                    f"{name} has values up to {float(np.abs(arr).max()):.3g} in magnitude, beyond the range of "
                    f"{str(dtype).replace('torch.', '')}; rescale it (e.g. standardize=True)."
                )
            first = int(torch.nonzero(~finite.all(1))[0, 0])
            fix = ("drop or impute them, or pass mask= to mark entries as missing." if mask_hint
                   else "drop or impute those rows first.")
            raise ValueError(f"{name} contains NaN or inf in {bad} row(s) (the first is row {first}); {fix}")
    return t


def _object_numbers(arr: np.ndarray, name: str) -> np.ndarray:
    """An object array whose entries are all real numbers, as float64; text, booleans or other objects raise
    TypeError (a text column fails loudly, as scikit-learn's ``check_array`` does for objects)."""
    for v in arr.flat:
        if isinstance(v, (str, bytes, bool, np.bool_)):
            raise TypeError(f"{name} must hold real numbers; got an object array holding {type(v).__name__} "
                            f"{v!r}. Convert it first, e.g. np.asarray({name}, dtype=float).")
    try:
        return arr.astype(np.float64)
    except (TypeError, ValueError) as e:  # numpy's "float() argument must be a string or a real number, ..."
        raise TypeError(f"{name} must hold real numbers; got an object array that is not: {e}.") from None


def as_mask(mask: Any, shape: tuple[int, int], name: str = "mask") -> torch.Tensor:
    """Validate an observed-entries mask (True = observed) of the data's shape; every row keeps one entry."""
    m = to_numpy(mask, name)
    if m.shape != tuple(shape):
        raise ValueError(f"{name} must have the data's shape {tuple(shape)}; got {m.shape}.")
    if m.dtype != bool:
        if m.dtype.kind not in "iuf" or not np.isin(m, (0, 1)).all():
            raise TypeError(f"{name} must be boolean (True = observed) or 0/1; got dtype {m.dtype}.")
        m = m.astype(bool)
    t = torch.as_tensor(m)
    empty = ~t.any(1)
    if bool(empty.any()):
        raise ValueError(f"{name} leaves {int(empty.sum())} row(s) with no observed entry; every row needs one.")
    return t


def check_latent_dim(latent_dim: Any, n_features: int | None = None, name: str = "latent_dim") -> int:
    """A latent dimension is an integer with 1 <= k < p."""
    if isinstance(latent_dim, bool) or not isinstance(latent_dim, (int, np.integer)):
        raise TypeError(f"{name} must be a positive integer; got {latent_dim!r}.")
    k = int(latent_dim)
    if k < 1:
        raise ValueError(f"{name} must be at least 1; got {k}.")
    if n_features is not None and k >= n_features:
        raise ValueError(
            f"{name}={k} must be smaller than the number of features ({n_features}); choose k < {n_features}."
        )
    return k


def check_seed(seed: Any, name: str = "seed") -> int:
    """A seed is a non-negative integer below 2**63 (numpy's and torch's generators both take it)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be a non-negative integer; got {seed!r} ({type(seed).__name__}).")
    if not 0 <= int(seed) < 2**63:
        raise ValueError(f"{name} must be a non-negative integer below 2**63; got {seed!r}.")
    return int(seed)


def check_fit_data(x: torch.Tensor, name: str = "x", *, mask: torch.Tensor | None = None) -> None:
    """Reject data no factor model can be fitted to, before fitting; warn when the fit will be degenerate.

    Raises ``ValueError`` when every column is constant (no variation to explain), when the magnitudes would
    overflow the sums of squares of the fit (``|x| > sqrt(max) / n``, about 1e150 / n in float64), or when the
    spread is so small that variances underflow. Warns when there are no more rows than features (the sample
    covariance is singular: the noise variance and the held-out log-likelihood are then meaningless).
    """
    n, p = x.shape
    info = torch.finfo(x.dtype)
    values = x if mask is None else x[mask]
    top = float(values.abs().max()) if values.numel() else 0.0
    limit = math.sqrt(info.max) / (4 * n)
    if top > limit:
        raise ValueError(
            f"{name} has values up to {top:.3g} in magnitude; fitting squares and sums them, which overflows "
            f"{str(x.dtype).replace('torch.', '')} beyond about {limit:.2g} for {n} rows. Rescale it "
            "(e.g. standardize=True, or divide by a constant)."
        )
    xd = x.double()
    if mask is None:
        spread = (xd.max(0).values - xd.min(0).values)
    else:
        big = torch.where(mask, xd, torch.full((), -math.inf, dtype=xd.dtype)).max(0).values
        small = torch.where(mask, xd, torch.full((), math.inf, dtype=xd.dtype)).min(0).values
        spread = torch.where(mask.any(0), big - small, torch.zeros((), dtype=xd.dtype))
    widest = float(spread.max())
    if widest == 0.0:
        rows = "identical rows" if mask is None else "identical observed entries"
        raise ValueError(
            f"{name} has no variation: every column is constant ({n} {rows}), so there is nothing for a "
            "factor model to explain and z would be constant. Check the data."
        )
    if widest < math.sqrt(info.tiny) * 1e3:
        raise ValueError(
            f"{name} varies by at most {widest:.3g}; variances this small underflow "
            f"{str(x.dtype).replace('torch.', '')}. Rescale it (e.g. standardize=True, or multiply by a constant)."
        )
    if n <= p:
        warnings.warn(
            f"{name} has {n} rows for {p} features: with no more rows than features the fit is degenerate "
            "(a singular sample covariance), and a predictive check's held-out log-likelihood and p-values are "
            "meaningless. Use many more rows than features.",
            UserWarning,
            stacklevel=4,
        )


def check_widths(widths: Any, name: str, *, allow_empty: bool) -> tuple[int, ...]:
    """A tuple of positive layer widths (lists from saved JSON are accepted)."""
    if isinstance(widths, (int, bool)) or not hasattr(widths, "__iter__"):
        raise TypeError(f"{name} must be a tuple of positive integers; got {widths!r}")
    out = tuple(widths)
    if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in out):
        raise ValueError(f"{name} must hold positive integers; got {widths!r}")
    if not out and not allow_empty:
        raise ValueError(f"{name} needs at least one width")
    return out


def check_counts(x: torch.Tensor, mask: torch.Tensor | None, *, who: str, hint: str) -> None:
    """Raise ValueError unless the observed entries of ``x`` are non-negative integers."""
    obs = x if mask is None else x[mask]
    if bool((obs < 0).any()) or bool((obs != obs.round()).any()):
        bad = obs[(obs < 0) | (obs != obs.round())]
        raise ValueError(
            f"{who} needs non-negative integer counts; got values such as {float(bad[0]):.4g}. {hint}"
        )
