"""Model weights as they travel over HTTP: two wire formats, each with its media type.

- ``f32``: plain safetensors (``fedserver.codec``), float32 tensors as the model holds them.
- ``f16z``: the compact format for thin links. Every tensor is rounded to float16, its
  bytes are shuffled (all low bytes of the tensor, then all high bytes, which groups the
  exponents so they compress), the result is stored as a safetensors F16 tensor, and the
  whole file is compressed with zstd. The receiver reverses it and widens to float32.
  2.25x smaller than ``f32`` for a trained paper model. Rounding costs at most 2^-11 of a
  weight's magnitude in float16's normal range (|w| >= 6.1e-5) and at most 3e-8 absolute
  below it; bench/fedserver_load.py measures what that does to a trained policy.

Decoding untrusted bytes is bounded: the header is read and checked first (against the
server's model layout when given one), an f16z body is inflated tensor by tensor and to no
more than the model it describes (nor ``max_bytes``), so a small "zip bomb" body cannot
exhaust memory; safetensors is data, never code.
"""

from __future__ import annotations

import json
import math
from typing import Literal

import numpy as np
import safetensors.numpy
import zstandard

from fedserver.codec import encode
from fedserver.errors import BodyTooLarge, IncompatibleUpdate, MalformedWeights
from fedserver.weights import Layout, NamedArrays

WireFormat = Literal["f32", "f16z"]

MEDIA_TYPES: dict[str, str] = {
    "f32": "application/x-safetensors",
    "f16z": "application/x-safetensors-f16-shuffle-zstd",
}
"""Wire format name -> the Content-Type its body travels under."""

FORMAT_OF_MEDIA_TYPE = {v: k for k, v in MEDIA_TYPES.items()}

_ZSTD_LEVEL = 3

__all__ = [
    "FORMAT_OF_MEDIA_TYPE",
    "MAX_HEADER_BYTES",
    "MEDIA_TYPES",
    "WireFormat",
    "decode_wire",
    "encode_wire",
    "max_upload_bytes",
]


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


def max_upload_bytes(layout: Layout) -> int:
    """The most bytes an update of ``layout`` can take in either wire format.

    A float32 body is its header plus the tensors' bytes; an f16z body compresses half of
    that (zstd adds a few bytes per 128 KiB at worst). The server refuses a longer body
    before reading it, however large ``max_body_bytes`` is.
    """
    return 8 + MAX_HEADER_BYTES + 4 * layout.size + 1024


def decode_wire(
    data: bytes | bytearray, fmt: WireFormat, *, max_bytes: int, layout: Layout | None = None
) -> NamedArrays:
    """Parse a body in wire format ``fmt`` into float32 (``f16z``) or as-sent arrays.

    With ``layout`` (the server's model), the safetensors header is checked first: the
    tensor names, shapes and dtypes must be the layout's (``IncompatibleUpdate``
    otherwise), and nothing is inflated or copied before that; an f16z body is inflated
    to at most the size of the model it claims to be. Memory per call is then one model
    in float32 plus one tensor's float16 bytes, whatever the body says.

    Raises ``MalformedWeights`` for bytes that are not that format, ``BodyTooLarge`` for an
    f16z body that declares or inflates to more than ``max_bytes`` or than its model.
    """
    if fmt == "f32":
        return _decode(_BufferReader(data), len(data), "f32", max_bytes, layout)
    if fmt != "f16z":
        raise ValueError(f"unknown wire format {fmt!r}; expected one of {list(MEDIA_TYPES)}")
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as err:
        raise MalformedWeights(f"not a zstd frame: {err}") from err
    cap = max_bytes if layout is None else min(max_bytes, _f16z_bound(layout))
    if declared > cap:
        raise BodyTooLarge(f"the zstd frame declares {declared} bytes; at most {cap} are accepted")
    reader = _ZstdReader(data)
    return _decode(reader, cap, "f16z", max_bytes, layout)


MAX_HEADER_BYTES = 64 * 1024
"""Largest safetensors header (JSON) accepted from a client, bytes."""

_DTYPES: dict[str, np.dtype] = {
    "F16": np.dtype("<f2"),
    "F32": np.dtype("<f4"),
    "F64": np.dtype("<f8"),
}


def _f16z_bound(layout: Layout) -> int:
    return 8 + MAX_HEADER_BYTES + 2 * layout.size


