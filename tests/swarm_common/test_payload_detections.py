"""What companions share: the gas detection (``DEBUG_FLOAT_ARRAY`` "GAS_HIT") and the
readings (``DEBUG_FLOAT_ARRAY`` "GAS_READ"), through real bytes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import (
    DEBUG_ARRAY_LENGTH,
    DETECTION_ARRAY_ID,
    READINGS_ARRAY_ID,
    READINGS_PER_MESSAGE,
    MalformedPayload,
    PayloadDecoder,
    PayloadError,
    encode_detection,
    encode_readings,
)

FRAME = GeodeticFrame(lat=36.3725, lon=127.3620, alt=60.0)


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def sender(system_id: int) -> Any:
    return mavlink.MAVLink(None, srcSystem=system_id, srcComponent=191)


def wire(msg: Any, system_id: int) -> Any:
    """Pack as ``system_id``'s companion, parse with a fresh parser."""
    parsed = mavlink.MAVLink(None).parse_buffer(msg.pack(sender(system_id)))
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


def raw_hit(values: list[float], array_id: int = DETECTION_ARRAY_ID) -> Any:
    """A GAS_HIT as anyone could build it, without ``encode_detection``'s checks."""
    data = values + [math.nan] * (DEBUG_ARRAY_LENGTH - len(values))
    return sender(1).debug_float_array_encode(0, b"GAS_HIT", array_id, data)


def test_a_detection_arrives_exact_to_float32_under_its_senders_id() -> None:
    # Prepare
    clock = Clock()
    decoder = PayloadDecoder(FRAME, clock=clock)
    position = np.array([12.25, -8.5, 10.125])

    # Execute: system 4 sends one detection, 3 s old, that arrives at 1000 s; then a newer
    # one from system 4 and one from system 2.
    first = decoder.handle(wire(encode_detection(sender(4), position, 0.75, 3.0, 7_000), 4))
    heard_first = decoder.detections
    clock.now = 1002.0
    decoder.handle(wire(encode_detection(sender(4), position + 1.0, 1.5, 0.5), 4))
    decoder.handle(wire(encode_detection(sender(2), [0.0, 0.0, 5.0], 0.1, 0.0), 2))

    # Assert: per system id, the latest, with where, how strong, how old and when it came.
    assert first is True and decoder.rejected == 0
    hit = heard_first[4]
    assert (hit.system_id, hit.level, hit.age_s, hit.time_usec) == (4, 0.75, 3.0, 7_000)
    np.testing.assert_array_equal(hit.position_enu, position)
    assert hit.received == 1000.0 and hit.age_at(1010.0) == 13.0
    assert not hit.position_enu.flags.writeable
    assert sorted(decoder.detections) == [2, 4]
    latest = decoder.detections[4]
    np.testing.assert_array_equal(latest.position_enu, position + 1.0)
    assert (latest.level, latest.age_s, latest.received) == (1.5, 0.5, 1002.0)


@pytest.mark.parametrize(
    ("values", "array_id", "reason"),
    [
        ([math.nan, 0.0, 5.0, 1.0, 2.0], DETECTION_ARRAY_ID, "detection_position"),
        ([1.0, math.inf, 5.0, 1.0, 2.0], DETECTION_ARRAY_ID, "detection_position"),
        ([1.0, 2.0, 5.0, math.nan, 2.0], DETECTION_ARRAY_ID, "detection_level"),
        ([1.0, 2.0, 5.0, 1.0, -0.5], DETECTION_ARRAY_ID, "detection_age"),
        ([1.0, 2.0, 5.0, 1.0, math.nan], DETECTION_ARRAY_ID, "detection_age"),
        ([1.0, 2.0, 5.0, 1.0, 2.0, 9.0], DETECTION_ARRAY_ID, "detection_values"),
        ([1.0, 2.0, 5.0, 1.0, 2.0], 1, "detection_array_id"),
    ],
)
def test_a_malformed_detection_is_refused_counted_and_keeps_the_last_good(
    values: list[float], array_id: int, reason: str
) -> None:
    decoder = PayloadDecoder(FRAME)
    decoder.handle(wire(encode_detection(sender(3), [1.0, 2.0, 3.0], 1.0, 1.0), 3))

    took = decoder.handle(wire(raw_hit(values, array_id), 3))

    assert took is False
    assert decoder.errors == {reason: 1}
    np.testing.assert_array_equal(decoder.detections[3].position_enu, [1.0, 2.0, 3.0])
    strict = PayloadDecoder(FRAME, strict=True)
    with pytest.raises(MalformedPayload) as err:
        strict.handle(wire(raw_hit(values, array_id), 3))
    assert err.value.reason == reason


@pytest.mark.parametrize(
    ("position", "level", "age", "field"),
    [
        ([math.nan, 0.0, 0.0], 1.0, 0.0, "position_enu"),
        ([1e39, 0.0, 0.0], 1.0, 0.0, "position_enu"),
        ([0.0, 0.0, 0.0], math.inf, 0.0, "level"),
        ([0.0, 0.0, 0.0], 1.0, -1.0, "age_s"),
        ([0.0, 0.0], 1.0, 0.0, "position_enu"),
    ],
)
def test_encoding_refuses_a_detection_the_contract_cannot_carry(
    position: list[float], level: float, age: float, field: str
) -> None:
    with pytest.raises(PayloadError, match=field):
        encode_detection(sender(1), position, level, age)


