"""File formats, and nothing else: typed, versioned safetensors files and the CLI's data matrices.

This module imports no other deconf module; the objects that are saved know how to turn themselves into
tensors and metadata (:meth:`deconf.Substitution.save`, :func:`deconf.save_model`,
:meth:`deconf.il.bc.BCPolicy.save`, :meth:`deconf.il.expert.ExpertActor.save`) and back, and
:func:`deconf.load` creates them.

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

>>> import tempfile
>>> from pathlib import Path
>>> import torch
>>> from deconf import io
>>> with tempfile.TemporaryDirectory() as folder:
...     path = io.write(Path(folder) / "w.safetensors", {"w": torch.eye(2)}, {"note": "hi"}, type="model")
...     tensors, meta = io.read(path, type="model")
>>> tensors["w"].dtype, meta["type"], meta["note"], meta["format"], meta["format_version"]
(torch.float32, 'model', 'hi', 'deconf', '2')
>>> meta["checksum"] == io.checksum({"w": torch.eye(2)})
True
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

__all__ = ["FORMAT", "FORMAT_VERSION", "READABLE_VERSIONS", "LEGACY_FORMATS", "checksum", "write", "read",
           "read_matrix", "read_column", "creation_mode"]

FORMAT = "deconf"
FORMAT_VERSION = "2"
#: versions this deconf reads
READABLE_VERSIONS = ("1", "2")
#: the formats that predate this layer: format tag -> (object type, the ``version`` values that are readable)
LEGACY_FORMATS = {"deconf.bc": ("bc_policy", ("1", "2")), "deconf.expert": ("expert_actor", ("1",))}


def checksum(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order: ``"sha256:<hex>"``.

    Examples
    --------
    >>> import torch
    >>> from deconf.io import checksum
    >>> a = checksum({"w": torch.zeros(3)})
    >>> a.startswith("sha256:"), a == checksum({"w": torch.zeros(3)}), a == checksum({"w": torch.zeros(3, 1)})
    (True, True, False)
    """
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


def creation_mode(*, folder: bool = False) -> int:
    """The permission bits a new file (0o666) or folder (0o777) gets from ``open``/``mkdir`` under this process's
    umask, e.g. 0o644 / 0o755 for umask 022: what writers that create files with other modes are set to.

    Examples
    --------
    >>> from deconf.io import creation_mode
    >>> creation_mode() & 0o111, creation_mode(folder=True) & 0o700  # files are not executable; folders are yours
    (0, 448)
    """
    try:  # Linux: read the umask without changing it (os.umask both sets and returns it)
        with open("/proc/self/status", encoding="ascii") as f:
            mask = next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0o022)
        os.umask(mask)
    return (0o777 if folder else 0o666) & ~mask


def _path(path: Any) -> Path:
    """``path`` as a :class:`~pathlib.Path`; a ``TypeError`` naming the argument for anything but a str or path."""
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a file path (str or pathlib.Path); got {path!r} ({type(path).__name__})")
    return Path(path)


