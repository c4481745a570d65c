"""Safe saving and loading: safetensors tensors plus JSON metadata, never pickle.

A file holds a ``format`` tag, a ``format_version``, the object ``type`` and, for models, the model ``kind``
and its hyperparameters; tensors keep their dtype, so a round trip is exact.

Format versions: "2" adds ``checksum``, a SHA-256 of every tensor (name, dtype, shape and bytes), verified on
load, so flipped bytes in the tensor data raise ``ValueError`` instead of loading silently; substitutions may
also hold the standardization (``standardize.mean``, ``standardize.scale``). Version "1" files (no checksum)
still load.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from deconf.models import MODELS, FactorModel

FORMAT = "deconf"
FORMAT_VERSION = "2"
#: versions this deconf reads
READABLE_VERSIONS = ("1", "2")


def checksum(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order: ``"sha256:<hex>"``."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + h.hexdigest()


def write(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> Path:
    """Write tensors and string metadata to ``path`` atomically (a temp file, then rename).

    ``format``, ``format_version`` and ``checksum`` are set here (any given in ``meta`` are replaced).
    Raises ``ValueError`` when ``path`` is a folder; nothing is left behind when writing fails.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name such as {path / 'substitution.safetensors'}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    meta = {**meta, "format": FORMAT, "format_version": FORMAT_VERSION, "checksum": checksum(tensors)}
    tmp = path.with_name(path.name + ".tmp")
    try:
        save_file(tensors, str(tmp), metadata=meta)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a deconf file; ``ValueError`` for a corrupt, foreign or newer file, ``FileNotFoundError`` if missing."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises SafetensorError / OSError for damaged files
        raise ValueError(f"{path} is not a readable deconf file (corrupt or not safetensors): {e}") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is a safetensors file but not a deconf file (format={meta.get('format')!r})")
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
    return tensors, meta


def model_to_state(model: FactorModel, prefix: str = "model.") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    tensors, meta = model.state()
    return {prefix + k: v for k, v in tensors.items()}, {prefix + k: v for k, v in meta.items()}


def model_from_state(tensors: dict[str, torch.Tensor], meta: dict[str, str], prefix: str = "model.") -> FactorModel:
    kind = meta.get(prefix + "kind")
    if kind not in MODELS:
        raise ValueError(f"saved model kind {kind!r} is unknown; known kinds: {sorted(MODELS)}")
    sub_t = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    sub_m = {k[len(prefix):]: v for k, v in meta.items() if k.startswith(prefix)}
    return MODELS[kind].from_state(sub_t, sub_m)


def save_model(model: FactorModel, path: str | Path) -> Path:
    """Save a fitted factor model."""
    tensors, meta = model_to_state(model)
    return write(path, tensors, {"type": "model", **meta})


def load(path: str | Path) -> Any:
    """Load a :class:`~deconf.Substitution` or a factor model saved by deconf.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file is corrupt, not a deconf file, or from an incompatible format version.
    """
    tensors, meta = read(path)
    kind = meta.get("type")
    if kind == "model":
        return model_from_state(tensors, meta)
    if kind == "substitution":
        from deconf.substitute import Substitution

        return Substitution._from_state(tensors, meta)
    raise ValueError(f"{path}: unknown deconf object type {kind!r}")

