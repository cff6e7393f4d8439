"""Model weights on the wire and on disk: safetensors bytes, never pickle.

safetensors is a JSON header followed by raw little-endian tensor data, so decoding
untrusted bytes cannot run code (unlike pickle or ``np.load(allow_pickle=True)``).
Only floating-point tensors are accepted either way.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import safetensors.numpy

from fedserver.errors import MalformedWeights
from fedserver.weights import NamedArrays

__all__ = ["MalformedWeights", "checksum", "decode", "encode", "load_file", "save_file"]


def encode(arrays: NamedArrays, *, metadata: dict[str, str] | None = None) -> bytes:
    """Serialize named floating-point arrays to safetensors bytes, with an optional
    string-to-string ``metadata`` header.

    Raises ``MalformedWeights`` for a name that is not a string or a tensor that is not a
    floating-point numpy array.
    """
    tensors: NamedArrays = {}
    for name, arr in arrays.items():
        if not isinstance(name, str):
            raise MalformedWeights(f"tensor name {name!r} is a {type(name).__name__}, not a str")
        if not isinstance(arr, np.ndarray):
            raise MalformedWeights(f"tensor {name!r} is a {type(arr).__name__}, not an array")
        _check_float(name, arr.dtype)
        # safetensors reads the raw buffer: a strided view must be made contiguous first
        # (not with np.ascontiguousarray, which turns a 0-d array into shape (1,)).
        tensors[name] = arr if arr.flags.c_contiguous else arr.copy(order="C")
    data: bytes = safetensors.numpy.save(tensors, metadata=metadata)
    return data


def decode(data: bytes) -> NamedArrays:
    """Parse safetensors bytes into named arrays (writable copies).

    Raises ``MalformedWeights`` for anything that does not parse or holds a tensor that is
    not floating point.
    """
    try:
        loaded = safetensors.numpy.load(bytes(data))
    except Exception as err:  # SafetensorError, or KeyError for a dtype numpy lacks (BF16)
        raise MalformedWeights(f"not a safetensors model: {err}") from err
    out: NamedArrays = {}
    for name, arr in loaded.items():
        _check_float(name, arr.dtype)
        out[name] = arr.copy()  # own, writable memory rather than a view of ``data``
    return out


def checksum(data: bytes) -> str:
    """SHA-256 of the bytes, lowercase hex."""
    return hashlib.sha256(data).hexdigest()


def save_file(
    path: str | os.PathLike[str], arrays: NamedArrays, *, metadata: dict[str, str] | None = None
) -> None:
    """Write the arrays to ``path`` atomically: a reader sees the old file or the new, whole.

    The bytes go to a temporary file in the same folder, are flushed to disk, and the file
    is renamed over ``path`` (``os.replace``); on any error the temporary file is removed.
    """
    target = Path(path)
    data = encode(arrays, metadata=metadata)
    write_atomic(target, data)


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably (the recipe ``save_file`` uses)."""
    target = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    _fsync_dir(target.parent)


def load_file(path: str | os.PathLike[str]) -> NamedArrays:
    """Read and decode a file written by ``save_file``; ``MalformedWeights`` names the file."""
    data = Path(path).read_bytes()
    try:
        return decode(data)
    except MalformedWeights as err:
        raise MalformedWeights(f"{os.fspath(path)}: {err}") from err


def _check_float(name: str, dtype: np.dtype) -> None:
    if not np.issubdtype(dtype, np.floating):
        raise MalformedWeights(
            f"tensor {name!r} has dtype {dtype}; model weights must be floating point"
        )


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable where the platform allows it (POSIX); best effort elsewhere."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