def write(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, str], *,
          type: str | None = None) -> Path:
    """Write tensors and string metadata to ``path`` atomically (a temp file, then rename).

    ``format``, ``format_version`` and ``checksum`` are set here (any given in ``meta`` are replaced), and
    ``type`` when given (else ``meta`` should hold it). The file gets the permissions of any new file under the
    umask (:func:`creation_mode`; safetensors itself writes 0600). Raises ``TypeError`` when ``path`` is not a str
    or path and ``ValueError`` when it is a folder; nothing is left behind when writing fails.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import torch
    >>> from deconf import io
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = io.write(Path(folder) / "a.safetensors", {"x": torch.arange(3)}, {"type": "model"})
    ...     print(path.name, sorted(p.name for p in Path(folder).iterdir()))
    a.safetensors ['a.safetensors']
    """
    path = _path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name such as {path / 'substitution.safetensors'}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    meta = {**meta, **({} if type is None else {"type": type})}
    meta = {**meta, "format": FORMAT, "format_version": FORMAT_VERSION, "checksum": checksum(tensors)}
    tmp = path.with_name(path.name + ".tmp")
    try:
        save_file(tensors, str(tmp), metadata=meta)
        os.chmod(tmp, creation_mode())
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
    TypeError
        If ``path`` is not a str or path.
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        For a corrupt, foreign or newer file, a checksum mismatch, or another type than ``type``.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import torch
    >>> from deconf import io
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = io.write(Path(folder) / "m.safetensors", {"x": torch.ones(2)}, {}, type="model")
    ...     tensors, meta = io.read(path, type=("model", "substitution"))
    ...     io.read(path, type="bc_policy")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: .../m.safetensors holds a deconf 'model', not a bc_policy
    """
    path = _path(path)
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


def read_matrix(path: str | Path, var: str | None = None, *, without: str | None = None) -> Any:
    """The array stored in a .npy, .csv (an optional header line) or netCDF file, as read (not yet validated).

    A CSV is UTF-8 (a byte-order mark, as spreadsheet programs write, is fine) with ``,`` between fields and
    ``.`` as the decimal mark; its first line is a header when none of its fields is a number. A .npy file is
    read without pickle, always: a file that is not .npy data (text, a pickle, a zip) is named as what it is.

    Parameters
    ----------
    path : str or Path
    var : str, optional
        The netCDF variable (needed when the file holds several 2-d ones).
    without : str, optional
        A CSV header name: that column is left out (e.g. an episode id, read by :func:`read_column`).

    Raises
    ------
    MatrixFileError
        A missing, empty or unreadable file, a folder, an unknown format, a non-numeric CSV or one written with
        other separators (``;``, tabs, decimal commas), a missing variable or column.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from deconf.io import read_column, read_matrix
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = Path(folder) / "data.csv"
    ...     _ = path.write_text("a,b,episode\\n1.0,2.0,e1\\n3.0,4.5,e2\\n")
    ...     print(read_matrix(path, without="episode"), read_column(path, "episode"))
    [[1.  2. ]
     [3.  4.5]] ['e1' 'e2']
    """
    path = Path(path)
    if path.is_dir():
        raise MatrixFileError(f"{path} is a folder, not a data file; give a .npy, .csv or .nc file")
    if not path.is_file():
        raise MatrixFileError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if without is not None and suffix not in MATRIX_SUFFIXES["csv"]:
        raise MatrixFileError(f"{path}: only a CSV file with a header line has named columns")
    try:
        if suffix in MATRIX_SUFFIXES["npy"]:
            return _read_npy(path)
        if suffix in MATRIX_SUFFIXES["csv"]:
            return _read_csv(path, without)
        if suffix in MATRIX_SUFFIXES["netcdf"]:
            return _read_netcdf(path, var)
    except MatrixFileError:
        raise
    except Exception as e:  # noqa: BLE001 - any reader failure is the file's fault, reported in one line
        raise MatrixFileError(
            f"{path}: cannot read it as {suffix[1:]}: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
        ) from None
    raise MatrixFileError(f"{path}: unknown format {suffix or '(no extension)'}; use .npy, .csv or .nc")


def read_column(path: str | Path, name: str) -> np.ndarray:
    """The values of the CSV column headed ``name``, as stripped strings (n,), one per data row.

    Raises
    ------
    MatrixFileError
        As :func:`read_matrix`, and for a file without a header line or without that column.
    """
    path = Path(path)
    if path.suffix.lower() not in MATRIX_SUFFIXES["csv"]:
        raise MatrixFileError(f"{path}: only a CSV file with a header line has named columns")
    if not path.is_file():
        raise MatrixFileError(f"{path}: no such file")
    names, skip = _csv_layout(path)
    j = _column_index(path, names, name)
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            values = np.loadtxt(f, delimiter=",", skiprows=skip, usecols=[j], dtype=str, ndmin=1)
    except ValueError as e:
        raise MatrixFileError(f"{path}: cannot read its column {name!r} ({str(e).splitlines()[0]})") from None
    return np.char.strip(values)


#: the first bytes of each kind of file that may be misnamed .npy
_NPY_MAGIC, _ZIP_MAGIC, _PICKLE_MAGIC = b"\x93NUMPY", b"PK\x03\x04", b"\x80"


def _read_npy(path: Path) -> np.ndarray:
    """A .npy file, never unpickled: other contents and object arrays are one clear error each."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head.startswith(_NPY_MAGIC):
        if head.startswith(_ZIP_MAGIC):
            what = "a zip archive (an .npz of several arrays?); save one array with numpy.save, or load the .npz " \
                   "and save the matrix you want"
        elif head.startswith(_PICKLE_MAGIC):
            what = "a Python pickle, which deconf never loads (unpickling can run code); save the array with numpy.save"
        elif not head:
            what = "empty"
        elif b"\x00" not in head:
            what = "text, not numpy's binary format; if it is a CSV, give it a .csv name"
        else:
            what = "not numpy's .npy format; save the array with numpy.save"
        raise MatrixFileError(f"{path}: the file is {what}")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" not in str(e):
            raise
        raise MatrixFileError(
            f"{path} holds an array of Python objects, which deconf never loads (unpickling can run code); "
            "save a numeric array, e.g. numpy.save(path, x.astype(float))"
        ) from None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _other_layout(line: str) -> tuple[str, str] | None:
    """``(how, the pandas arguments that read it)`` for a line of numbers written with another separator or decimal
    mark than ``,`` and ``.``, else None."""
    for sep, called in ((";", "';'"), ("\t", "tabs")):
        fields = [t.strip() for t in line.strip().split(sep)]
        if len(fields) < 2:
            continue
        if all(_is_number(t) for t in fields):
            return f"fields separated by {called}", f"sep={sep!r}"
        if all(_is_number(t.replace(",", ".")) for t in fields) and any("," in t for t in fields):
            return (f"fields separated by {called} and ',' as the decimal mark (a spreadsheet's export in a locale "
                    "such as German or French)", f"sep={sep!r}, decimal=','")
    return None


