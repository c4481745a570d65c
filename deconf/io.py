"""File formats, and nothing else: typed, versioned safetensors files and the CLI's data matrices.

This module imports no other deconf module; the objects that are saved know how to turn themselves into
tensors and metadata (:meth:`deconf.Substitution.save`, :func:`deconf.substitute.save_model`,
:meth:`deconf.il.bc.BCPolicy.save`, :meth:`deconf.il.expert.ExpertActor.save`) and back, and
:func:`deconf.load` (in :mod:`deconf.substitute`) creates them.

A deconf file is a safetensors file (tensors, never pickle) whose string metadata holds a ``format`` tag
(``"deconf"``), a ``format_version``, the object ``type`` (``"model"``, ``"substitution"``, ``"bc_policy"``,
``"expert_actor"``) and the object's own fields (for models, the model ``kind`` and its hyperparameters);
tensors keep their dtype, so a round trip is exact.

Format versions: "2" adds ``checksum``, a SHA-256 of every tensor (name, dtype, shape and bytes), verified on
load, so flipped bytes in the tensor data raise ``ValueError`` instead of loading silently; substitutions may
also hold the standardization (``standardize.mean``, ``standardize.scale``). Version "1" files (no checksum)
still load.

Legacy files: before this layer, BC policies (``format="deconf.bc"``, ``version`` "1" or "2") and the expert
actor (``format="deconf.expert"``, ``version`` "1", e.g. the shipped ``hopper_sac_actor.safetensors``) had
formats of their own, without a checksum. :func:`read` accepts them when asked for their type
(``type="bc_policy"`` or ``"expert_actor"``) and returns their metadata as stored, with ``type`` added.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

__all__ = ["FORMAT", "FORMAT_VERSION", "READABLE_VERSIONS", "LEGACY_FORMATS", "checksum", "write", "read",
           "read_matrix"]

FORMAT = "deconf"
FORMAT_VERSION = "2"
#: versions this deconf reads
READABLE_VERSIONS = ("1", "2")
#: the formats that predate this layer: format tag -> (object type, the ``version`` values that are readable)
LEGACY_FORMATS = {"deconf.bc": ("bc_policy", ("1", "2")), "deconf.expert": ("expert_actor", ("1",))}


def checksum(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order: ``"sha256:<hex>"``."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


def write(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, str], *,
          type: str | None = None) -> Path:
    """Write tensors and string metadata to ``path`` atomically (a temp file, then rename).

    ``format``, ``format_version`` and ``checksum`` are set here (any given in ``meta`` are replaced), and
    ``type`` when given (else ``meta`` should hold it). Raises ``ValueError`` when ``path`` is a folder;
    nothing is left behind when writing fails.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name such as {path / 'substitution.safetensors'}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    meta = {**meta, **({} if type is None else {"type": type})}
    meta = {**meta, "format": FORMAT, "format_version": FORMAT_VERSION, "checksum": checksum(tensors)}
    tmp = path.with_name(path.name + ".tmp")
    try:
        save_file(tensors, str(tmp), metadata=meta)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _an(kind: str) -> str:
    return ("an " if kind[:1] in "aeiou" else "a ") + kind


