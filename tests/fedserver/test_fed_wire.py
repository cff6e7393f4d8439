"""The HTTP wire formats: exact f32, bounded-error f16z, and bounded decoding of junk."""

from __future__ import annotations

import numpy as np
import pytest
import safetensors.numpy
import zstandard

from fedserver.errors import MalformedWeights
from fedserver.wire import decode_wire, encode_wire


def model(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "odd": rng.normal(0, 0.1, size=(7, 3)).astype(np.float32),  # an odd element count
        "tiny": np.array([1e-6, -3e-7, 0.0], np.float32),  # below float16's normal range
        "scalar": np.array(2.5, np.float32),  # 0-d
        "big": rng.normal(0, 1, size=(64, 64)).astype(np.float32),
    }


def test_f32_round_trip_is_exact() -> None:
    m = model()
    back = decode_wire(encode_wire(m, "f32"), "f32", max_bytes=1 << 20)
    for k, v in m.items():
        np.testing.assert_array_equal(back[k], v)


def test_f16z_round_trip_within_float16_rounding() -> None:
    m = model()
    back = decode_wire(encode_wire(m, "f16z"), "f16z", max_bytes=1 << 20)

    assert set(back) == set(m)
    for k, v in m.items():
        assert back[k].dtype == np.float32 and back[k].shape == v.shape
        normal = np.abs(v) >= 6.1e-5
        err = np.abs(back[k] - v)
        assert np.all(err[normal] <= np.abs(v[normal]) * 2.0**-11)
        assert np.all(err[~normal] <= 3e-8)


def test_f16z_is_smaller_than_f32() -> None:
    m = {"w": np.random.default_rng(1).normal(0, 0.05, size=(256, 256)).astype(np.float32)}
    assert len(encode_wire(m, "f16z")) < len(encode_wire(m, "f32")) / 2


def test_f16z_refuses_values_float16_cannot_hold() -> None:
    with pytest.raises(MalformedWeights, match="float16 cannot hold"):
        encode_wire({"w": np.array([1e6], np.float32)}, "f16z")


@pytest.mark.parametrize(
    "body, message",
    [
        (b"\x00" * 64, "not a zstd frame"),
        (zstandard.ZstdCompressor().compress(b"not safetensors"), "not a safetensors model"),
        (
            zstandard.ZstdCompressor().compress(
                safetensors.numpy.save({"w": np.zeros(4, np.float32)})
            ),
            "f16z carries float16",
        ),
    ],
)
def test_f16z_decoding_junk_names_the_problem(body: bytes, message: str) -> None:
    with pytest.raises(MalformedWeights, match=message):
        decode_wire(body, "f16z", max_bytes=1 << 20)


def test_a_zip_bomb_is_refused_without_inflating_it() -> None:
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\x00" * (64 << 20))
    assert len(bomb) < 64 * 1024

    with pytest.raises(MalformedWeights, match="more than"):
        decode_wire(bomb, "f16z", max_bytes=1 << 20)
