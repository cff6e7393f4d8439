"""The payload's MAVLink contract: gas readings, the nearest object, swarm neighbours, and
the gas detections the companions of a swarm share.

Standard common-dialect messages only (docs/payload.md is the contract for driver authors):

- ``DEBUG_FLOAT_ARRAY`` "GAS" (array_id 1): the k gas readings, NaN-padded to 58 floats.
- ``NAMED_VALUE_FLOAT`` "GAS_MEAN": their mean, for ground stations and logs.
- ``DEBUG_FLOAT_ARRAY`` "GAS_OFS_E", "GAS_OFS_N", "GAS_OFS_U" (array_id 2, 3, 4): the sensor
  layout, one axis each, sent at a low rate.
- ``DISTANCE_SENSOR`` id 0, orientation ``MAV_SENSOR_ROTATION_CUSTOM``: clearance to the
  nearest object (cm) and its 3D direction (the ``quaternion`` field, body FRD).
- ``ADSB_VEHICLE``, one per neighbour: its WGS-84 position, ``ICAO_address`` = its id.
- ``DEBUG_FLOAT_ARRAY`` "GAS_HIT" (array_id 5): a UAV's latest gas detection (where, how
  strong, how old), sent by its companion to the others; the sender is the header's
  system id.
- ``DEBUG_FLOAT_ARRAY`` "GAS_READ" (array_id 6): a UAV's latest readings, hits and misses
  (where, the mean reading, how old, numbered), for the others' copies of a shared belief
  (``learning.guided_belief: shared``); each reading is sent in several messages, so one
  lost datagram loses none.

``encode_*`` build message objects from plain numpy values; ``PayloadDecoder`` takes parsed
messages one by one and exposes typed numpy values, so nothing above it sees pymavlink.

Errors: ``PayloadError`` (a ``ValueError``) when values cannot be encoded, naming the
field; ``MalformedPayload`` (also a ``ValueError``) from a strict decoder; a lenient decoder
counts each rejected message under its reason in ``PayloadDecoder.errors`` instead.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink

from swarm_common.arrays import FloatArray, IntArray, points_array
from swarm_common.geodesy import GeodeticFrame

__all__ = [
    "DEBUG_ARRAY_LENGTH",
    "DEFAULT_MAX_RANGE",
    "DETECTION_ARRAY_ID",
    "DETECTION_FIELDS",
    "DETECTION_NAME",
    "GAS_ARRAY_ID",
    "GAS_MEAN_NAME",
    "GAS_NAME",
    "LAYOUT_ARRAYS",
    "MAX_SENSORS",
    "MIN_SENSORS",
    "NEAREST_SENSOR_ID",
    "READINGS_ARRAY_ID",
    "READINGS_NAME",
    "READINGS_PER_MESSAGE",
    "Detection",
    "MalformedPayload",
    "PayloadDecoder",
    "PayloadError",
    "Reading",
    "encode_detection",
    "encode_gas",
    "encode_layout",
    "encode_nearest",
    "encode_neighbours",
    "encode_payload",
    "encode_readings",
]

DEBUG_ARRAY_LENGTH = 58
"""Floats in one DEBUG_FLOAT_ARRAY."""
MIN_SENSORS = 4
"""Fewest gas sensors: the sensed gradient needs a layout that spans three dimensions."""
MAX_SENSORS = DEBUG_ARRAY_LENGTH
"""Most gas sensors: one reading per float of one DEBUG_FLOAT_ARRAY."""
GAS_NAME = "GAS"
GAS_ARRAY_ID = 1
GAS_MEAN_NAME = "GAS_MEAN"
LAYOUT_ARRAYS = {"GAS_OFS_E": 2, "GAS_OFS_N": 3, "GAS_OFS_U": 4}
"""DEBUG_FLOAT_ARRAY name -> array_id of the layout's east, north and up offsets."""
DETECTION_NAME = "GAS_HIT"
DETECTION_ARRAY_ID = 5
DETECTION_FIELDS = 5
"""Floats of a GAS_HIT before its NaN padding: east, north, up, level, age_s."""
READINGS_NAME = "GAS_READ"
READINGS_ARRAY_ID = 6
READINGS_PER_MESSAGE = 8
"""Readings one GAS_READ carries: 2 header floats (epoch, count), then 6 per reading."""
READING_FIELDS = 6
"""Floats of one reading in a GAS_READ: seq, east, north, up, level, age_s."""
_READINGS_KEPT = 4096
"""GAS_READ readings a decoder holds between two ``take_readings``."""
_EXACT_INT = 1 << 24
"""Whole numbers below this are exact in float32 (a GAS_READ's epoch and seq)."""
NEAREST_SENSOR_ID = 0
"""DISTANCE_SENSOR.id of the nearest-object report (other ids are other rangefinders)."""
DEFAULT_MAX_RANGE = 650.0
"""Ranging limit reported by the simulation, metres (650 m: far beyond any mission area)."""

