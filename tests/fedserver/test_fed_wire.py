"""The HTTP wire formats: exact f32, bounded-error f16z, and bounded decoding of junk."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import safetensors.numpy
import zstandard

from fedserver.errors import BodyTooLarge, IncompatibleUpdate, MalformedWeights
from fedserver.weights import Layout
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

    with pytest.raises(BodyTooLarge, match="declares"):
        decode_wire(bomb, "f16z", max_bytes=1 << 20)


# -- checked against the model before anything is inflated or widened --------------------


def _bomb(name: str, elements: int) -> bytes:
    raw = safetensors.numpy.save({name: np.zeros(elements, np.float16)})
    return bytes(zstandard.ZstdCompressor(level=19).compress(raw))


def test_f16z_bomb_claiming_a_huge_tensor_is_refused_without_inflating_it() -> None:
    m = model()
    bomb = _bomb("big", 7_800_000)  # 15.6 MB of float16, well under max_bytes
    tracemalloc.start()

    with pytest.raises(BodyTooLarge, match="declares"):
        decode_wire(bomb, "f16z", max_bytes=16 << 20, layout=Layout.of(m))

    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(bomb) < 2048 and peak < 1 << 20


def test_f16z_bomb_without_a_declared_size_stops_at_the_models_size() -> None:
    m = model()
    raw = safetensors.numpy.save({"big": np.zeros(7_800_000, np.float16)})
    streamed = zstandard.ZstdCompressor(write_content_size=False).compressobj()
    bomb = streamed.compress(raw) + streamed.flush()
    tracemalloc.start()

    with pytest.raises(IncompatibleUpdate, match="'odd' is missing"):
        decode_wire(bomb, "f16z", max_bytes=16 << 20, layout=Layout.of(m))

    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 1 << 20  # the header was enough to refuse it


def test_a_header_that_matches_the_model_with_more_data_behind_it_is_too_large() -> None:
    m = model()
    inflated = zstandard.ZstdDecompressor().decompress(encode_wire(m, "f16z"))
    longer = zstandard.ZstdCompressor(write_content_size=False).compressobj()
    body = longer.compress(inflated + b"\0" * (8 << 20)) + longer.flush()

    with pytest.raises(BodyTooLarge, match="inflates beyond"):
        decode_wire(body, "f16z", max_bytes=16 << 20, layout=Layout.of(m))


@pytest.mark.parametrize("fmt", ["f32", "f16z"])
def test_shapes_names_and_dtypes_are_checked_from_the_header(fmt: str) -> None:
    m = model()
    wrong_shape = {**m, "odd": np.zeros((3, 7), np.float32)}
    missing = {k: v for k, v in m.items() if k != "tiny"}
    extra = {**m, "more": np.zeros(2, np.float32)}
    cases = [(wrong_shape, r"'odd' has shape \(3, 7\)"), (missing, "'tiny' is missing"),
             (extra, "'more' is not in the model")]  # fmt: skip
    if fmt == "f32":
        cases.append(({**m, "big": m["big"].astype(np.float64)}, "'big' has dtype float64"))
    for arrays, message in cases:
        with pytest.raises(IncompatibleUpdate, match=message):
            decode_wire(encode_wire(arrays, fmt), fmt, max_bytes=1 << 20, layout=Layout.of(m))  # type: ignore[arg-type]


@pytest.mark.parametrize("fmt", ["f32", "f16z"])
def test_decoding_against_a_layout_gives_the_same_arrays_in_the_models_order(fmt: str) -> None:
    m = model()
    body = encode_wire(m, fmt)  # type: ignore[arg-type]

    checked = decode_wire(body, fmt, max_bytes=1 << 20, layout=Layout.of(m))  # type: ignore[arg-type]
    plain = decode_wire(body, fmt, max_bytes=1 << 20)  # type: ignore[arg-type]

    assert list(checked) == list(m)
    for k in m:
        np.testing.assert_array_equal(checked[k], plain[k])
        assert checked[k].flags.writeable and checked[k].dtype == np.float32


@pytest.mark.parametrize(
    "body, message",
    [
        (b"\x05\x00", "shorter than its 8-byte header size"),
        ((1 << 40).to_bytes(8, "little") + b"{}", "a header of"),
        ((10).to_bytes(8, "little") + b"{", "ends inside its header"),
        ((2).to_bytes(8, "little") + b"[]", "not a JSON object"),
        ((2).to_bytes(8, "little") + b"{]", "not JSON"),
    ],
)
def test_f32_junk_names_the_problem(body: bytes, message: str) -> None:
    with pytest.raises(MalformedWeights, match=message):
        decode_wire(body, "f32", max_bytes=1 << 20, layout=Layout.of(model()))
