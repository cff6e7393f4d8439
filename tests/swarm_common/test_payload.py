"""The payload's MAVLink contract, through real bytes: encode, pack, parse, decode."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from missions import load_mission
from sim_vehicle import Swarm
from swarm_common import payload
from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import (
    MalformedPayload,
    PayloadDecoder,
    PayloadError,
    encode_gas,
    encode_layout,
    encode_nearest,
    encode_neighbours,
    encode_payload,
)
from swarm_common.sensors import sensor_offsets

FRAME = GeodeticFrame(lat=36.3725, lon=127.3620, alt=60.0)
ANGLE_TOLERANCE = math.radians(0.01)  # a float32 quaternion points far better than this


def sender(system_id: int = 7) -> Any:
    return mavlink.MAVLink(None, srcSystem=system_id, srcComponent=mavlink.MAV_COMP_ID_PERIPHERAL)


def over_the_wire(messages: list[Any], mav: Any | None = None) -> list[Any]:
    """Pack with the sender, parse the bytes with a fresh parser."""
    mav = sender() if mav is None else mav
    wire = b"".join(m.pack(mav) for m in messages)
    parsed = mavlink.MAVLink(None).parse_buffer(wire)
    assert parsed is not None
    assert len(parsed) == len(messages)
    return list(parsed)


def decode(messages: list[Any], **kwargs: Any) -> PayloadDecoder:
    decoder = PayloadDecoder(FRAME, **kwargs)
    for msg in over_the_wire(messages):
        decoder.handle(msg)
    return decoder


def gas_message(data: list[float], *, name: bytes = b"GAS", array_id: int = 1) -> Any:
    return sender().debug_float_array_encode(5, name, array_id, data)


def padded(values: list[float]) -> list[float]:
    return values + [math.nan] * (payload.DEBUG_ARRAY_LENGTH - len(values))


# Gas readings.


@pytest.mark.parametrize("k", [4, 6, 12, 58])
def test_gas_readings_arrive_exact_to_float32_for_every_supported_k(k: int) -> None:
    gas = np.random.default_rng(k).normal(1e-3, 5e-4, size=k)

    decoder = decode(encode_gas(sender(), gas, time_usec=1_234_567))

    assert decoder.gas is not None
    assert decoder.gas.shape == (k,)
    assert decoder.gas.dtype == np.float64
    np.testing.assert_array_equal(decoder.gas, gas.astype(np.float32))
    assert decoder.gas_time_usec == 1_234_567
    assert decoder.gas_mean == pytest.approx(gas.mean(), rel=1e-6)
    assert decoder.rejected == 0


@pytest.mark.parametrize("k", [0, 3, 59, 100])
def test_encoding_rejects_a_sensor_count_one_array_cannot_carry(k: int) -> None:
    with pytest.raises(PayloadError, match="gas: DEBUG_FLOAT_ARRAY carries 4 to 58"):
        encode_gas(sender(), np.ones(k), time_usec=0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e39])
def test_encoding_rejects_readings_that_are_not_finite_float32(bad: float) -> None:
    gas = np.ones(12)
    gas[3] = bad

    with pytest.raises(PayloadError, match="gas: readings must be finite"):
        encode_gas(sender(), gas, time_usec=0)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (padded([1.0, 2.0, 3.0]), "gas_values"),  # short: k = 3
        (padded([1.0, 2.0, math.nan, 4.0, 5.0]), "gas_values"),  # NaN inside the readings
        (padded([1.0, 2.0, math.inf, 4.0, 5.0]), "gas_values"),
        (padded([math.nan] * 0), "gas_values"),  # empty
    ],
)
def test_a_malformed_gas_array_is_rejected_counted_and_keeps_the_last_good(
    data: list[float], reason: str
) -> None:
    good = encode_gas(sender(), np.arange(1.0, 13.0), time_usec=1)[0]

    decoder = decode([good, gas_message(data)])

    assert decoder.errors == {reason: 1}
    assert decoder.rejected == 1
    assert decoder.last_error is not None
    assert decoder.last_error.startswith(reason)
    assert decoder.gas is not None
    np.testing.assert_array_equal(decoder.gas, np.arange(1.0, 13.0))


def test_gas_with_the_wrong_array_id_is_rejected_and_other_names_are_ignored() -> None:
    data = padded([1.0] * 12)

    decoder = decode([gas_message(data, array_id=9), gas_message(data, name=b"TEMP", array_id=1)])

    assert decoder.errors == {"gas_array_id": 1}
    assert decoder.ignored == 1
    assert decoder.gas is None


def test_a_gas_array_of_another_k_than_expected_is_rejected() -> None:
    decoder = decode(encode_gas(sender(), np.ones(8), time_usec=0), expected_k=12)

    assert decoder.errors == {"gas_values": 1}
    assert decoder.last_error == "gas_values: gas: 8 values, expected 12"
    assert decoder.gas is None


def test_a_strict_decoder_raises_with_the_reason() -> None:
    decoder = PayloadDecoder(FRAME, strict=True)
    (msg,) = over_the_wire([gas_message(padded([1.0, 2.0]))])

    with pytest.raises(MalformedPayload, match="need at least 4") as caught:
        decoder.handle(msg)

    assert caught.value.reason == "gas_values"
    assert decoder.errors == {"gas_values": 1}


# Sensor layout.


@pytest.mark.parametrize("layout", ["edges12", "faces6", "corners8"])
def test_the_sensor_layout_arrives_and_then_fixes_k(layout: str) -> None:
    mission = load_mission("paper_gas_search", overrides={"sensors.layout": layout})
    offsets = sensor_offsets(mission.sensors)
    k = offsets.shape[0]

    decoder = decode(
        [
            *encode_layout(sender(), offsets, time_usec=10),
            *encode_gas(sender(), np.ones(k), time_usec=11),
            *encode_gas(sender(), np.ones(k + 1), time_usec=12),
        ]
    )

    assert decoder.sensor_offsets is not None
    np.testing.assert_array_equal(decoder.sensor_offsets, offsets.astype(np.float32))
    assert decoder.gas_time_usec == 11
    assert decoder.errors == {"gas_values": 1}


def test_layout_axes_of_different_times_do_not_mix() -> None:
    offsets = np.random.default_rng(0).normal(size=(12, 3))
    old = encode_layout(sender(), offsets, time_usec=1)
    new = encode_layout(sender(), offsets * 2, time_usec=2)

    decoder = decode([old[0], old[1], new[2], new[0], new[1]])

    assert decoder.sensor_offsets is not None
    np.testing.assert_array_equal(decoder.sensor_offsets, (offsets * 2).astype(np.float32))


def test_encoding_rejects_a_layout_of_the_wrong_shape() -> None:
    with pytest.raises(PayloadError, match="offsets: expected shape"):
        encode_layout(sender(), np.zeros((59, 3)), time_usec=0)


# The nearest object.


def unit_vectors(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("clearance", [0.0, 0.37, 4.999, 14.2, 312.5])
def test_the_nearest_object_arrives_to_the_centimetre_in_any_3d_direction(
    clearance: float,
) -> None:
    for direction in [*unit_vectors(20, 1), np.array([0.0, -1.0, 0.0]), np.array([0, 0, -1.0])]:
        offset = direction * clearance if clearance > 0 else direction * 1e-3

        decoder = decode([encode_nearest(sender(), offset, clearance, time_usec=0)])

        assert decoder.nearest_clearance == pytest.approx(clearance, abs=0.005)
        assert decoder.nearest_direction is not None
        angle = math.acos(min(1.0, float(decoder.nearest_direction @ direction)))
        assert angle < ANGLE_TOLERANCE
        assert decoder.nearest_offset is not None
        np.testing.assert_allclose(decoder.nearest_offset, direction * clearance, atol=0.006)


def test_nothing_in_range_reads_as_infinite_clearance_and_no_offset() -> None:
    for clearance in (math.inf, 20.0):
        decoder = decode(
            [encode_nearest(sender(), [20.0, 0, 0], clearance, time_usec=0, max_range=15.0)]
        )

        assert decoder.nearest_clearance == math.inf
        np.testing.assert_array_equal(decoder.nearest_offset, np.zeros(3))
        np.testing.assert_array_equal(decoder.nearest_direction, np.zeros(3))


def test_an_overlap_reads_as_zero_clearance_toward_the_object() -> None:
    # Readings give a negative clearance's offset pointing away from the object.
    decoder = decode([encode_nearest(sender(), [0.1, 0, 0], -0.1, time_usec=0)])

    assert decoder.nearest_clearance == 0.0
    assert decoder.nearest_direction is not None
    np.testing.assert_allclose(decoder.nearest_direction, [-1.0, 0, 0], atol=1e-6)


def test_the_direction_is_body_frd_and_turned_by_the_latest_attitude() -> None:
    rpy = (0.1, -0.2, 2.5)
    direction = np.array([0.6, 0.0, 0.8])
    attitude = sender().attitude_encode(0, *rpy, 0.0, 0.0, 0.0)

    decoder = decode(
        [attitude, encode_nearest(sender(), direction * 3, 3.0, time_usec=0, body_rpy=rpy)]
    )
    level = decode([encode_nearest(sender(), direction * 3, 3.0, time_usec=0, body_rpy=rpy)])

    assert decoder.nearest_direction is not None
    np.testing.assert_allclose(decoder.nearest_direction, direction, atol=1e-6)
    assert level.nearest_direction is not None
    assert not np.allclose(level.nearest_direction, direction, atol=1e-2)


def test_the_simulated_body_facing_north_sends_its_x_axis_north() -> None:
    (msg,) = over_the_wire([encode_nearest(sender(), [0, 2.0, 0], 2.0, time_usec=5_000)])

    assert msg.get_type() == "DISTANCE_SENSOR"
    assert msg.orientation == mavlink.MAV_SENSOR_ROTATION_CUSTOM
    assert msg.current_distance == 200
    assert msg.time_boot_ms == 5
    np.testing.assert_allclose(msg.quaternion, [1.0, 0, 0, 0], atol=1e-7)


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"orientation": 0}, "ranging_orientation"),
        ({"quaternion": [0.5, 0.5, 0.0, 0.0]}, "ranging_quaternion"),
        ({"min_distance": 2000}, "ranging_limits"),
        ({"min_distance": 50, "current_distance": 10}, "ranging_distance"),
    ],
)
def test_a_malformed_ranging_report_is_rejected_and_counted(
    fields: dict[str, Any], reason: str
) -> None:
    values: dict[str, Any] = {
        "time_boot_ms": 0,
        "min_distance": 0,
        "max_distance": 1500,
        "current_distance": 300,
        "type": mavlink.MAV_DISTANCE_SENSOR_LASER,
        "id": payload.NEAREST_SENSOR_ID,
        "orientation": mavlink.MAV_SENSOR_ROTATION_CUSTOM,
        "covariance": 255,
        "quaternion": [1.0, 0.0, 0.0, 0.0],
    } | fields

    decoder = decode([sender().distance_sensor_encode(**values)])

    assert decoder.errors == {reason: 1}
    assert decoder.nearest_clearance is None


def test_other_rangefinders_are_ignored() -> None:
    downward = sender().distance_sensor_encode(0, 10, 4000, 1200, 0, 1, 25, 255)

    decoder = decode([downward])

    assert decoder.ignored == 1
    assert decoder.rejected == 0
    assert decoder.nearest_clearance is None


def test_encoding_rejects_nan_and_an_unsendable_range() -> None:
    with pytest.raises(PayloadError, match="must not be NaN"):
        encode_nearest(sender(), [1.0, 0, 0], math.nan, time_usec=0)
    with pytest.raises(PayloadError, match="max_range"):
        encode_nearest(sender(), [1.0, 0, 0], 1.0, time_usec=0, max_range=700.0)


# Neighbours.


def test_neighbour_positions_arrive_within_a_centimetre() -> None:
    positions = np.random.default_rng(3).uniform([-400, -400, 0], [400, 400, 120], size=(9, 3))
    ids = np.arange(2, 11)

    decoder = decode(encode_neighbours(sender(), positions, ids, FRAME))

    np.testing.assert_array_equal(decoder.neighbour_ids, ids)
    np.testing.assert_allclose(decoder.neighbours, positions, atol=0.01)


def test_neighbour_velocities_arrive_within_a_centimetre_per_second() -> None:
    rng = np.random.default_rng(4)
    positions = rng.uniform(-50, 50, size=(5, 3))
    velocities = rng.uniform(-3, 3, size=(5, 3))
    velocities[0] = 0.0  # a hovering neighbour: heading 0, still valid

    decoder = decode(encode_neighbours(sender(), positions, np.arange(1, 6), FRAME, velocities))

    np.testing.assert_allclose(decoder.neighbour_velocities, velocities, atol=0.01)
    # Without velocities (the simulator's reports), they read as zero: not moving.
    plain = decode(encode_neighbours(sender(), positions, np.arange(1, 6), FRAME))
    np.testing.assert_array_equal(plain.neighbour_velocities, np.zeros((5, 3)))
    with pytest.raises(PayloadError, match="velocities_enu"):
        encode_neighbours(sender(), positions, np.arange(1, 6), FRAME, velocities[:2])


def test_the_geodetic_frame_round_trips_exactly_and_crosses_the_antimeridian() -> None:
    frame = GeodeticFrame(lat=-12.0, lon=179.9999, alt=5.0)
    enu = np.array([[30.0, -20.0, 7.0], [0.0, 0.0, 0.0]])

    lla = frame.to_geodetic(enu)

    assert -180.0 <= lla[0, 1] < -179.99  # wrapped onto the other side
    np.testing.assert_allclose(frame.to_enu(lla), enu, atol=1e-6)


def test_a_neighbour_without_a_valid_position_is_forgotten() -> None:
    joined = encode_neighbours(sender(), [[1.0, 2, 3], [4.0, 5, 6]], [1, 2], FRAME)
    gone = sender().adsb_vehicle_encode(1, 0, 0, 1, 0, 0, 0, 0, b"UAV1", 14, 0, 0, 0)

    decoder = decode([*joined, gone])

    np.testing.assert_array_equal(decoder.neighbour_ids, [2])
    np.testing.assert_allclose(decoder.neighbours, [[4.0, 5, 6]], atol=0.01)


@pytest.mark.parametrize(
    ("lat", "altitude_type", "reason"),
    [(950_000_000, 1, "neighbour_coords"), (363_725_000, 0, "neighbour_altitude")],
)
def test_a_malformed_neighbour_report_is_rejected_and_counted(
    lat: int, altitude_type: int, reason: str
) -> None:
    msg = sender().adsb_vehicle_encode(
        3, lat, 1_273_620_000, altitude_type, 60_000, 0, 0, 0, b"UAV3", 14, 0, 3, 0
    )

    decoder = decode([msg])

    assert decoder.errors == {reason: 1}
    assert decoder.neighbours.shape == (0, 3)


@pytest.mark.parametrize("ids", [[1, 1], [-1, 2], [1, 2**24], [1.0, 2.0]])
def test_encoding_rejects_ids_an_icao_address_cannot_hold(ids: list[Any]) -> None:
    with pytest.raises(PayloadError, match="neighbour_ids"):
        encode_neighbours(sender(), np.zeros((2, 3)), ids, FRAME)


# The whole payload.


def test_a_simulated_step_round_trips_into_the_values_the_swarm_read() -> None:
    mission = load_mission("paper_gas_search", overrides={"sensors.noise_variance": 0.3})
    swarm = Swarm(mission, np.random.default_rng(4))
    swarm.reset()
    r = swarm.step(np.tile([1.0, 0.5, 0.0], (mission.swarm.n_uavs, 1)))
    origin = mission.area.origin
    frame = GeodeticFrame(lat=origin.lat, lon=origin.lon, alt=origin.alt)
    me, others = 0, np.arange(1, mission.swarm.n_uavs)

    messages = encode_payload(
        sender(system_id=me + 1),
        time_usec=1_000_000,
        gas=r.gas[me],
        nearest_offset=r.nearest_offset[me],
        nearest_clearance=float(r.nearest_clearance[me]),
        neighbours_enu=r.positions[others],
        neighbour_ids=others + 1,
        frame=frame,
    )
    decoder = PayloadDecoder(frame, system_id=me + 1, expected_k=r.gas.shape[1])
    for msg in over_the_wire(messages, sender(system_id=me + 1)):
        decoder.handle(msg)

    assert decoder.rejected == 0
    assert 0 < r.nearest_clearance[me] < math.inf
    np.testing.assert_array_equal(decoder.gas, r.gas[me].astype(np.float32))
    assert decoder.nearest_clearance == pytest.approx(r.nearest_clearance[me], abs=0.005)
    assert decoder.nearest_offset is not None
    np.testing.assert_allclose(decoder.nearest_offset, r.nearest_offset[me], atol=0.006)
    np.testing.assert_allclose(decoder.neighbours, r.positions[others], atol=0.01)


def test_messages_of_another_system_and_other_kinds_are_ignored() -> None:
    foreign = encode_gas(sender(system_id=9), np.ones(12), time_usec=0)
    heartbeat = sender().heartbeat_encode(2, 3, 0, 0, 0)
    decoder = PayloadDecoder(FRAME, system_id=7)

    for msg in [*over_the_wire(foreign, sender(system_id=9)), *over_the_wire([heartbeat])]:
        assert decoder.handle(msg) is False

    assert decoder.ignored == 3
    assert decoder.gas is None


def test_decoded_values_are_read_only_numpy_arrays() -> None:
    decoder = decode(
        [
            *encode_gas(sender(), np.ones(12), time_usec=0),
            encode_nearest(sender(), [1.0, 0, 0], 1.0, time_usec=0),
            *encode_neighbours(sender(), [[1.0, 2, 3]], [4], FRAME),
        ]
    )

    for value in (decoder.gas, decoder.nearest_offset, decoder.neighbours):
        assert isinstance(value, np.ndarray)
        assert not value.flags.writeable
    assert isinstance(decoder.nearest_clearance, float)


def test_all_lists_the_public_names() -> None:
    defined_here = {
        name
        for name, value in vars(payload).items()
        if not name.startswith("_")
        and callable(value)
        and getattr(value, "__module__", None) == payload.__name__
    }

    assert defined_here <= set(payload.__all__)
    assert all(hasattr(payload, name) for name in payload.__all__)