def _csv_layout(path: Path) -> tuple[list[str] | None, int]:
    """``(header names or None, lines to skip)`` of a numeric CSV; one clear error for an empty file, a first
    line that mixes numbers and text, or another separator or decimal mark (a spreadsheet's locale export)."""
    with open(path, encoding="utf-8-sig", errors="replace") as f:  # -sig: a byte-order mark is not data
        lines = [line for line in (f.readline(), f.readline()) if line.strip()]
    if not lines:
        raise MatrixFileError(f"{path}: the file is empty; a CSV needs one line per sample, its fields separated by ','")
    for line in lines:
        other = _other_layout(line)
        if other is not None:
            how, args = other
            raise MatrixFileError(
                f"{path}: its numbers are written with {how}, but deconf reads ',' between fields and '.' as the "
                f"decimal mark; export it again with those settings, or convert it, e.g. "
                f"pandas.read_csv(path, {args}).to_csv('fixed.csv', index=False)"
            )
    fields = [t.strip() for t in lines[0].strip().split(",")]
    numeric = [_is_number(t) for t in fields]
    if any(numeric) and not all(numeric):
        bad = [t for t, ok in zip(fields, numeric) if not ok]
        raise MatrixFileError(
            f"{path}: line 1 mixes numbers and text ({', '.join(repr(t) for t in bad[:3])}): a typo in the data, or a "
            "header with numeric names? Fix the line, or make every field of a header a name"
        )
    if all(numeric):
        return None, 0
    return [t.strip('"') for t in fields], 1


def _column_index(path: Path, names: list[str] | None, name: str) -> int:
    if names is None:
        raise MatrixFileError(f"{path}: has no header line, so no column is named {name!r}")
    if name not in names:
        raise MatrixFileError(f"{path}: has no column {name!r}; its columns are {', '.join(names)}")
    return names.index(name)


def _read_csv(path: Path, without: str | None = None) -> np.ndarray:
    """A numeric CSV (:func:`_csv_layout`), without the column headed ``without``."""
    names, skip = _csv_layout(path)
    cols = None
    if without is not None:
        drop = _column_index(path, names, without)
        cols = [j for j in range(len(names)) if j != drop]
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns "input contained no data" for a header alone
            x = np.loadtxt(f, delimiter=",", skiprows=skip, usecols=cols, ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise MatrixFileError(f"{path}: not a numeric CSV ({str(e).splitlines()[0]})") from None
    if x.shape[0] == 0:
        raise MatrixFileError(f"{path}: has a header line but no data rows")
    return x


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
