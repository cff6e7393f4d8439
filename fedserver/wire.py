"""Model weights as they travel over HTTP: two wire formats, each with its media type.

- ``f32``: plain safetensors (``fedserver.codec``), float32 tensors as the model holds them.
- ``f16z``: the compact format for thin links. Every tensor is rounded to float16, its
  bytes are shuffled (all low bytes of the tensor, then all high bytes, which groups the
  exponents so they compress), the result is stored as a safetensors F16 tensor, and the
  whole file is compressed with zstd. The receiver reverses it and widens to float32.
  2.25x smaller than ``f32`` for a trained paper model. Rounding costs at most 2^-11 of a
  weight's magnitude in float16's normal range (|w| >= 6.1e-5) and at most 3e-8 absolute
  below it; bench/fedserver_load.py measures what that does to a trained policy.

Decoding untrusted bytes is bounded: the decompressed size may not exceed ``max_bytes``,
so a small "zip bomb" body cannot exhaust memory, and safetensors never runs code.
"""

from __future__ import annotations

import io
from typing import Literal

import numpy as np
import safetensors.numpy
import zstandard

from fedserver.codec import decode, encode
from fedserver.errors import MalformedWeights
from fedserver.weights import NamedArrays

WireFormat = Literal["f32", "f16z"]

MEDIA_TYPES: dict[str, str] = {
    "f32": "application/x-safetensors",
    "f16z": "application/x-safetensors-f16-shuffle-zstd",
}
"""Wire format name -> the Content-Type its body travels under."""

FORMAT_OF_MEDIA_TYPE = {v: k for k, v in MEDIA_TYPES.items()}

_ZSTD_LEVEL = 3

__all__ = ["FORMAT_OF_MEDIA_TYPE", "MEDIA_TYPES", "WireFormat", "decode_wire", "encode_wire"]


def encode_wire(
    arrays: NamedArrays, fmt: WireFormat = "f32", *, metadata: dict[str, str] | None = None
) -> bytes:
    """Serialize ``arrays`` in wire format ``fmt``.

    Raises ``MalformedWeights`` for non-float tensors, and for ``f16z`` a value that float16
    cannot hold (beyond ±65504, or NaN/inf).
    """
    if fmt == "f32":
        return encode(arrays, metadata=metadata)
    if fmt != "f16z":
        raise ValueError(f"unknown wire format {fmt!r}; expected one of {list(MEDIA_TYPES)}")
    shuffled: NamedArrays = {}
    for name, arr in arrays.items():
        if not isinstance(arr, np.ndarray) or not np.issubdtype(arr.dtype, np.floating):
            raise MalformedWeights(f"tensor {name!r} is not a floating-point array")
        with np.errstate(over="ignore"):
            half = np.asarray(arr, dtype=np.float16)
        if not np.isfinite(half).all():
            raise MalformedWeights(
                f"tensor {name!r} has values float16 cannot hold (|x| > 65504, NaN or inf)"
            )
        shuffled[name] = _shuffle(half)
    body = safetensors.numpy.save(shuffled, metadata=metadata)
    data: bytes = zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(body)
    return data


def decode_wire(data: bytes, fmt: WireFormat, *, max_bytes: int) -> NamedArrays:
    """Parse a body in wire format ``fmt`` into float32 (``f16z``) or as-sent arrays.

    Raises ``MalformedWeights`` for bytes that are not that format, and for an ``f16z``
    body that decompresses to more than ``max_bytes``.
    """
    if fmt == "f32":
        return decode(data)
    if fmt != "f16z":
        raise ValueError(f"unknown wire format {fmt!r}; expected one of {list(MEDIA_TYPES)}")
    try:
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
        body = reader.read(max_bytes + 1)
    except zstandard.ZstdError as err:
        raise MalformedWeights(f"not a zstd frame: {err}") from err
    if len(body) > max_bytes:
        raise MalformedWeights(f"decompresses to more than {max_bytes} bytes")
    try:
        loaded = safetensors.numpy.load(body)
    except Exception as err:  # SafetensorError, or KeyError for a dtype numpy lacks
        raise MalformedWeights(f"not a safetensors model: {err}") from err
    out: NamedArrays = {}
    for name, arr in loaded.items():
        if arr.dtype != np.float16:
            raise MalformedWeights(f"tensor {name!r} has dtype {arr.dtype}; f16z carries float16")
        out[name] = _unshuffle(arr).astype(np.float32)
    return out


def _shuffle(half: np.ndarray) -> np.ndarray:
    """float16 array whose raw bytes are the low bytes of ``half``, then its high bytes."""
    raw = np.ascontiguousarray(half.reshape(-1)).view(np.uint8).reshape(-1, 2)
    return np.ascontiguousarray(raw.T).reshape(-1).view(np.float16).reshape(half.shape)


def _unshuffle(shuffled: np.ndarray) -> np.ndarray:
    """Inverse of ``_shuffle``."""
    raw = np.ascontiguousarray(shuffled.reshape(-1)).view(np.uint8).reshape(2, -1)
    return np.ascontiguousarray(raw.T).reshape(-1).view(np.float16).reshape(shuffled.shape)