_UINT8_MAX = 0xFF
_UINT16_MAX = 0xFFFF
_ICAO_MAX = 0xFFFFFF
_ADSB_VALID = mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
_ADSB_VELOCITY = mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY


class PayloadError(ValueError):
    """Values that the payload contract cannot carry; the message names the field."""


class MalformedPayload(ValueError):
    """A received payload message breaks the contract (raised only by a strict decoder)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        """Short key, as counted in ``PayloadDecoder.errors``."""


@dataclass(frozen=True)
class Detection:
    """A gas detection another UAV shared (``DEBUG_FLOAT_ARRAY`` "GAS_HIT")."""

    system_id: int
    """Who detected it: the MAVLink header's system id of the sender."""
    position_enu: FloatArray
    """(3,) where, metres in the mission's ENU frame (every companion of a swarm shares it)."""
    level: float
    """How strong: the mean reading of the detection, the mission's concentration units."""
    age_s: float
    """Seconds from the detection to when it was sent."""
    time_usec: int
    """The sender's ``time_usec`` (its own clock)."""
    received: float
    """The decoder's clock (``time.monotonic()`` unless given) when it arrived."""

    def age_at(self, now: float) -> float:
        """Seconds since the detection at ``now`` (the decoder's clock): the age it was
        sent with plus the time since it arrived."""
        return self.age_s + (now - self.received)


@dataclass(frozen=True)
class Reading:
    """One gas reading another UAV shared (``DEBUG_FLOAT_ARRAY`` "GAS_READ"): a hit or a
    miss, for a shared belief or the likelihood test on the swarm's readings."""

    system_id: int
    """Who read it: the MAVLink header's system id of the sender."""
    epoch: int
    """The sender's search: a number it draws anew for each search (a restart, an episode)."""
    seq: int
    """The reading's number within its search, from 0: (system_id, epoch, seq) is unique."""
    position_enu: FloatArray
    """(3,) where, metres in the mission's ENU frame."""
    level: float
    """The mean of the k readings, the mission's concentration units."""
    age_s: float
    """Seconds from the reading to when it was sent."""
    received: float
    """The decoder's clock (``time.monotonic()`` unless given) when it arrived."""

    def age_at(self, now: float) -> float:
        """Seconds since the reading at ``now`` (the decoder's clock)."""
        return self.age_s + (now - self.received)


def _body_to_ned(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Rotation matrix taking body FRD vectors to local NED (ZYX Euler angles, radians)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _enu_to_ned(v: FloatArray) -> FloatArray:
    return np.array([v[1], v[0], -v[2]])


def _direction_quaternion(d_frd: FloatArray) -> list[float]:
    """(w, x, y, z) of the shortest rotation taking body x onto the unit vector ``d_frd``."""
    if d_frd[0] < -1.0 + 1e-9:
        return [0.0, 0.0, 0.0, 1.0]  # straight back: half a turn about body z
    q = np.array([1.0 + d_frd[0], 0.0, -d_frd[2], d_frd[1]])
    return [float(x) for x in q / np.linalg.norm(q)]


def _quaternion_x_axis(q: FloatArray) -> FloatArray:
    """Body x rotated by the unit quaternion (w, x, y, z): the first column of its matrix."""
    w, x, y, z = q
    return np.array([1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)])


