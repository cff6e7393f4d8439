"""The shared gas readings (``DEBUG_FLOAT_ARRAY`` "GAS_READ"), through real bytes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import (
    DEBUG_ARRAY_LENGTH,
    READINGS_ARRAY_ID,
    READINGS_PER_MESSAGE,
    MalformedPayload,
    PayloadDecoder,
    PayloadError,
    encode_readings,
)

FRAME = GeodeticFrame(lat=36.3725, lon=127.3620, alt=60.0)


def sender(system_id: int) -> Any:
    return mavlink.MAVLink(None, srcSystem=system_id, srcComponent=191)


def wire(msg: Any, system_id: int) -> Any:
    """Pack as ``system_id``'s companion, parse with a fresh parser."""
    parsed = mavlink.MAVLink(None).parse_buffer(msg.pack(sender(system_id)))
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


def raw(values: list[float], array_id: int = READINGS_ARRAY_ID) -> Any:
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

    assert lenient.handle(wire(raw(values, array_id), 1)) is False
    with pytest.raises(MalformedPayload) as refused:
        strict.handle(wire(raw(values, array_id), 1))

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
