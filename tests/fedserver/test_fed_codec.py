"""The safetensors codec: exact round trips, hostile bytes refused, atomic files."""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
import pytest

from fedserver import MalformedWeights, NamedArrays, checksum, decode, encode, load_file, save_file


def _model(seed: int = 0) -> NamedArrays:
    rng = np.random.default_rng(seed)
    return {
        "actor.0.weight": rng.normal(size=(16, 8)).astype(np.float32),
        "actor.0.bias": rng.normal(size=16).astype(np.float32),
        "critic.2.weight": rng.normal(size=(1, 16)).astype(np.float32),
        "log_std": np.array(-0.5, dtype=np.float64),
    }


def _assert_same(a: NamedArrays, b: NamedArrays) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].shape == b[name].shape, name
        np.testing.assert_array_equal(a[name], b[name])


def test_round_trip_is_exact() -> None:
    model = _model()

    out = decode(encode(model))

    _assert_same(out, model)


def test_decoded_arrays_are_writable_copies() -> None:
    out = decode(encode(_model()))

    out["actor.0.bias"][0] = 1.0  # must not raise (a view of bytes would be read-only)


def test_non_contiguous_array_is_encoded_by_value() -> None:
    base = np.arange(12, dtype=np.float32).reshape(3, 4)
    model = {"w": base.T, "s": base[:, ::2]}

    out = decode(encode(model))

    np.testing.assert_array_equal(out["w"], base.T)
    np.testing.assert_array_equal(out["s"], base[:, ::2])


def test_encoding_is_deterministic() -> None:
    assert encode(_model()) == encode(_model())


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"garbage, not weights",
        b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}",
        b"\xff" * 64,
    ],
)
def test_garbage_is_malformed(data: bytes) -> None:
    with pytest.raises(MalformedWeights, match=r"not a safetensors model"):
        decode(data)


def test_pickle_payload_is_rejected_without_running_it() -> None:
    payload = pickle.dumps({"actor.0.weight": np.zeros(3, np.float32)})

    with pytest.raises(MalformedWeights):
        decode(payload)


def test_npy_payload_is_rejected() -> None:
    buf = io.BytesIO()
    np.save(buf, np.zeros(3, np.float32))

    with pytest.raises(MalformedWeights):
        decode(buf.getvalue())


def test_truncated_data_is_malformed() -> None:
    data = encode(_model())

    with pytest.raises(MalformedWeights):
        decode(data[:-10])


@pytest.mark.parametrize("dtype", [np.int64, np.int8, np.bool_, np.complex64])
def test_decode_rejects_non_float_tensors(dtype: type) -> None:
    import safetensors.numpy

    data = safetensors.numpy.save({"step": np.zeros(2, dtype=dtype)})

    with pytest.raises(MalformedWeights, match=r"'step' has dtype .* must be floating point"):
        decode(data)


def test_encode_rejects_non_float_tensors() -> None:
    with pytest.raises(MalformedWeights, match=r"'step' has dtype int64"):
        encode({"step": np.zeros(2, dtype=np.int64)})


def test_encode_rejects_non_arrays() -> None:
    with pytest.raises(MalformedWeights, match=r"'w' is a list"):
        encode({"w": [1.0, 2.0]})  # type: ignore[dict-item]


def test_checksum_is_sha256_hex_and_changes_with_content() -> None:
    model = _model()
    data = encode(model)
    model["actor.0.bias"][3] += 1e-3

    assert len(checksum(data)) == 64
    assert checksum(data) == checksum(encode(_model()))
    assert checksum(data) != checksum(encode(model))


def test_save_and_load_file(tmp_path: Path) -> None:
    path = tmp_path / "global.safetensors"

    save_file(path, _model())

    _assert_same(load_file(path), _model())


def test_atomic_save_leaves_no_tmp_file_and_replaces(tmp_path: Path) -> None:
    path = tmp_path / "global.safetensors"
    save_file(path, _model(0))

    save_file(path, _model(1))

    assert [p.name for p in tmp_path.iterdir()] == ["global.safetensors"]
    _assert_same(load_file(path), _model(1))


def test_failed_save_keeps_the_old_file_and_leaves_no_tmp(tmp_path: Path) -> None:
    path = tmp_path / "global.safetensors"
    save_file(path, _model(0))

    with pytest.raises(MalformedWeights):
        save_file(path, {"step": np.zeros(1, np.int64)})

    assert [p.name for p in tmp_path.iterdir()] == ["global.safetensors"]
    _assert_same(load_file(path), _model(0))


def test_load_file_names_the_bad_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.safetensors"
    path.write_bytes(b"not weights")

    with pytest.raises(MalformedWeights, match=r"bad.safetensors: not a safetensors model"):
        load_file(path)