class _BufferReader:
    """Sequential reads from bytes already in memory."""

    def __init__(self, data: bytes | bytearray) -> None:
        self._view = memoryview(data)
        self._pos = 0

    def read(self, n: int) -> memoryview:
        out = self._view[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    def at_end(self) -> bool:
        return self._pos >= len(self._view)


class _ZstdReader:
    """Sequential reads from a zstd frame, inflating only what is read."""

    def __init__(self, data: bytes | bytearray) -> None:
        self._reader = zstandard.ZstdDecompressor().stream_reader(data)

    def read(self, n: int) -> bytes:
        parts: list[bytes] = []
        got = 0
        try:
            while got < n:
                part = self._reader.read(n - got)
                if not part:
                    break
                parts.append(part)
                got += len(part)
        except zstandard.ZstdError as err:
            raise MalformedWeights(f"not a zstd frame: {err}") from err
        return b"".join(parts)

    def at_end(self) -> bool:
        return self.read(1) == b""


def _decode(
    reader: _BufferReader | _ZstdReader,
    cap: int,
    fmt: WireFormat,
    max_bytes: int,
    layout: Layout | None,
) -> NamedArrays:
    """The tensors of one safetensors file read from ``reader``, header first."""
    head = bytes(reader.read(8))
    if len(head) < 8:
        raise MalformedWeights("not a safetensors model: shorter than its 8-byte header size")
    n_header = int.from_bytes(head, "little")
    if n_header > MAX_HEADER_BYTES:
        raise MalformedWeights(
            f"not a safetensors model: a header of {n_header} bytes (at most "
            f"{MAX_HEADER_BYTES} are accepted)"
        )
    raw = bytes(reader.read(n_header))
    if len(raw) < n_header:
        raise MalformedWeights("not a safetensors model: the body ends inside its header")
    entries = _entries(raw, fmt, layout)
    data_bytes = entries[-1][2] if entries else 0
    total = 8 + n_header + data_bytes
    if total > min(cap, max_bytes):
        raise BodyTooLarge(
            f"the model it describes takes {total} bytes; at most {min(cap, max_bytes)} "
            "are accepted"
        )
    out: NamedArrays = {}
    for name, dtype, begin, end, shape in sorted(entries, key=lambda e: e[2]):
        chunk = reader.read(end - begin)
        if len(chunk) < end - begin:
            raise MalformedWeights(f"not a safetensors model: the data ends inside {name!r}")
        arr = np.frombuffer(chunk, dtype=dtype).reshape(shape)
        if fmt == "f16z":
            out[name] = _unshuffle(arr).astype(np.float32)
        else:
            out[name] = np.array(arr, dtype=dtype.newbyteorder("="))  # an owned, writable copy
    if not reader.at_end():
        if fmt == "f16z":
            raise BodyTooLarge("the zstd frame inflates beyond the model it describes")
        raise MalformedWeights("not a safetensors model: bytes after the last tensor")
    if layout is not None:
        return {name: out[name] for name in layout.names}
    return out


def _entries(
    raw: bytes, fmt: WireFormat, layout: Layout | None
) -> list[tuple[str, np.dtype, int, int, tuple[int, ...]]]:
    """(name, dtype, begin, end, shape) per tensor, in data order, checked: real dtypes,
    shapes and offsets that tile the data exactly, and (with ``layout``) the layout's
    names, shapes and dtypes."""
    try:
        header = json.loads(raw)
    except (ValueError, RecursionError) as err:
        raise MalformedWeights(f"not a safetensors model: the header is not JSON: {err}") from None
    if not isinstance(header, dict):
        raise MalformedWeights("not a safetensors model: the header is not a JSON object")
    header.pop("__metadata__", None)
    if layout is not None:
        missing = [n for n in layout.names if n not in header]
        if missing:
            raise IncompatibleUpdate(
                f"tensor {missing[0]!r} is missing from the update ({len(missing)} missing in all)"
            )
        extra = [n for n in header if n not in layout.names]
        if extra:
            raise IncompatibleUpdate(
                f"tensor {extra[0]!r} is not in the model ({len(extra)} unexpected in all)"
            )
    entries = []
    for name, info in header.items():
        if not isinstance(info, dict):
            raise MalformedWeights(f"not a safetensors model: entry {name!r} is not an object")
        code, shape, offsets = info.get("dtype"), info.get("shape"), info.get("data_offsets")
        if code not in _DTYPES:
            raise MalformedWeights(
                f"tensor {name!r} has dtype {code}; model weights must be floating point"
            )
        if fmt == "f16z" and code != "F16":
            raise MalformedWeights(f"tensor {name!r} has dtype {code}; f16z carries float16")
        if not (
            isinstance(shape, list)
            and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
            and isinstance(offsets, list)
            and len(offsets) == 2
            and all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in offsets)
        ):
            raise MalformedWeights(f"not a safetensors model: entry {name!r} is malformed")
        dtype = _DTYPES[code]
        entries.append((name, dtype, offsets[0], offsets[1], tuple(shape)))
    if layout is not None:
        want = dict(zip(layout.names, zip(layout.shapes, layout.dtypes, strict=True), strict=True))
        for name, dtype, _, _, shape in sorted(entries, key=lambda e: layout.names.index(e[0])):
            ref_shape, ref_dtype = want[name]
            if shape != ref_shape:
                raise IncompatibleUpdate(f"tensor {name!r} has shape {shape}, expected {ref_shape}")
            sent = np.dtype(np.float32) if fmt == "f16z" else dtype.newbyteorder("=")
            if sent != ref_dtype:
                raise IncompatibleUpdate(f"tensor {name!r} has dtype {sent}, expected {ref_dtype}")
    entries.sort(key=lambda e: e[2])
    position = 0
    for name, dtype, begin, end, shape in entries:
        if begin != position or end - begin != math.prod(shape) * dtype.itemsize:
            raise MalformedWeights(
                f"not a safetensors model: tensor {name!r} does not fill bytes {begin}..{end}"
            )
        position = end
    return entries


def _shuffle(half: np.ndarray) -> np.ndarray:
    """float16 array whose raw bytes are the low bytes of ``half``, then its high bytes."""
    raw = np.ascontiguousarray(half.reshape(-1)).view(np.uint8).reshape(-1, 2)
    return np.ascontiguousarray(raw.T).reshape(-1).view(np.float16).reshape(half.shape)


def _unshuffle(shuffled: np.ndarray) -> np.ndarray:
    """Inverse of ``_shuffle``."""
    raw = np.ascontiguousarray(shuffled.reshape(-1)).view(np.uint8).reshape(2, -1)
    return np.ascontiguousarray(raw.T).reshape(-1).view(np.float16).reshape(shuffled.shape)