def test_a_decoder_of_one_vehicle_ignores_the_others_detections() -> None:
    decoder = PayloadDecoder(FRAME, system_id=1)

    took = decoder.handle(wire(encode_detection(sender(2), [0.0, 0.0, 1.0], 1.0, 0.0), 2))

    assert took is False and decoder.detections == {} and decoder.ignored == 1


def raw_read(values: list[float], array_id: int = READINGS_ARRAY_ID) -> Any:
    """A GAS_READ as anyone could build it, without ``encode_readings``'s checks."""
    data = values + [math.nan] * (DEBUG_ARRAY_LENGTH - len(values))
    return sender(1).debug_float_array_encode(0, b"GAS_READ", array_id, data)


def test_readings_arrive_exact_to_float32_under_their_senders_id_and_numbers() -> None:
    # Prepare: 8 readings of system 3's search 12345678, hits and misses, the last newest.
    now = [500.0]
    decoder = PayloadDecoder(FRAME, clock=lambda: now[0])
    rows = [
        (100 + j, [1.5 * j, -2.25, 10.0], 0.0 if j % 3 else 0.375 * j, 7.0 - j) for j in range(8)
    ]

    # Execute
    taken = decoder.handle(wire(encode_readings(sender(3), 12_345_678, rows), 3))
    readings = decoder.take_readings()
    again = decoder.take_readings()

    # Assert: every reading once, in order, with its numbers, where, level and age.
    assert taken is True and decoder.rejected == 0 and again == []
    assert [(r.system_id, r.epoch, r.seq) for r in readings] == [
        (3, 12_345_678, 100 + j) for j in range(8)
    ]
    for r, (_, pos, level, age) in zip(readings, rows, strict=True):
        np.testing.assert_array_equal(r.position_enu, pos)
        assert r.level == pytest.approx(level, rel=1e-7) and r.age_s == age
        assert r.received == 500.0 and r.age_at(502.0) == age + 2.0
        assert not r.position_enu.flags.writeable


@pytest.mark.parametrize(
    ("values", "array_id", "reason"),
    [
        ([5.0, 1.0, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0], 9, "readings_array_id"),
        ([5.0, 0.0], READINGS_ARRAY_ID, "readings_count"),
        ([5.0, 9.0] + [0.0] * 54, READINGS_ARRAY_ID, "readings_count"),
        ([5.0, 1.5, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_count"),
        ([5.0, 1.0, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0, 7.0], READINGS_ARRAY_ID, "readings_values"),
        ([5.0, 2.0, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_values"),
        ([-1.0, 1.0, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_epoch"),
        ([2.0**24, 1.0, 0.0, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_epoch"),
        ([5.0, 1.0, 0.5, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_seq"),
        ([5.0, 1.0, -3.0, 1.0, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_seq"),
        ([5.0, 1.0, 0.0, math.inf, 2.0, 3.0, 0.5, 0.0], READINGS_ARRAY_ID, "readings_values"),
        ([5.0, 1.0, 0.0, 1.0, 2.0, 3.0, 0.5, -1.0], READINGS_ARRAY_ID, "readings_age"),
    ],
)
def test_a_malformed_gas_read_is_refused_whole_under_its_reason(
    values: list[float], array_id: int, reason: str
) -> None:
    lenient = PayloadDecoder(FRAME)
    strict = PayloadDecoder(FRAME, strict=True)

    assert lenient.handle(wire(raw_read(values, array_id), 1)) is False
    with pytest.raises(MalformedPayload) as refused:
        strict.handle(wire(raw_read(values, array_id), 1))

    assert lenient.errors == {reason: 1} and refused.value.reason == reason
    assert lenient.take_readings() == [] and strict.take_readings() == []


@pytest.mark.parametrize(
    ("epoch", "rows", "field"),
    [
        (-1, [(0, [0.0, 0.0, 0.0], 1.0, 0.0)], "epoch"),
        (1.5, [(0, [0.0, 0.0, 0.0], 1.0, 0.0)], "epoch"),
        (1, [], "readings"),
        (1, [(0, [0.0, 0.0, 0.0], 1.0, 0.0)] * (READINGS_PER_MESSAGE + 1), "readings"),
        (1, [(2**24, [0.0, 0.0, 0.0], 1.0, 0.0)], "seq"),
        (1, [(0, [0.0, math.nan, 0.0], 1.0, 0.0)], "reading 0"),
        (1, [(0, [0.0, 0.0, 0.0], 1e39, 0.0)], "reading 0"),
        (1, [(0, [0.0, 0.0, 0.0], 1.0, -0.5)], "reading 0"),
        (1, [(0, [0.0, 0.0], 1.0, 0.0)], "position_enu"),
    ],
)
def test_readings_the_contract_cannot_carry_are_refused_naming_the_field(
    epoch: Any, rows: list[Any], field: str
) -> None:
    with pytest.raises(PayloadError, match=field):
        encode_readings(sender(1), epoch, rows)


def test_a_decoder_nobody_drains_keeps_only_the_latest_readings() -> None:
    decoder = PayloadDecoder(FRAME)
    for k in range(600):
        rows = [(8 * k + j, [0.0, 0.0, 0.0], 0.0, 0.0) for j in range(8)]
        decoder.handle(wire(encode_readings(sender(2), 1, rows), 2))

    readings = decoder.take_readings()

    assert len(readings) == 4096 and readings[-1].seq == 8 * 600 - 1