def read(path: str | Path, *, type: str | Sequence[str] | None = None
         ) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a deconf file: ``(tensors, metadata)``.

    Parameters
    ----------
    path : str or Path
    type : str or sequence of str, optional
        The object type(s) expected; a file holding another type is a ``ValueError``. Legacy files
        (:data:`LEGACY_FORMATS`) are read only when their type is expected.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        For a corrupt, foreign or newer file, a checksum mismatch, or another type than ``type``.
    """
    path = Path(path)
    types = (type,) if isinstance(type, str) else None if type is None else tuple(type)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises SafetensorError / OSError for damaged files
        raise ValueError(f"{path} is not a readable deconf file (corrupt or not safetensors): {e}") from None
    fmt = meta.get("format")
    if fmt in LEGACY_FORMATS and types is not None and LEGACY_FORMATS[fmt][0] in types:
        kind, versions = LEGACY_FORMATS[fmt]
        if meta.get("version") not in versions:
            raise ValueError(f"{path}: unsupported {fmt} format version {meta.get('version')!r}; this deconf "
                             f"reads versions {', '.join(versions)}")
        return tensors, {**meta, "type": kind}
    if fmt != FORMAT:
        raise ValueError(f"{path} is a safetensors file but not a deconf file (format={fmt!r})")
    version = meta.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ValueError(
            f"{path} has deconf format version {version!r}; this deconf reads versions {', '.join(READABLE_VERSIONS)}"
        )
    if version != "1":
        if "checksum" not in meta:
            raise ValueError(f"{path} is corrupt: a version {version} deconf file must carry a checksum")
        if checksum(tensors) != meta["checksum"]:
            raise ValueError(f"{path} is corrupt: its tensor data does not match the checksum stored in the file")
    if types is not None and meta.get("type") not in types:
        raise ValueError(f"{path} holds a deconf {meta.get('type')!r}, not {_an(' or '.join(types))}")
    return tensors, meta


# ---------------------------------------------------------------------------------------------- data matrices
#: file extensions :func:`read_matrix` reads, by reader
MATRIX_SUFFIXES = {"npy": (".npy",), "csv": (".csv", ".txt"), "netcdf": (".nc", ".nc4", ".netcdf", ".h5", ".cdf")}


class MatrixFileError(ValueError):
    """A data file that cannot be read as a matrix; the message is one line naming the file."""


def read_matrix(path: str | Path, var: str | None = None) -> Any:
    """The array stored in a .npy, .csv (an optional header line) or netCDF file, as read (not yet validated).

    Parameters
    ----------
    path : str or Path
    var : str, optional
        The netCDF variable (needed when the file holds several 2-d ones).

    Raises
    ------
    MatrixFileError
        A missing or unreadable file, a folder, an unknown format, a non-numeric CSV or a missing variable.
    """
    path = Path(path)
    if path.is_dir():
        raise MatrixFileError(f"{path} is a folder, not a data file; give a .npy, .csv or .nc file")
    if not path.is_file():
        raise MatrixFileError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix in MATRIX_SUFFIXES["npy"]:
            return np.load(path, allow_pickle=False)
        if suffix in MATRIX_SUFFIXES["csv"]:
            return _read_csv(path)
        if suffix in MATRIX_SUFFIXES["netcdf"]:
            return _read_netcdf(path, var)
    except MatrixFileError:
        raise
    except Exception as e:  # noqa: BLE001 - any reader failure is the file's fault, reported in one line
        raise MatrixFileError(
            f"{path}: cannot read it as {suffix[1:]}: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
        ) from None
    raise MatrixFileError(f"{path}: unknown format {suffix or '(no extension)'}; use .npy, .csv or .nc")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_csv(path: Path) -> np.ndarray:
    """A numeric CSV; the first line is a header only when none of its fields is a number."""
    with open(path, encoding="utf-8", errors="replace") as f:
        first = f.readline()
    fields = [t.strip() for t in first.strip().split(",")]
    numeric = [_is_number(t) for t in fields]
    if any(numeric) and not all(numeric):
        bad = [t for t, ok in zip(fields, numeric) if not ok]
        raise MatrixFileError(
            f"{path}: line 1 mixes numbers and text ({', '.join(repr(t) for t in bad[:3])}): a typo in the data, or a "
            "header with numeric names? Fix the line, or make every field of a header a name"
        )
    try:
        return np.loadtxt(path, delimiter=",", skiprows=0 if all(numeric) else 1, ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise MatrixFileError(f"{path}: not a numeric CSV ({str(e).splitlines()[0]})") from None


def _read_netcdf(path: Path, var: str | None) -> np.ndarray:
    import xarray as xr

    with xr.open_dataset(path) as ds:
        names = list(ds.data_vars)
        if var is None:
            two_d = [v for v in names if ds[v].ndim == 2]
            if len(two_d) != 1:
                raise MatrixFileError(f"{path}: pass --var, one of {names}" if names else f"{path}: holds no variables")
            var = two_d[0]
        if var not in ds:
            raise MatrixFileError(f"{path}: no variable {var!r}; it has {names}")
        return ds[var].values