def _vector(value: npt.ArrayLike, size: int, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise PayloadError(f"{name}: expected shape ({size},), got {arr.shape}")
    return arr


def encode_gas(mav: Any, gas: npt.ArrayLike, time_usec: int) -> list[Any]:
    """DEBUG_FLOAT_ARRAY "GAS" with the (k,) readings (NaN after them) and their mean.

    ``mav`` is a pymavlink ``MAVLink`` instance; readings must be finite as float32 and
    4 <= k <= 58.
    """
    readings = np.asarray(gas, dtype=np.float64)
    if readings.ndim != 1:
        raise PayloadError(f"gas: expected shape (k,), got {readings.shape}")
    k = readings.shape[0]
    if not MIN_SENSORS <= k <= MAX_SENSORS:
        raise PayloadError(
            f"gas: DEBUG_FLOAT_ARRAY carries {MIN_SENSORS} to {MAX_SENSORS} readings, got {k}"
        )
    with np.errstate(over="ignore"):  # overflow becomes inf, rejected just below
        wire = readings.astype(np.float32)
    if not np.all(np.isfinite(wire)):
        raise PayloadError("gas: readings must be finite as float32")
    data = np.full(DEBUG_ARRAY_LENGTH, np.nan, dtype=np.float32)
    data[:k] = wire
    return [
        mav.debug_float_array_encode(
            time_usec, GAS_NAME.encode(), GAS_ARRAY_ID, [float(x) for x in data]
        ),
        mav.named_value_float_encode(
            _time_boot_ms(time_usec), GAS_MEAN_NAME.encode(), float(readings.mean())
        ),
    ]


def encode_layout(mav: Any, offsets: npt.ArrayLike, time_usec: int) -> list[Any]:
    """Three DEBUG_FLOAT_ARRAY "GAS_OFS_E/N/U": the (k, 3) sensor offsets, ENU metres.

    All three carry the same ``time_usec``, which ties them into one layout.
    """
    offs = np.asarray(offsets, dtype=np.float64)
    if offs.ndim != 2 or offs.shape[1] != 3 or not MIN_SENSORS <= offs.shape[0] <= MAX_SENSORS:
        raise PayloadError(
            f"offsets: expected shape (k, 3) with {MIN_SENSORS} <= k <= {MAX_SENSORS}, "
            f"got {offs.shape}"
        )
    with np.errstate(over="ignore"):
        wire = offs.astype(np.float32)
    if not np.all(np.isfinite(wire)):
        raise PayloadError("offsets: must be finite as float32")
    messages = []
    for axis, (name, array_id) in enumerate(LAYOUT_ARRAYS.items()):
        data = np.full(DEBUG_ARRAY_LENGTH, np.nan, dtype=np.float32)
        data[: wire.shape[0]] = wire[:, axis]
        messages.append(
            mav.debug_float_array_encode(
                time_usec, name.encode(), array_id, [float(x) for x in data]
            )
        )
    return messages


def encode_nearest(
    mav: Any,
    nearest_offset: npt.ArrayLike,
    nearest_clearance: float,
    time_usec: int,
    *,
    max_range: float = DEFAULT_MAX_RANGE,
    body_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Any:
    """DISTANCE_SENSOR id 0: clearance (cm) to the nearest object and its direction.

    ``nearest_offset`` (3,) ENU and ``nearest_clearance`` follow ``Readings``: the offset
    points to the object, or away from it when the clearance is negative (overlap, sent
    as 0 cm toward the object); inf or >= ``max_range`` is "nothing in range". The
    direction goes in ``quaternion`` in body FRD, for a body at ``body_rpy`` (roll, pitch,
    yaw, radians, as ATTITUDE; the simulated vehicle is level and faces north).
    """
    offset = _vector(nearest_offset, 3, "nearest_offset")
    clearance = float(nearest_clearance)
    if math.isnan(clearance) or not np.all(np.isfinite(offset)):
        raise PayloadError("nearest_offset, nearest_clearance: must not be NaN")
    max_cm = round(max_range * 100.0)
    if not 1 <= max_cm < _UINT16_MAX:
        raise PayloadError(f"max_range: expected 0.01 to 655.34 m, got {max_range}")
    quaternion = [0.0, 0.0, 0.0, 0.0]
    if clearance >= max_range:
        distance_cm = max_cm + 1
    else:
        distance_cm = max(0, round(clearance * 100.0))
        length = float(np.linalg.norm(offset))
        if length > 1e-9:
            toward_enu = offset / length * (-1.0 if clearance < 0 else 1.0)
            toward_frd = _body_to_ned(*body_rpy).T @ _enu_to_ned(toward_enu)
            quaternion = _direction_quaternion(toward_frd)
    return mav.distance_sensor_encode(
        _time_boot_ms(time_usec),
        0,
        max_cm,
        distance_cm,
        mavlink.MAV_DISTANCE_SENSOR_UNKNOWN,
        NEAREST_SENSOR_ID,
        mavlink.MAV_SENSOR_ROTATION_CUSTOM,
        _UINT8_MAX,  # covariance unknown
        quaternion=quaternion,
    )


def encode_neighbours(
    mav: Any,
    neighbours_enu: npt.ArrayLike,
    neighbour_ids: npt.ArrayLike,
    frame: GeodeticFrame,
    velocities_enu: npt.ArrayLike | None = None,
) -> list[Any]:
    """One ADSB_VEHICLE per neighbour: (m, 3) ENU positions, (m,) ids 0..2^24-1, and
    optionally (m, 3) ENU velocities (m/s; heading and speeds, flagged valid)."""
    pos = points_array(neighbours_enu, 3, "neighbours_enu")
    vel = None if velocities_enu is None else points_array(velocities_enu, 3, "velocities_enu")
    if vel is not None and (vel.shape != pos.shape or not np.all(np.isfinite(vel))):
        raise PayloadError(f"velocities_enu: expected {pos.shape} finite values, got {vel.shape}")
    ids = np.asarray(neighbour_ids)
    if ids.shape != (pos.shape[0],) or (ids.size and ids.dtype.kind not in "iu"):
        raise PayloadError(
            f"neighbour_ids: expected {pos.shape[0]} integers, got shape {ids.shape} of {ids.dtype}"
        )
    if ids.size and (ids.min() < 0 or ids.max() > _ICAO_MAX or np.unique(ids).size != ids.size):
        raise PayloadError("neighbour_ids: must be unique and in 0..16777215 (ICAO_address)")
    if not np.all(np.isfinite(pos)):
        raise PayloadError("neighbours_enu: must be finite")
    lla = frame.to_geodetic(pos)
    messages = []
    for i, (ident, (lat, lon, alt)) in enumerate(zip(ids.tolist(), lla, strict=True)):
        heading = hor = ver = 0
        flags = _ADSB_VALID
        if vel is not None:
            ve, vn, vu = (float(v) for v in vel[i])
            heading = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
            hor = min(round(math.hypot(ve, vn) * 100.0), 0xFFFF)
            ver = max(-0x8000, min(round(vu * 100.0), 0x7FFF))
            flags |= _ADSB_VELOCITY
        messages.append(
            mav.adsb_vehicle_encode(
                int(ident),
                round(lat * 1e7),
                round(lon * 1e7),
                mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
                round(alt * 1000.0),
                heading,
                hor,
                ver,
                f"UAV{ident}"[:8].encode(),
                mavlink.ADSB_EMITTER_TYPE_UAV,
                0,
                flags,
                0,
            )
        )
    return messages


def encode_detection(
    mav: Any, position_enu: npt.ArrayLike, level: float, age_s: float, time_usec: int = 0
) -> Any:
    """DEBUG_FLOAT_ARRAY "GAS_HIT": one gas detection, to share with the other companions.

    ``position_enu`` (3,) where it was detected, mission ENU metres; ``level`` its mean
    reading; ``age_s`` seconds since it, now (>= 0); ``time_usec`` the sender's clock.
    All finite as float32, else ``PayloadError`` naming the field."""
    pos = _vector(position_enu, 3, "position_enu")
    values = np.array([*pos, float(level), float(age_s)])
    with np.errstate(over="ignore"):
        wire = values.astype(np.float32)
    for name, ok in (
        ("position_enu", np.all(np.isfinite(wire[:3]))),
        ("level", np.isfinite(wire[3])),
        ("age_s", np.isfinite(wire[4]) and wire[4] >= 0),
    ):
        if not ok:
            raise PayloadError(f"{name}: must be finite as float32 (age_s >= 0), got {values}")
    data = np.full(DEBUG_ARRAY_LENGTH, np.nan, dtype=np.float32)
    data[:DETECTION_FIELDS] = wire
    return mav.debug_float_array_encode(
        int(time_usec), DETECTION_NAME.encode(), DETECTION_ARRAY_ID, [float(x) for x in data]
    )


def encode_readings(
    mav: Any,
    epoch: int,
    readings: Sequence[tuple[int, npt.ArrayLike, float, float]],
    time_usec: int = 0,
) -> Any:
    """DEBUG_FLOAT_ARRAY "GAS_READ": up to ``READINGS_PER_MESSAGE`` of a UAV's readings, each
    (seq, (3,) ENU position, mean level, age_s >= 0), of its search ``epoch``.

    ``epoch`` and every seq are whole numbers in [0, 2**24) (exact as float32); everything
    finite as float32, else ``PayloadError`` naming the field."""
    if not 1 <= len(readings) <= READINGS_PER_MESSAGE:
        raise PayloadError(
            f"readings: 1 to {READINGS_PER_MESSAGE} per message, got {len(readings)}"
        )
    if not (isinstance(epoch, (int, np.integer)) and 0 <= epoch < _EXACT_INT):
        raise PayloadError(f"epoch: a whole number in [0, 2**24), got {epoch!r}")
    data = np.full(DEBUG_ARRAY_LENGTH, np.nan, dtype=np.float32)
    data[:2] = (epoch, len(readings))
    for j, (seq, position, level, age_s) in enumerate(readings):
        if not (isinstance(seq, (int, np.integer)) and 0 <= seq < _EXACT_INT):
            raise PayloadError(f"seq: a whole number in [0, 2**24), got {seq!r}")
        pos = _vector(position, 3, "position_enu")
        with np.errstate(over="ignore"):
            wire = np.array([seq, *pos, float(level), float(age_s)]).astype(np.float32)
        if not np.all(np.isfinite(wire)) or wire[5] < 0:
            raise PayloadError(
                f"reading {seq}: position_enu, level and age_s must be finite as float32 "
                f"(age_s >= 0), got {wire[1:]}"
            )
        start = 2 + j * READING_FIELDS
        data[start : start + READING_FIELDS] = wire
    return mav.debug_float_array_encode(
        int(time_usec), READINGS_NAME.encode(), READINGS_ARRAY_ID, [float(x) for x in data]
    )


def encode_payload(
    mav: Any,
    *,
    time_usec: int,
    gas: npt.ArrayLike,
    nearest_offset: npt.ArrayLike,
    nearest_clearance: float,
    neighbours_enu: npt.ArrayLike,
    neighbour_ids: npt.ArrayLike,
    frame: GeodeticFrame,
    max_range: float = DEFAULT_MAX_RANGE,
    body_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> list[Any]:
    """All per-step payload messages of one vehicle (the layout goes separately)."""
    return [
        *encode_gas(mav, gas, time_usec),
        encode_nearest(
            mav,
            nearest_offset,
            nearest_clearance,
            time_usec,
            max_range=max_range,
            body_rpy=body_rpy,
        ),
        *encode_neighbours(mav, neighbours_enu, neighbour_ids, frame),
    ]


def _time_boot_ms(time_usec: int) -> int:
    if time_usec < 0:
        raise PayloadError(f"time_usec: must be >= 0, got {time_usec}")
    return (int(time_usec) // 1000) & 0xFFFFFFFF


def _frozen(arr: npt.NDArray[Any]) -> npt.NDArray[Any]:
    arr.setflags(write=False)
    return arr


class PayloadDecoder:
    """The latest payload values of one vehicle, from parsed MAVLink messages.

    Feed every received message to ``handle``; messages that are not payload messages (or
    come from another system than ``system_id``) are ignored. A payload message that breaks
    the contract leaves the values as they were and is counted in ``errors`` under its
    reason (or raises ``MalformedPayload`` when ``strict``).
    """

    def __init__(
        self,
        frame: GeodeticFrame,
        *,
        system_id: int | None = None,
        expected_k: int | None = None,
        strict: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``clock``: when a message is taken, for the detections' arrival times."""
        self.frame = frame
        self.clock = clock
        self.system_id = system_id
        self.expected_k = expected_k
        self.strict = strict
        self.errors: Counter[str] = Counter()
        """Rejected messages per reason."""
        self.ignored = 0
        """Messages that were not this vehicle's payload."""
        self.last_error: str | None = None
        self._gas: FloatArray | None = None
        self._gas_time_usec: int | None = None
        self._gas_mean: float | None = None
        self._layout: FloatArray | None = None
        self._layout_parts: dict[int, tuple[int, FloatArray]] = {}
        self._clearance: float | None = None
        self._direction: FloatArray | None = None
        self._body_to_ned = np.eye(3)
        self._neighbours: dict[int, FloatArray] = {}
        self._neighbour_vel: dict[int, FloatArray] = {}
        self._detections: dict[int, Detection] = {}
        # Bounded: a decoder nobody drains (or a flood) keeps only the latest.
        self._readings: deque[Reading] = deque(maxlen=_READINGS_KEPT)
        self._source = 0
        """The sender of the message being handled."""

    # The typed values.

    @property
    def gas(self) -> FloatArray | None:
        """(k,) latest gas readings, or None before the first."""
        return self._gas

    @property
    def gas_time_usec(self) -> int | None:
        """time_usec of the latest gas readings."""
        return self._gas_time_usec

    @property
    def gas_mean(self) -> float | None:
        """Latest GAS_MEAN value."""
        return self._gas_mean

    @property
    def sensor_offsets(self) -> FloatArray | None:
        """(k, 3) sensor offsets, ENU metres, once a whole layout has arrived."""
        return self._layout

    @property
    def nearest_clearance(self) -> float | None:
        """Metres to the nearest object's surface (>= 0; inf: none in range); None before."""
        return self._clearance

    @property
    def nearest_direction(self) -> FloatArray | None:
        """(3,) ENU unit vector to the nearest object; zeros when none or unknown."""
        return self._direction

    @property
    def nearest_offset(self) -> FloatArray | None:
        """(3,) ENU direction times clearance, as ``Readings.nearest_offset``."""
        if self._direction is None or self._clearance is None:
            return None
        if not math.isfinite(self._clearance):
            return _frozen(np.zeros(3))
        return _frozen(self._direction * self._clearance)

    @property
    def neighbour_ids(self) -> IntArray:
        """(m,) ids of the neighbours heard, ascending."""
        return _frozen(np.array(sorted(self._neighbours), dtype=np.intp))

    @property
    def neighbours(self) -> FloatArray:
        """(m, 3) ENU positions of the neighbours, in ``neighbour_ids`` order."""
        rows = [self._neighbours[i] for i in sorted(self._neighbours)]
        return _frozen(np.array(rows, dtype=np.float64).reshape(-1, 3))

    @property
    def neighbour_velocities(self) -> FloatArray:
        """(m, 3) ENU velocities of the neighbours (m/s), in ``neighbour_ids`` order; zeros
        for a neighbour whose reports carry no valid velocity."""
        rows = [self._neighbour_vel.get(i, np.zeros(3)) for i in sorted(self._neighbours)]
        return _frozen(np.array(rows, dtype=np.float64).reshape(-1, 3))

    @property
    def detections(self) -> dict[int, Detection]:
        """The latest gas detection heard from each system id (GAS_HIT), by system id."""
        return dict(self._detections)

    def take_readings(self) -> list[Reading]:
        """The readings (GAS_READ) taken since the last call, in arrival order: each as
        often as it came (a reading travels in several messages; the receiver drops the
        copies by (system_id, epoch, seq))."""
        taken = list(self._readings)
        self._readings.clear()
        return taken

    @property
    def rejected(self) -> int:
        """Total messages rejected as malformed."""
        return sum(self.errors.values())

    # Input.

    def handle(self, msg: Any) -> bool:
        """Take one parsed pymavlink message; True if it updated a payload value."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return self._reject("bad_data", "unparseable bytes")
        if kind not in self._HANDLERS:  # not the payload's: no need to look inside
            return self.handle_fields(kind, msg.get_srcSystem(), {})
        return self.handle_fields(kind, msg.get_srcSystem(), msg.to_dict())

    def handle_fields(self, kind: str, src: int, fields: Mapping[str, Any]) -> bool:
        """Take one message as its name, sender and fields by their MAVLink names (from
        pymavlink's ``to_dict`` or MAVSDK's MavlinkDirect JSON); True if it updated a
        payload value."""
        if self.system_id is not None and src != self.system_id:
            self.ignored += 1
            return False
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return self._ignore()
        self._source = int(src)
        try:
            return handler(self, fields)
        except KeyError as missing:
            return self._reject("missing_field", f"{kind} without {missing}")

    def _reject(self, reason: str, detail: str) -> bool:
        self.errors[reason] += 1
        self.last_error = f"{reason}: {detail}"
        if self.strict:
            raise MalformedPayload(reason, detail)
        return False

    def _ignore(self) -> bool:
        self.ignored += 1
        return False

    def _array(self, m: Mapping[str, Any], what: str, want_k: int | None) -> FloatArray | str:
        """The k values before the NaN padding, or the reason the array is malformed."""
        data = np.asarray(m["data"], dtype=np.float32)
        if data.shape != (DEBUG_ARRAY_LENGTH,):
            return f"{what}: expected {DEBUG_ARRAY_LENGTH} floats, got {data.shape}"
        padding = np.isnan(data)
        k = int(np.argmax(padding)) if padding.any() else DEBUG_ARRAY_LENGTH
        if not padding[k:].all():
            return f"{what}: NaN at index {k} before more values"
        if not np.all(np.isfinite(data[:k])):
            return f"{what}: infinite value"
        if k < MIN_SENSORS:
            return f"{what}: {k} values, need at least {MIN_SENSORS}"
        if want_k is not None and k != want_k:
            return f"{what}: {k} values, expected {want_k}"
        return data[:k].astype(np.float64)

    def _on_debug_float_array(self, m: Mapping[str, Any]) -> bool:
        name = m["name"]
        if name == GAS_NAME:
            if m["array_id"] != GAS_ARRAY_ID:
                return self._reject("gas_array_id", f"GAS with array_id {m['array_id']}")
            want_k = self.expected_k if self._layout is None else self._layout.shape[0]
            values = self._array(m, "gas", want_k)
            if isinstance(values, str):
                return self._reject("gas_values", values)
            self._gas = _frozen(values)
            self._gas_time_usec = int(m["time_usec"])
            return True
        if name in LAYOUT_ARRAYS:
            if m["array_id"] != LAYOUT_ARRAYS[name]:
                return self._reject("layout_array_id", f"{name} with array_id {m['array_id']}")
            values = self._array(m, "layout", self.expected_k)
            if isinstance(values, str):
                return self._reject("layout_values", values)
            return self._on_layout_axis(list(LAYOUT_ARRAYS).index(name), m["time_usec"], values)
        if name == DETECTION_NAME:
            return self._on_detection(m)
        if name == READINGS_NAME:
            return self._on_readings(m)
        return self._ignore()

    def _on_readings(self, m: Mapping[str, Any]) -> bool:
        if m["array_id"] != READINGS_ARRAY_ID:
            return self._reject("readings_array_id", f"GAS_READ with array_id {m['array_id']}")
        data = np.asarray(m["data"], dtype=np.float32).astype(np.float64)
        if data.shape != (DEBUG_ARRAY_LENGTH,):
            return self._reject("readings_values", f"GAS_READ of {data.shape} floats")
        epoch, count = data[:2]
        if not (np.isfinite(count) and count == int(count) and 1 <= count <= READINGS_PER_MESSAGE):
            return self._reject("readings_count", f"count {count}")
        end = 2 + int(count) * READING_FIELDS
        if not np.isnan(data[end:]).all():
            return self._reject("readings_values", f"values after {int(count)} readings")
        if not (np.isfinite(epoch) and epoch == int(epoch) and 0 <= epoch < _EXACT_INT):
            return self._reject("readings_epoch", f"epoch {epoch}")
        rows = data[2:end].reshape(int(count), READING_FIELDS)
        if not np.all(np.isfinite(rows)):
            return self._reject("readings_values", "a reading with NaN or infinity")
        seq = rows[:, 0]
        if np.any((seq != np.floor(seq)) | (seq < 0) | (seq >= _EXACT_INT)):
            return self._reject("readings_seq", f"seq {seq.tolist()}")
        if np.any(rows[:, 5] < 0):
            return self._reject("readings_age", f"age_s {rows[:, 5].tolist()}")
        now = self.clock()
        for row in rows:
            self._readings.append(
                Reading(
                    system_id=self._source,
                    epoch=int(epoch),
                    seq=int(row[0]),
                    position_enu=_frozen(row[1:4].copy()),
                    level=float(row[4]),
                    age_s=float(row[5]),
                    received=now,
                )
            )
        return True

    def _on_detection(self, m: Mapping[str, Any]) -> bool:
        if m["array_id"] != DETECTION_ARRAY_ID:
            return self._reject("detection_array_id", f"GAS_HIT with array_id {m['array_id']}")
        data = np.asarray(m["data"], dtype=np.float32)
        if data.shape != (DEBUG_ARRAY_LENGTH,) or not np.isnan(data[DETECTION_FIELDS:]).all():
            return self._reject("detection_values", f"GAS_HIT is {DETECTION_FIELDS} floats")
        east, north, up, level, age = (float(x) for x in data[:DETECTION_FIELDS])
        if not all(math.isfinite(v) for v in (east, north, up)):
            return self._reject("detection_position", f"position {(east, north, up)}")
        if not math.isfinite(level):
            return self._reject("detection_level", f"level {level}")
        if not (math.isfinite(age) and age >= 0):
            return self._reject("detection_age", f"age_s {age}")
        self._detections[self._source] = Detection(
            system_id=self._source,
            position_enu=_frozen(np.array([east, north, up])),
            level=level,
            age_s=age,
            time_usec=int(m["time_usec"]),
            received=self.clock(),
        )
        return True

    def _on_layout_axis(self, axis: int, time_usec: int, values: FloatArray) -> bool:
        if any(t != time_usec for t, _ in self._layout_parts.values()):
            self._layout_parts = {}
        self._layout_parts[axis] = (time_usec, values)
        if len(self._layout_parts) < 3:
            return True
        parts = [self._layout_parts[a][1] for a in range(3)]
        self._layout_parts = {}
        if len({p.size for p in parts}) != 1:
            return self._reject("layout_values", f"axes of {[p.size for p in parts]} values")
        self._layout = _frozen(np.stack(parts, axis=1))
        return True

    def _on_named_value_float(self, m: Mapping[str, Any]) -> bool:
        if m["name"] != GAS_MEAN_NAME:
            return self._ignore()
        if not math.isfinite(m["value"]):
            return self._reject("gas_mean", f"value {m['value']}")
        self._gas_mean = float(m["value"])
        return True

    def _on_attitude(self, m: Mapping[str, Any]) -> bool:
        rpy = (m["roll"], m["pitch"], m["yaw"])
        if not all(math.isfinite(a) for a in rpy):
            return self._reject("attitude", f"roll, pitch, yaw {rpy}")
        self._body_to_ned = _body_to_ned(*rpy)
        return False  # the autopilot's message: it only turns later directions

    def _on_distance_sensor(self, m: Mapping[str, Any]) -> bool:
        if m["id"] != NEAREST_SENSOR_ID:
            return self._ignore()
        if m["orientation"] != mavlink.MAV_SENSOR_ROTATION_CUSTOM:
            return self._reject("ranging_orientation", f"orientation {m['orientation']}")
        if not m["min_distance"] < m["max_distance"]:
            return self._reject(
                "ranging_limits", f"min {m['min_distance']} cm, max {m['max_distance']} cm"
            )
        distance = m["current_distance"]
        if distance > m["max_distance"]:
            self._clearance = math.inf
            self._direction = _frozen(np.zeros(3))
            return True
        if distance < m["min_distance"]:
            return self._reject("ranging_distance", f"{distance} cm below min_distance")
        q = np.asarray(m["quaternion"], dtype=np.float64)
        norm = float(np.linalg.norm(q)) if q.shape == (4,) else math.nan
        if norm == 0.0:
            direction = np.zeros(3)
        elif abs(norm - 1.0) <= 1e-3:
            frd = _quaternion_x_axis(q / norm)
            ned = self._body_to_ned @ frd
            direction = np.array([ned[1], ned[0], -ned[2]])
        else:
            return self._reject("ranging_quaternion", f"|q| = {norm}, expected 1 or 0")
        self._clearance = distance / 100.0
        self._direction = _frozen(direction)
        return True

    def _on_adsb_vehicle(self, m: Mapping[str, Any]) -> bool:
        ident = int(m["ICAO_address"])
        if m["flags"] & _ADSB_VALID != _ADSB_VALID:
            # No valid position: the neighbour is out (crashed, landed, lost); forget it.
            self._neighbour_vel.pop(ident, None)
            return self._neighbours.pop(ident, None) is not None
        if m["altitude_type"] != mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC:
            return self._reject("neighbour_altitude", f"altitude_type {m['altitude_type']}")
        if not (abs(m["lat"]) <= 900_000_000 and abs(m["lon"]) <= 1_800_000_000):
            return self._reject("neighbour_coords", f"lat {m['lat']}, lon {m['lon']} degE7")
        lla = np.array([[m["lat"] * 1e-7, m["lon"] * 1e-7, m["altitude"] * 1e-3]])
        self._neighbours[ident] = self.frame.to_enu(lla)[0]
        if m["flags"] & _ADSB_VELOCITY == _ADSB_VELOCITY:
            heading = math.radians(m["heading"] / 100.0)
            hor = m["hor_velocity"] / 100.0
            self._neighbour_vel[ident] = np.array(
                [hor * math.sin(heading), hor * math.cos(heading), m["ver_velocity"] / 100.0]
            )
        else:
            self._neighbour_vel.pop(ident, None)
        return True

    _HANDLERS: ClassVar[dict[str, Callable[[PayloadDecoder, Mapping[str, Any]], bool]]] = {
        "DEBUG_FLOAT_ARRAY": _on_debug_float_array,
        "NAMED_VALUE_FLOAT": _on_named_value_float,
        "DISTANCE_SENSOR": _on_distance_sensor,
        "ATTITUDE": _on_attitude,
        "ADSB_VEHICLE": _on_adsb_vehicle,
    }
    """The payload's messages (docs/payload.md) and their readers."""
