"""A socketless MAVLink autopilot for one simulated UAV, in a PX4 or ArduCopter flavour.

The autopilot is the adapter between MAVLink and the point-mass world: pymavlink message
objects go in through ``handle``, the vehicle's true state goes in through ``update`` (once
per physics tick), and out come pymavlink messages (replies, events, telemetry) and a
velocity setpoint in ENU for the physics. It never touches a socket, so tests drive it
directly (docs/sim_vehicle.md, issue 3). Times are vehicle-clock seconds, so timeouts and
stream rates scale with the simulator's speedup as SITL's do.

Frames: MAVLink speaks NED (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED, relative
to the vehicle's home, which is its EKF origin); the world is ENU around the mission's
geodetic origin. Geodetic positions come from ``pymap3d``.
"""

from __future__ import annotations

import collections
import enum
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pymap3d  # type: ignore[import-untyped]  # ships no type hints
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.fence import SET_CONFIRMED_AS_REAL32, Geofence
from sim_vehicle.mission_protocol import MISSION_MESSAGES, MissionStore
from swarm_common.arrays import FloatArray

__all__ = [
    "ARDUCOPTER_MODES",
    "DEFAULT_RATES",
    "MODES",
    "PROFILES",
    "PX4_MODES",
    "Autopilot",
    "AutopilotConfig",
    "AutopilotCounters",
    "Behaviour",
    "Flavour",
    "Message",
    "ModeInfo",
    "default_parameters",
    "enu_to_ned",
    "ned_to_enu",
    "px4_custom_mode",
]

Flavour = Literal["px4", "ardupilot"]
Message = Any
"""A pymavlink message object (pymavlink is untyped; nothing past this module sees one)."""

MAV = mavlink
HEARTBEAT_AUTOPILOT = {"px4": MAV.MAV_AUTOPILOT_PX4, "ardupilot": MAV.MAV_AUTOPILOT_ARDUPILOTMEGA}

# HEARTBEAT.base_mode bits.
CUSTOM_MODE_ENABLED = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
SAFETY_ARMED = MAV.MAV_MODE_FLAG_SAFETY_ARMED

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR).
SENSOR_GYRO = 0x1
SENSOR_ACCEL = 0x2
SENSOR_MAG = 0x4
SENSOR_BARO = 0x8
SENSOR_GPS = 0x20
SENSOR_RATE_CONTROL = 0x400
SENSOR_ATTITUDE_CONTROL = 0x800
SENSOR_YAW_POSITION = 0x1000
SENSOR_Z_CONTROL = 0x2000
SENSOR_XY_CONTROL = 0x4000
SENSOR_MOTORS = 0x8000
SENSOR_GEOFENCE = 0x100000
SENSOR_AHRS = 0x200000
SENSOR_BATTERY = 0x2000000
SENSOR_PREARM = 0x10000000
SENSORS_PRESENT = (
    SENSOR_GYRO
    | SENSOR_ACCEL
    | SENSOR_MAG
    | SENSOR_BARO
    | SENSOR_GPS
    | SENSOR_RATE_CONTROL
    | SENSOR_ATTITUDE_CONTROL
    | SENSOR_YAW_POSITION
    | SENSOR_Z_CONTROL
    | SENSOR_XY_CONTROL
    | SENSOR_MOTORS
    | SENSOR_GEOFENCE
    | SENSOR_AHRS
    | SENSOR_BATTERY
    | SENSOR_PREARM
)

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore".
IGNORE_POSITION = 0x7
IGNORE_VELOCITY = 0x38
IGNORE_YAW = 0x400

# PX4 main modes and AUTO sub modes (custom_mode = main << 16 | sub << 24).
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD, PX4_STABILIZED = range(1, 8)
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION = 1, 2, 3, 4
PX4_AUTO_RTL, PX4_AUTO_LAND = 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode for a main mode and (AUTO only) a sub mode."""
    return main << 16 | sub << 24


class Behaviour(enum.Enum):
    """What the vehicle does in a mode; the flavour's mode tables map onto these."""

    HOLD = "hold"
    """Stay where it is (STABILIZE/LOITER/POSHOLD, MANUAL/POSCTL/AUTO.LOITER)."""
    GUIDED = "guided"
    """Fly the client's setpoints (ArduCopter GUIDED, PX4 OFFBOARD)."""
    TAKEOFF = "takeoff"
    """Climb to the takeoff altitude, then hold (PX4 AUTO.TAKEOFF)."""
    RTL = "rtl"
    """Fly home at the current altitude, then land."""
    LAND = "land"
    """Descend where it is; disarm once landed."""


@dataclass(frozen=True)
class ModeInfo:
    """One flight mode of a flavour: its name, HEARTBEAT custom_mode and behaviour."""

    name: str
    custom_mode: int
    behaviour: Behaviour
    armable: bool = True
    needs_position: bool = False
    """The mode flies on a position estimate (ArduCopter's ``requires_GPS``): arming in it
    waits for one, as do its pre-arm checks."""
    pilot: bool = False
    """The pilot's throttle stick sets the climb rate (ArduCopter LOITER, POSHOLD)."""


ARDUCOPTER_MODES = (
    ModeInfo("STABILIZE", 0, Behaviour.HOLD),
    ModeInfo("GUIDED", 4, Behaviour.GUIDED, needs_position=True),
    ModeInfo("LOITER", 5, Behaviour.HOLD, needs_position=True, pilot=True),
    ModeInfo("RTL", 6, Behaviour.RTL, armable=False, needs_position=True),
    ModeInfo("LAND", 9, Behaviour.LAND, armable=False),
    ModeInfo("POSHOLD", 16, Behaviour.HOLD, needs_position=True, pilot=True),
    # MAVSDK 4.1's offboard.stop() asks an ArduCopter for BRAKE (seen on the wire here).
    ModeInfo("BRAKE", 17, Behaviour.HOLD, armable=False, needs_position=True),
)
PX4_MODES = (
    ModeInfo("MANUAL", px4_custom_mode(PX4_MANUAL), Behaviour.HOLD),
    ModeInfo("POSCTL", px4_custom_mode(PX4_POSCTL), Behaviour.HOLD),
    ModeInfo("OFFBOARD", px4_custom_mode(PX4_OFFBOARD), Behaviour.GUIDED),
    ModeInfo("AUTO.TAKEOFF", px4_custom_mode(PX4_AUTO, PX4_AUTO_TAKEOFF), Behaviour.TAKEOFF),
    ModeInfo("AUTO.LOITER", px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER), Behaviour.HOLD),
    ModeInfo("AUTO.RTL", px4_custom_mode(PX4_AUTO, PX4_AUTO_RTL), Behaviour.RTL, armable=False),
    ModeInfo("AUTO.LAND", px4_custom_mode(PX4_AUTO, PX4_AUTO_LAND), Behaviour.LAND, armable=False),
)
MODES: dict[Flavour, dict[str, ModeInfo]] = {
    "ardupilot": {m.name: m for m in ARDUCOPTER_MODES},
    "px4": {m.name: m for m in PX4_MODES},
}
# The mode each behaviour switches to when a command (takeoff, land, RTL) or an event
# (takeoff done, offboard loss) picks it.
_MODE_FOR: dict[Flavour, dict[str, str]] = {
    "ardupilot": {"initial": "STABILIZE", "takeoff": "GUIDED", "hold": "LOITER"}
    | {"land": "LAND", "rtl": "RTL", "guided": "GUIDED"},
    "px4": {"initial": "POSCTL", "takeoff": "AUTO.TAKEOFF", "hold": "AUTO.LOITER"}
    | {"land": "AUTO.LAND", "rtl": "AUTO.RTL", "guided": "OFFBOARD"},
}

INT32 = MAV.MAV_PARAM_TYPE_INT32
INT16 = MAV.MAV_PARAM_TYPE_INT16
INT8 = MAV.MAV_PARAM_TYPE_INT8
REAL32 = MAV.MAV_PARAM_TYPE_REAL32


def default_parameters(flavour: Flavour, system_id: int) -> dict[str, tuple[float, int]]:
    """A realistic parameter set: name -> (default value, MAV_PARAM_TYPE).

    Units are the autopilots' own (ArduCopter speeds in cm/s, PX4's in m/s).
    """
    if flavour == "ardupilot":
        return {
            "MAV_SYSID": (system_id, INT16),
            "MAV_GCS_SYSID": (255, INT16),
            "FRAME_CLASS": (1, INT8),
            "ARMING_CHECK": (1, INT32),
            "DISARM_DELAY": (10, INT8),
            "GUID_TIMEOUT": (3.0, REAL32),
            "WPNAV_SPEED": (1000.0, REAL32),
            "WPNAV_SPEED_UP": (250.0, REAL32),
            "WPNAV_SPEED_DN": (150.0, REAL32),
            "WPNAV_ACCEL": (250.0, REAL32),
            "PILOT_SPEED_UP": (250, INT16),
            "LAND_SPEED": (50, INT16),
            "RTL_ALT": (1500, INT32),
            **ARDUCOPTER_MOTION_PARAMS,
            "FENCE_ENABLE": (0, INT8),
            "FENCE_TYPE": (7, INT8),
            "FENCE_ACTION": (1, INT8),
            "FENCE_ALT_MAX": (100.0, REAL32),
            "FENCE_ALT_MIN": (-10.0, REAL32),
            "FENCE_RADIUS": (300.0, REAL32),
            "FENCE_MARGIN": (2.0, REAL32),
            "BATT_CAPACITY": (3300, INT32),
        } | {name: (0, INT16) for name in ARDUPILOT_STREAM_PARAMS}
    return {
        "MAV_SYS_ID": (system_id, INT32),
        "MAV_COMP_ID": (1, INT32),
        "MAV_TYPE": (MAV.MAV_TYPE_QUADROTOR, INT32),
        "MIS_TAKEOFF_ALT": (2.5, REAL32),
        "MPC_XY_CRUISE": (5.0, REAL32),
        "MPC_XY_VEL_MAX": (12.0, REAL32),
        "MPC_Z_VEL_MAX_UP": (3.0, REAL32),
        "MPC_Z_VEL_MAX_DN": (1.5, REAL32),
        "MPC_TKO_SPEED": (1.5, REAL32),
        "MPC_LAND_SPEED": (0.7, REAL32),
        "COM_OF_LOSS_T": (1.0, REAL32),
        "COM_OBL_RC_ACT": (0, INT32),
        "COM_DISARM_LAND": (2.0, REAL32),
        "COM_DISARM_PRFLT": (10.0, REAL32),
        "RTL_RETURN_ALT": (60.0, REAL32),
        "GF_ACTION": (2, INT32),
        "GF_MAX_HOR_DIST": (0.0, REAL32),
        "GF_MAX_VER_DIST": (0.0, REAL32),
        "BAT1_N_CELLS": (4, INT32),
    }


ARDUCOPTER_MOTION_PARAMS: dict[str, tuple[float, int]] = {
    "WPNAV_ACCEL_Z": (100.0, REAL32),
    "PSC_JERK_XY": (5.0, REAL32),
    "PSC_JERK_Z": (5.0, REAL32),
    "PILOT_SPEED_DN": (0, INT16),
    "PILOT_ACCEL_Z": (250, INT16),
    "LAND_SPEED_HIGH": (0, INT16),
    "LAND_ALT_LOW": (1000, INT16),
    "RTL_SPEED": (0, INT16),
    "RTL_LOIT_TIME": (5000, INT32),
    "RC_OVERRIDE_TIME": (3.0, REAL32),
    "THR_DZ": (100, INT16),
}
"""ArduCopter's limits of its own motion (cm, cm/s, cm/s², m/s³, ms, s, µs as ArduPilot
keeps them): acceleration and jerk of the position controller, descent speeds, the RTL's
loiter over home, the RC override's timeout and the throttle dead zone."""


# Message ids the telemetry generator can stream, and the default rates (Hz) per flavour.
# ArduPilot's default stream rates are 0: only HEARTBEAT until a client asks (MAVLINK_NOTES).
STREAMABLE = (
    MAV.MAVLINK_MSG_ID_HEARTBEAT,
    MAV.MAVLINK_MSG_ID_SYS_STATUS,
    MAV.MAVLINK_MSG_ID_GPS_RAW_INT,
    MAV.MAVLINK_MSG_ID_ATTITUDE,
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    MAV.MAVLINK_MSG_ID_HOME_POSITION,
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    MAV.MAVLINK_MSG_ID_BATTERY_STATUS,
    MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    MAV.MAVLINK_MSG_ID_SYSTEM_TIME,
    MAV.MAVLINK_MSG_ID_TIMESYNC,
)
NEEDS_POSITION = frozenset(
    {
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MAV.MAVLINK_MSG_ID_HOME_POSITION,
        MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    }
)
"""Sent, and given on request, only once the vehicle has them (``Autopilot._available``)."""
BOOT_MESSAGES = frozenset({MAV.MAVLINK_MSG_ID_HEARTBEAT, MAV.MAVLINK_MSG_ID_TIMESYNC})
"""What streams before ``telemetry_delay``, as the SITL sends before its scheduler runs."""
DEFAULT_RATES: dict[Flavour, dict[int, float]] = {
    # ArduPilot asks its links for TIMESYNC every 10 s, streams asked for or not.
    "ardupilot": {MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0, MAV.MAVLINK_MSG_ID_TIMESYNC: 0.1},
    "px4": {
        MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        MAV.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        MAV.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
        MAV.MAVLINK_MSG_ID_ATTITUDE: 10.0,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        MAV.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        MAV.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    },
}
# REQUEST_DATA_STREAM stream ids -> the messages ArduPilot puts in them.
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    MAV.MAV_DATA_STREAM_EXTENDED_STATUS: (
        MAV.MAVLINK_MSG_ID_SYS_STATUS,
        MAV.MAVLINK_MSG_ID_GPS_RAW_INT,
    ),
    MAV.MAV_DATA_STREAM_POSITION: (
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    MAV.MAV_DATA_STREAM_EXTRA1: (MAV.MAVLINK_MSG_ID_ATTITUDE,),
    MAV.MAV_DATA_STREAM_EXTRA3: (
        MAV.MAVLINK_MSG_ID_BATTERY_STATUS,
        MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        MAV.MAVLINK_MSG_ID_SYSTEM_TIME,
    ),
}

CHANNELS = (1, 2, 3)
"""MAVLink channels of a vehicle, each with its own stream rates, as ArduPilot keeps them
per serial port (MAVn_*) and PX4 per MAVLink instance. The simulator's TCP server is
channel 1, its UDP endpoint to a listening client 2 and its UDP server 3."""
# ArduPilot's per-channel stream-rate parameters (MAVn_*; SRn-1_* before 4.7), Hz.
_STREAM_SUFFIXES: dict[str, int] = {
    "EXT_STAT": MAV.MAV_DATA_STREAM_EXTENDED_STATUS,
    "POSITION": MAV.MAV_DATA_STREAM_POSITION,
    "EXTRA1": MAV.MAV_DATA_STREAM_EXTRA1,
    "EXTRA3": MAV.MAV_DATA_STREAM_EXTRA3,
}
ARDUPILOT_STREAM_PARAMS: dict[str, tuple[int, int]] = {
    f"MAV{channel}_{suffix}": (channel, stream)
    for channel in CHANNELS
    for suffix, stream in _STREAM_SUFFIXES.items()
}
"""Parameter name -> (channel, REQUEST_DATA_STREAM stream id)."""

SPOOL_UP_S = 2.25
"""ArduCopter: seconds from arming until a takeoff's throttle ramp may begin (measured on
the SITL: lift-off 4.1 s after arming when the takeoff comes at once)..."""
TAKEOFF_RAMP_S = 1.2
"""... and seconds of throttle ramp on the ground before the climb (SITL: 0.2 m up 1.8 s
after a late takeoff command, of which ~0.6 s are the first climb)."""
RESPONSE_LAG_S = 0.05
"""ArduCopter: seconds from a setpoint to the start of the motion it asks for (the SITL's
attitude and estimator lag: at 0.5 s into a 2 m/s step it flew 0.55 m/s, a jerk-limited
path from the setpoint's arrival 0.7)."""
BRAKE_TAU = 1.5
"""ArduCopter BRAKE's time constant, s: from 2 m/s the SITL was at 1.55, 1.05 and 0.51 m/s
0.5, 1 and 2 s later and stopped 2.95 m on (a lag of 1.5 s after RESPONSE_LAG_S: 1.48,
1.06, 0.56 m/s, 3.1 m). Its decay is the shape: no jerk limit on top."""
BRAKED = 0.02
"""Horizontal m/s of the shaped command under which a brake has ended."""
PILOT_STOPPED = 0.2
"""Vertical m/s under which a centred throttle stick holds the altitude it stopped at."""
LAND_DETECT_S = 1.0
"""ArduCopter: seconds on the ground before the land detector says landed..."""
LAND_DISARM_S = 2.0
"""... and seconds from then until it disarms (SITL: ~3 s from touchdown to disarmed)."""
ON_GROUND_TOLERANCE = 0.02
"""Height above the ground (m) under which the land detector says landed..."""
TOUCHDOWN_SPEED = 0.1
"""... once the ground has stopped its descent (vertical speed under this, m/s)."""
HOLD_GAIN = 1.0
"""Position-hold and position-target gain: commanded m/s per metre of error."""
ARRIVED_TOLERANCE = 0.1
"""Takeoff altitude reached within this many metres."""
RTL_HOME_RADIUS = 0.5
"""RTL starts its descent within this horizontal distance of home, metres."""
OUTBOX_LIMIT = 64
"""Events kept for the next client when nobody is connected."""
BATTERY_FULL_V = 16.8
BATTERY_EMPTY_V = 14.0
BATTERY_DRAIN_PER_S = 1.0 / 1200.0
"""Share of the battery an armed vehicle uses per second (20 min from full to empty)."""


@dataclass(frozen=True)
class AutopilotConfig:
    """What one vehicle is: its ids, flavour, home and the world's limits."""

    system_id: int
    """MAVLink system id (1..255); vehicle i of a swarm is i + 1."""
    flavour: Flavour
    """px4 or ardupilot: mode table, commands, parameters and default streams."""
    origin: tuple[float, float, float]
    """Mission's geodetic origin (lat deg, lon deg, alt m) that ENU (0, 0, 0) stands for."""
    home_enu: tuple[float, float, float]
    """Where the vehicle boots, on the ground, ENU metres; its home and local NED origin."""
    max_speed: float = 5.0
    """The world's speed limit (mission safety.max_speed), m/s."""
    max_altitude: float = 40.0
    """Highest height above the ground the world allows (mission altitude band max), m."""
    max_accel: float = 3.0
    """The world's acceleration limit (mission safety.max_accel), m/s²: where holds brake."""
    gps_delay: float = 0.0
    """Vehicle seconds from boot to a 3D GPS fix (ArduCopter SITL: 10 s). Before it
    GPS_RAW_INT has no fix, and ArduPilot's GLOBAL_POSITION_INT is at lat = lon = 0."""
    ekf_delay: float = 0.0
    """Vehicle seconds from boot until the position estimate is good: the EKF uses the GPS
    (at least ``gps_delay``; ArduCopter SITL: 41.5 s). Before it no LOCAL_POSITION_NED,
    arming in a mode that needs a position is refused, and PX4 sends no position at all."""
    home_delay: float | None = None
    """Vehicle seconds from boot to home and the EKF origin (ArduCopter SITL: 20 s);
    None: at ``ekf_delay`` (or ``gps_delay`` if later). PX4 sets both with the estimate."""
    prearm_delay: float | None = None
    """Vehicle seconds from boot until the sensor pre-arm checks pass, so that a mode that
    needs no position (STABILIZE) may arm (ArduCopter SITL: 23.5 s); None: with home."""
    telemetry_delay: float = 0.0
    """Vehicle seconds from boot until requested streams flow (ArduCopter SITL: 2.5 s);
    HEARTBEAT and command replies come at once."""
    rc_throttle: int = 1500
    """The pilot's throttle stick, µs, where no RC_CHANNELS_OVERRIDE holds it: 1500
    (centred) hovers in LOITER; ArduPilot SITL's simulated RC sits at 1000, so LOITER
    descends there (profile ``arducopter-sitl``)."""
    boot_unix_time: float | None = None
    """Wall-clock (UNIX) seconds at boot for SYSTEM_TIME; None: the time of construction."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id: expected 1..255, got {self.system_id}")
        for name in ("gps_delay", "ekf_delay", "home_delay", "prearm_delay", "telemetry_delay"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected seconds >= 0, got {value}")
        if not 800 <= self.rc_throttle <= 2200:
            raise ValueError(f"rc_throttle: expected 800..2200 µs, got {self.rc_throttle}")
        if self.flavour not in MODES:
            raise ValueError(f"flavour: expected px4 or ardupilot, got {self.flavour!r}")


PROFILES: dict[str, dict[str, float]] = {
    "instant": {},
    "arducopter-sitl": {
        "telemetry_delay": 2.5,
        "gps_delay": 10.0,
        "home_delay": 20.0,
        "prearm_delay": 23.5,
        "ekf_delay": 41.5,
        "rc_throttle": 1000,
    },
}
"""Named start-ups: ``AutopilotConfig`` fields by profile. ``arducopter-sitl`` is the
ArduCopter 4.7 SITL's cold start as measured (docs/sim_vehicle.md, "Conformance with
ArduCopter SITL"), with its simulated RC's throttle at 1000; ``instant`` is the default."""


@dataclass
class AutopilotCounters:
    """What the autopilot ignored, by reason."""

    other_system: int = 0
    """Messages addressed to another system or component."""
    unhandled: int = 0
    """Messages of a type the autopilot does not act on."""
    collisions: int = 0
    """Contacts with a tower or another vehicle (each counted when it begins)."""
    resets: int = 0
    """Times the simulator put the vehicle back on the ground for a new episode."""


class Autopilot:
    """One vehicle's flight controller: state machine, modes, commands, params, telemetry.

    Call ``handle(msg, now)`` for each message a link received (it returns the replies for
    that link), ``update(now, pos_enu, vel_enu, ground_up)`` once per physics tick, then
    ``velocity_setpoint_enu`` for the physics and ``outbox(now)`` for what to send on every
    link (events and due telemetry).
    """

    def __init__(self, config: AutopilotConfig) -> None:
        self.config = config
        self.flavour: Flavour = config.flavour
        self.system_id = config.system_id
        self.component_id = 1
        self.mav = mavlink.MAVLink(None, srcSystem=config.system_id, srcComponent=1)
        self.counters = AutopilotCounters()
        self.params: dict[str, tuple[float, int]] = default_parameters(
            config.flavour, config.system_id
        )
        self._modes = MODES[config.flavour]
        self._by_custom = {m.custom_mode: m for m in self._modes.values()}
        self.mode = self._modes[_MODE_FOR[self.flavour]["initial"]]
        self.armed = False
        self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
        self.home_enu = np.asarray(config.home_enu, dtype=np.float64)
        self.origin_enu = self.home_enu.copy()
        """The EKF origin: where LOCAL_POSITION_NED counts from. It stays where the vehicle
        booted; ArduCopter moves home (not the origin) to where it arms."""
        self.pos_enu: FloatArray = self.home_enu.copy()
        self._pos_lla: tuple[float, float, float] | None = None
        self.vel_enu: FloatArray = np.zeros(3)
        self.ground_up = float(self.home_enu[2])
        self.yaw = 0.0
        """Heading, radians from north clockwise (NED yaw); set by setpoints only."""
        self.now = 0.0
        self.battery = 1.0
        self._boot_unix = (
            time.time() if config.boot_unix_time is None else float(config.boot_unix_time)
        )
        self.crashed = False
        """Hit something with ``episode.end_on_collision``: disarmed, falls, cannot arm
        until the simulator resets it (``reset``)."""
        self._hold_enu: FloatArray = self.home_enu.copy()
        self._takeoff_up = float(self.home_enu[2])
        self._setpoint_vel_enu: FloatArray | None = None
        self._setpoint_pos_enu: FloatArray | None = None
        self._last_setpoint_time = -math.inf
        self._armed_time = 0.0
        self._landed_time: float | None = None
        self._touchdown_time: float | None = None
        self._flew = False
        self._takeoff_time = 0.0
        self._rtl_up = float(self.home_enu[2])
        self._rtl_loiter_end: float | None = None
        self._rc_throttle = config.rc_throttle
        self._rc_time = -math.inf
        self._prearm_report_time = -math.inf
        self._prearm_passed = False
        self._boot_texts_due = self._boot_texts(config)
        self._pilot_moving = False
        self._braking = False
        """ArduCopter entered a hold mode moving: it brakes to a stop, then holds there."""
        self._command_enu: FloatArray = np.zeros(3)
        self._command_acc_enu: FloatArray = np.zeros(3)
        self._targets: collections.deque[tuple[float, FloatArray]] = collections.deque()
        self._outbox: list[Message] = []
        self._rates: dict[int, dict[int, float]] = {
            channel: dict(DEFAULT_RATES[self.flavour]) for channel in CHANNELS
        }
        """Per channel: message id -> Hz."""
        # ArduPilot asks for TIMESYNC first 10 s after boot (then every 10 s), as the SITL.
        first_due = {MAV.MAVLINK_MSG_ID_TIMESYNC: 10.0} if self.flavour == "ardupilot" else {}
        self._next_due: dict[int, dict[int, float]] = {
            channel: dict(first_due) for channel in CHANNELS
        }
        self._channel = CHANNELS[0]
        """The channel of the message being handled."""
        self._home_sent = False
        self._builders: dict[int, Callable[[], Message]] = {
            MAV.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            MAV.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            MAV.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            MAV.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            MAV.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            MAV.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            MAV.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            MAV.MAVLINK_MSG_ID_TIMESYNC: self._timesync_request,
        }
        self._commands: dict[int, Callable[[tuple[float, ...], Message], int]] = {
            MAV.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            MAV.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            MAV.MAV_CMD_NAV_LAND: lambda p, m: self._set_behaviour_mode("land"),
            MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, m: self._set_behaviour_mode("rtl"),
            MAV.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            MAV.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            MAV.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            MAV.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
        }
        self._replies: list[Message] = []
        self.fence = Geofence(config.flavour, config.origin)
        self.missions = MissionStore(self.mav, config.flavour, self.fence.load)

    def add_command(
        self, command: int, handler: Callable[[tuple[float, ...], Message], int]
    ) -> None:
        """Answer ``command`` (COMMAND_LONG or COMMAND_INT) with ``handler(params, msg)``,
        which returns the MAV_RESULT of the ACK: for commands the world, not the
        autopilot, carries out (the simulator's episode control)."""
        self._commands[command] = handler

    # ----------------------------------------------------------- the simulator

    def collide(self, what: str, crash: bool) -> None:
        """A contact with ``what`` began. With ``crash`` the motors stop (disarmed, the
        vehicle falls) and it stays out until ``reset``; without, it flies on."""
        self.counters.collisions += 1
        if not crash:
            self._event(MAV.MAV_SEVERITY_WARNING, f"Collision with {what}")
            return
        self.crashed = True
        self._event(MAV.MAV_SEVERITY_CRITICAL, f"Crash: hit {what}, disarming")
        if self.armed:
            self._disarm("crash")
        else:
            self._outbox.append(self.heartbeat())

    def reset(self, home_enu: FloatArray) -> None:
        """Back on the ground at ``home_enu`` for a new episode: disarmed, start mode, full
        battery, no setpoints, not crashed; home and the EKF origin are announced again.
        Parameters and stream rates stay, as they would across a real reboot."""
        self.home_enu = np.asarray(home_enu, dtype=np.float64).copy()
        self.origin_enu = self.home_enu.copy()
        self.pos_enu = self.home_enu.copy()
        self.vel_enu = np.zeros(3)
        self._command_enu = np.zeros(3)
        self._command_acc_enu = np.zeros(3)
        self._targets.clear()
        self._pos_lla = None
        self.ground_up = float(self.home_enu[2])
        self.armed = False
        self.crashed = False
        self.mode = self._modes[_MODE_FOR[self.flavour]["initial"]]
        self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
        self.yaw = 0.0
        self.battery = 1.0
        self._hold_enu = self.home_enu.copy()
        self._takeoff_up = float(self.home_enu[2])
        self._setpoint_vel_enu = None
        self._setpoint_pos_enu = None
        self._last_setpoint_time = -math.inf
        self._landed_time = None
        self._touchdown_time = None
        self._flew = False
        self._home_sent = False
        self.counters.resets += 1
        self._event(MAV.MAV_SEVERITY_NOTICE, "Simulator: reset for a new episode")
        self._outbox.append(self.heartbeat())

    def statustext(self, text: str, severity: int = MAV.MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT (cut to MAVLink's 50 characters) to every link."""
        self._event(severity, text)

    def episode_report(self, episode: int, map_number: int) -> None:
        """NAMED_VALUE_INT ``EPISODE`` and ``MAP`` to every link: which episode (resets so
        far) and which map (maps used so far, less one) the world is on."""
        ms = self._time_boot_ms()
        self._outbox.append(self.mav.named_value_int_encode(ms, b"EPISODE", episode))
        self._outbox.append(self.mav.named_value_int_encode(ms, b"MAP", map_number))

    @property
    def gps_fixed(self) -> bool:
        """The simulated GPS has a 3D fix (``AutopilotConfig.gps_delay`` has passed)."""
        return self.now >= self.config.gps_delay

    @property
    def position_ok(self) -> bool:
        """The position estimate is good (GPS fixed and ``ekf_delay`` passed): local
        position goes out, and the vehicle may arm in a mode that needs a position."""
        return self.gps_fixed and self.now >= self.config.ekf_delay

    @property
    def _home_time(self) -> float:
        config = self.config
        if config.home_delay is not None:
            return config.home_delay
        return max(config.gps_delay, config.ekf_delay)

    @property
    def home_set(self) -> bool:
        """Home and the EKF origin are known (``home_delay``; PX4: the estimate is good)."""
        if self.flavour == "px4":
            return self.position_ok
        return self.now >= self._home_time

    @property
    def telemetry_started(self) -> bool:
        return self.now >= self.config.telemetry_delay

    def prearm_failures(self) -> list[str]:
        """Why the vehicle may not arm in its mode now, one reason a line (empty: it may).

        ArduCopter's sensor checks pass at ``prearm_delay``; a mode that needs a position
        waits for home and then for the estimate, with the SITL's texts. PX4 waits for the
        fix and the estimate in every mode. The SYS_STATUS pre-arm bit is set when empty."""
        if self.flavour == "px4":
            if not self.gps_fixed:
                return ["GPS fix not found"]
            return [] if self.position_ok else ["No valid position estimate"]
        reasons = []
        prearm = self.config.prearm_delay
        if self.now < (self._home_time if prearm is None else prearm):
            reasons.append("Gyros inconsistent")
        if self.mode.needs_position:
            if not self.home_set:
                reasons.append("AHRS: waiting for home")
            elif not self.position_ok:
                reasons.append("Need Position Estimate")
        return reasons

    @staticmethod
    def _boot_texts(config: AutopilotConfig) -> list[tuple[float, str]]:
        """ArduCopter's start-up STATUSTEXTs, (when, text), for the delays that are set."""
        if config.flavour != "ardupilot":
            return []
        texts = []
        if config.gps_delay > 0:
            texts.append((config.gps_delay, "GPS 1: detected u-blox"))
        if config.home_delay is not None or config.ekf_delay > 0:
            home = config.home_delay if config.home_delay is not None else config.ekf_delay
            texts.append((max(home, config.gps_delay), "EKF3 IMU0 origin set"))
        if config.ekf_delay > 0:
            texts.append((max(config.ekf_delay, config.gps_delay), "EKF3 IMU0 is using GPS"))
        return sorted(texts)

    def _available(self, msg_id: int) -> bool:
        """The vehicle has what ``msg_id`` reports now: ArduPilot sends GLOBAL_POSITION_INT
        from the start (at lat = lon = 0 before the fix), home once it is set, local
        position with the estimate; PX4 sends none of them before the estimate."""
        if msg_id not in NEEDS_POSITION:
            return True
        if self.flavour == "px4":
            return self.position_ok
        if msg_id == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return True
        if msg_id == MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return self.position_ok
        return self.home_set

    @property
    def keeps_altitude_floor(self) -> bool:
        """Flying the client's setpoints in the air: the world holds it above the altitude
        band's floor (the mission's minimum height), as the training world does."""
        return (
            self.armed
            and self.landed_state == MAV.MAV_LANDED_STATE_IN_AIR
            and self.mode.behaviour is Behaviour.GUIDED
        )

    # ----------------------------------------------------------------- parameters

    def param(self, name: str) -> float:
        """A parameter's current value."""
        return self.params[name][0]

    def _param_value(self, name: str) -> Message:
        value, kind = self.params[name]
        index = list(self.params).index(name)
        if self.flavour == "px4" and kind == INT32:
            # PX4 sends integers bytewise in the float field; ArduPilot casts numerically.
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            wire = float(value)
        return self.mav.param_value_encode(name.encode(), wire, kind, len(self.params), index)

    def _decode_param(self, name: str, wire: float) -> float:
        kind = self.params[name][1]
        if kind == REAL32:
            return float(wire)
        if self.flavour == "px4":
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return float(round(wire))

    # ------------------------------------------------------------ derived limits

    @property
    def horizontal_speed_limit(self) -> float:
        """m/s: the world's limit and the flavour's own speed parameter."""
        own = (
            self.param("WPNAV_SPEED") / 100.0
            if self.flavour == "ardupilot"
            else self.param("MPC_XY_VEL_MAX")
        )
        return max(0.0, min(self.config.max_speed, own))

    @property
    def _climb_speed(self) -> float:
        if self.flavour == "ardupilot":
            return self.param("WPNAV_SPEED_UP") / 100.0
        return self.param("MPC_TKO_SPEED")

    @property
    def _land_speed(self) -> float:
        if self.flavour == "ardupilot":
            # Above LAND_ALT_LOW at LAND_SPEED_HIGH (0: WPNAV_SPEED_DN), then LAND_SPEED.
            if self.height > self.param("LAND_ALT_LOW") / 100.0:
                return (self.param("LAND_SPEED_HIGH") or self.param("WPNAV_SPEED_DN")) / 100.0
            return self.param("LAND_SPEED") / 100.0
        return self.param("MPC_LAND_SPEED")

    @property
    def _setpoint_timeout(self) -> float:
        name = "GUID_TIMEOUT" if self.flavour == "ardupilot" else "COM_OF_LOSS_T"
        return self.param(name)

    def _stopping_point(self) -> FloatArray:
        """Where braking at the world's acceleration limit ends: a hold does not fly back."""
        speed = float(np.linalg.norm(self.vel_enu))
        return self.pos_enu + self.vel_enu * speed / (2.0 * self.config.max_accel)

    @property
    def height(self) -> float:
        """Height above the ground under the vehicle, m."""
        return float(self.pos_enu[2] - self.ground_up)

    # ------------------------------------------------------------------- input

    def handle(self, msg: Message, now: float, channel: int = CHANNELS[0]) -> list[Message]:
        """Act on one message received on ``channel``; the replies go back on the link it
        came from. Stream-rate requests apply to that channel only."""
        if channel not in self._rates:
            raise ValueError(f"channel: expected one of {CHANNELS}, got {channel}")
        self.now = now
        self._channel = channel
        self._replies = []
        target = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        if target not in (0, self.system_id) or component not in (0, self.component_id):
            self.counters.other_system += 1
            return []
        kind = msg.get_type()
        handler = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_target_local_ned,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_target_global_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "TIMESYNC": self._on_timesync,
            "RC_CHANNELS_OVERRIDE": self._on_rc_override,
            **dict.fromkeys(MISSION_MESSAGES, self._on_mission),
        }.get(kind)
        if handler is None:
            if kind != "HEARTBEAT":
                self.counters.unhandled += 1
            return []
        handler(msg)
        return self._replies

    def _on_mission(self, msg: Message) -> None:
        self._replies.extend(self.missions.handle(msg))

    def _on_command_long(self, msg: Message) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._command(msg, msg.command, (*params, msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg: Message) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._command(msg, msg.command, (*params, float(msg.x), float(msg.y), msg.z))

    def _command(self, msg: Message, command: int, params: tuple[float, ...]) -> None:
        handler = self._commands.get(command)
        if handler is None:
            result = MAV.MAV_RESULT_UNSUPPORTED
            self._replies.append(self._ack(msg, command, result))
            return
        # The ack goes first: a requested message follows it, as ArduPilot and PX4 send.
        before = len(self._replies)
        result = handler(params, msg)
        self._replies.insert(before, self._ack(msg, command, result))

    def _ack(self, msg: Message, command: int, result: int) -> Message:
        return self.mav.command_ack_encode(
            command,
            result,
            0,
            0,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )

    # ---------------------------------------------------------------- commands

    def _cmd_arm_disarm(self, params: tuple[float, ...], msg: Message) -> int:
        arm = _int_param(params[0]) == 1
        force = _int_param(params[1]) == 21196
        if arm:
            if self.armed:
                return MAV.MAV_RESULT_ACCEPTED
            # A failed check: ArduPilot answers FAILED, PX4 TEMPORARILY_REJECTED (both
            # measured or read in their sources, docs/sim_vehicle.md), so clients retry.
            refused = (
                MAV.MAV_RESULT_FAILED
                if self.flavour == "ardupilot"
                else MAV.MAV_RESULT_TEMPORARILY_REJECTED
            )
            if self.crashed:
                self._event(MAV.MAV_SEVERITY_CRITICAL, "PreArm: crashed, reset the vehicle")
                return refused
            reasons = self.prearm_failures()
            if reasons:
                prefix = "Arm: " if self.flavour == "ardupilot" else "Preflight Fail: "
                for reason in reasons:
                    self._event(MAV.MAV_SEVERITY_CRITICAL, prefix + reason)
                return refused
            if self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND:
                return MAV.MAV_RESULT_DENIED
            fence_says = self.fence.prearm_failure(self.param, self.pos_enu, self.home_enu)
            if fence_says is not None and not force:
                self._event(MAV.MAV_SEVERITY_CRITICAL, fence_says)
                return MAV.MAV_RESULT_FAILED
            if not self.mode.armable and not force:
                self._event(MAV.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return refused
            self._arm()
            return MAV.MAV_RESULT_ACCEPTED
        if not self.armed:
            return MAV.MAV_RESULT_ACCEPTED
        if self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND and not force:
            self._event(MAV.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying")
            return MAV.MAV_RESULT_DENIED
        self._disarm("commanded")
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, params: tuple[float, ...], msg: Message) -> int:
        if not self.armed:
            self._event(MAV.MAV_SEVERITY_CRITICAL, "Takeoff: vehicle not armed")
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        if self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND:
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        altitude = params[6]
        if self.flavour == "ardupilot":
            # ArduCopter: param 7 is the height above home, and only GUIDED takes off.
            if self.mode.behaviour is not Behaviour.GUIDED:
                return MAV.MAV_RESULT_DENIED
            if not math.isfinite(altitude) or altitude <= 0:
                return MAV.MAV_RESULT_DENIED
            height = altitude
        elif math.isfinite(altitude):
            # PX4: param 7 is an AMSL altitude; NaN means MIS_TAKEOFF_ALT above home.
            height = altitude - self._amsl(self.home_enu[2])
        else:
            height = self.param("MIS_TAKEOFF_ALT")
        height = min(max(height, 0.5), self.config.max_altitude)
        self._takeoff_up = float(self.home_enu[2] + height)
        self._hold_enu = np.array([self.pos_enu[0], self.pos_enu[1], self._takeoff_up])
        self._setpoint_vel_enu = None
        self._setpoint_pos_enu = None
        self.landed_state = MAV.MAV_LANDED_STATE_TAKEOFF
        self._takeoff_time = self.now
        self._flew = True
        if self.flavour == "px4":
            self._switch(self._modes[_MODE_FOR["px4"]["takeoff"]])
        self._event(MAV.MAV_SEVERITY_INFO, f"Takeoff to {height:.1f} m")
        return MAV.MAV_RESULT_ACCEPTED

    def _set_behaviour_mode(self, which: str) -> int:
        return self._request_mode(self._modes[_MODE_FOR[self.flavour][which]])

    def _cmd_do_set_mode(self, params: tuple[float, ...], msg: Message) -> int:
        base, main, sub = (_int_param(p, -1) for p in params[:3])
        if not base & CUSTOM_MODE_ENABLED:
            return MAV.MAV_RESULT_DENIED
        custom = main if self.flavour == "ardupilot" else px4_custom_mode(main, max(sub, 0))
        return self._request_custom_mode(custom)

    def _on_set_mode(self, msg: Message) -> None:
        if msg.target_system != self.system_id or not msg.base_mode & CUSTOM_MODE_ENABLED:
            return
        self._request_custom_mode(msg.custom_mode)

    def _request_custom_mode(self, custom_mode: int) -> int:
        mode = self._by_custom.get(custom_mode)
        if mode is None:
            if self.flavour == "ardupilot":
                # As the SITL answers a mode number it does not have.
                self._event(MAV.MAV_SEVERITY_WARNING, f"No such mode {custom_mode}")
                return MAV.MAV_RESULT_FAILED
            self._event(MAV.MAV_SEVERITY_WARNING, f"Unknown mode {custom_mode}")
            return MAV.MAV_RESULT_DENIED
        return self._request_mode(mode)

    def _request_mode(self, mode: ModeInfo) -> int:
        if mode.behaviour is Behaviour.GUIDED and self.flavour == "px4" and not self._streaming():
            # PX4 refuses OFFBOARD unless setpoints already stream (MAVLINK_NOTES).
            self._event(
                MAV.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available"
            )
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        if mode.behaviour is Behaviour.TAKEOFF and not self.armed:
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        self._switch(mode)
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, params: tuple[float, ...], msg: Message) -> int:
        msg_id, interval_us = _int_param(params[0], -1), params[1]
        if msg_id not in STREAMABLE or not math.isfinite(interval_us):
            return MAV.MAV_RESULT_DENIED
        rates = self._rates[self._channel]
        if interval_us < 0:
            rates[msg_id] = 0.0
        elif interval_us == 0:
            rates[msg_id] = self._default_rate(self._channel, msg_id)
        else:
            rates[msg_id] = 1e6 / interval_us
        self._next_due[self._channel].pop(msg_id, None)
        return MAV.MAV_RESULT_ACCEPTED

    def _default_rate(self, channel: int, msg_id: int) -> float:
        """What SET_MESSAGE_INTERVAL 0 goes back to: ArduPilot's stream rate of the
        channel's MAVn_* parameter for a message in a stream, else the flavour's default."""
        if self.flavour == "ardupilot":
            for name, (param_channel, stream) in ARDUPILOT_STREAM_PARAMS.items():
                if param_channel == channel and msg_id in DATA_STREAMS[stream]:
                    return max(0.0, float(self.param(name)))
        return DEFAULT_RATES[self.flavour].get(msg_id, 0.0)

    def _cmd_request_message(self, params: tuple[float, ...], msg: Message) -> int:
        msg_id = _int_param(params[0], -1)
        builder = self._builders.get(msg_id)
        if builder is None:
            return MAV.MAV_RESULT_DENIED
        if not self._available(msg_id):
            return MAV.MAV_RESULT_FAILED  # no home or position yet, as both autopilots say
        self._replies.append(builder())
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, params: tuple[float, ...], msg: Message) -> int:
        self._replies.append(self._autopilot_version())
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, params: tuple[float, ...], msg: Message) -> int:
        if not self.home_set:
            return MAV.MAV_RESULT_FAILED
        self._replies.append(self._home_position())
        return MAV.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg: Message) -> None:
        if self.flavour != "ardupilot":
            return
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        streams = (
            list(DATA_STREAMS)
            if msg.req_stream_id == MAV.MAV_DATA_STREAM_ALL
            else [msg.req_stream_id]
        )
        for stream in streams:
            self._set_stream_rate(self._channel, stream, rate)
            for name, (channel, stream_id) in ARDUPILOT_STREAM_PARAMS.items():
                if (channel, stream_id) == (self._channel, stream):
                    self.params[name] = (round(rate), self.params[name][1])

    def _set_stream_rate(self, channel: int, stream: int, rate: float) -> None:
        for msg_id in DATA_STREAMS.get(stream, ()):
            self._rates[channel][msg_id] = rate
            self._next_due[channel].pop(msg_id, None)

    # -------------------------------------------------------------- parameters in

    def _on_rc_override(self, msg: Message) -> None:
        # ArduPilot takes RC overrides from its ground station's system id only; 0 hands the
        # channel back to the RC, UINT16_MAX leaves it as it is (MAVLink).
        if self.flavour != "ardupilot" or msg.get_srcSystem() != self.param("MAV_GCS_SYSID"):
            return
        throttle = msg.chan3_raw
        if throttle == 0:
            self._rc_time = -math.inf
        elif throttle != 0xFFFF:
            self._rc_throttle = int(throttle)
            self._rc_time = self.now

    def _on_timesync(self, msg: Message) -> None:
        # A request (tc1 = 0) is answered with this vehicle's clock in ns and the asker's
        # ts1 echoed; answers to this vehicle's own requests need nothing done here.
        if msg.tc1 == 0:
            self._replies.append(self.mav.timesync_encode(round(self.now * 1e9), msg.ts1))

    def _on_param_request_list(self, msg: Message) -> None:
        self._replies.extend(self._param_value(name) for name in self.params)

    def _on_param_request_read(self, msg: Message) -> None:
        names = list(self.params)
        name = msg.param_id
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return
            name = names[msg.param_index]
        if name in self.params:
            self._replies.append(self._param_value(name))

    def _on_param_set(self, msg: Message) -> None:
        name = msg.param_id
        if name not in self.params or not math.isfinite(msg.param_value):
            return
        value = self._decode_param(name, msg.param_value)
        self.params[name] = (value, self.params[name][1])
        if self.flavour == "ardupilot" and name in ARDUPILOT_STREAM_PARAMS:
            self._set_stream_rate(*ARDUPILOT_STREAM_PARAMS[name], max(0.0, value))
        # A PARAM_VALUE confirms the new value on every link, as both autopilots do.
        confirm = self._param_value(name)
        if self.flavour == "ardupilot" and name in SET_CONFIRMED_AS_REAL32:
            confirm.param_type = REAL32  # as the SITL does (sim_vehicle.fence)
        self._outbox.append(confirm)

    # ---------------------------------------------------------------- setpoints

    def _on_target_local_ned(self, msg: Message) -> None:
        mask = msg.type_mask
        frame = msg.coordinate_frame
        pos_ned = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        if frame in (MAV.MAV_FRAME_BODY_NED, MAV.MAV_FRAME_BODY_OFFSET_NED):
            pos_ned[:2] = _rotate(pos_ned[:2], self.yaw)
            vel_ned[:2] = _rotate(vel_ned[:2], self.yaw)
        elif frame not in (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_LOCAL_OFFSET_NED):
            self.counters.unhandled += 1
            return
        position = None
        if mask & IGNORE_POSITION != IGNORE_POSITION:
            base = self.pos_enu if frame != MAV.MAV_FRAME_LOCAL_NED else self.origin_enu
            position = base + ned_to_enu(pos_ned)
        self._take_setpoint(mask, position, ned_to_enu(vel_ned), msg.yaw)

    def _on_target_global_int(self, msg: Message) -> None:
        mask = msg.type_mask
        frame = msg.coordinate_frame
        position = None
        if mask & IGNORE_POSITION != IGNORE_POSITION:
            lat0, lon0, alt0 = self.config.origin
            if frame in (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                alt = self._amsl(self.home_enu[2]) + msg.alt
            elif frame in (MAV.MAV_FRAME_GLOBAL, MAV.MAV_FRAME_GLOBAL_INT):
                alt = msg.alt
            else:
                self.counters.unhandled += 1
                return
            e, n, u = pymap3d.geodetic2enu(
                msg.lat_int / 1e7, msg.lon_int / 1e7, alt, lat0, lon0, alt0
            )
            position = np.array([e, n, u], dtype=np.float64)
        vel = ned_to_enu(np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64))
        self._take_setpoint(mask, position, vel, msg.yaw)

    def _take_setpoint(
        self, mask: int, position: FloatArray | None, vel_enu: FloatArray, yaw: float
    ) -> None:
        use_velocity = mask & IGNORE_VELOCITY != IGNORE_VELOCITY
        if position is None and not use_velocity:
            return
        if self.flavour == "ardupilot" and self.mode.behaviour is not Behaviour.GUIDED:
            return  # ArduCopter ignores setpoints outside guided modes (MAVLINK_NOTES).
        if not np.all(np.isfinite(vel_enu)) or (
            position is not None and not np.all(np.isfinite(position))
        ):
            return
        # PX4 takes setpoints in any mode (they must stream before OFFBOARD is allowed).
        self._last_setpoint_time = self.now
        self._setpoint_pos_enu = position
        self._setpoint_vel_enu = None if position is not None else vel_enu
        if self.flavour == "ardupilot" and self.landed_state == MAV.MAV_LANDED_STATE_TAKEOFF:
            # ArduCopter flies a GUIDED setpoint at once, in the middle of a NAV_TAKEOFF
            # climb too (measured: docs/sim_vehicle.md, Conformance); the takeoff is over.
            self._end_takeoff()
        if not mask & IGNORE_YAW and math.isfinite(yaw):
            self.yaw = float(yaw)

    def _streaming(self) -> bool:
        return self.now - self._last_setpoint_time <= self._setpoint_timeout

    # ------------------------------------------------------------ state machine

    def _flies_takeoff(self, mode: ModeInfo) -> bool:
        """The mode carries a NAV_TAKEOFF climb on: PX4's AUTO.TAKEOFF, ArduCopter's
        GUIDED (until its first setpoint)."""
        takeoff = Behaviour.GUIDED if self.flavour == "ardupilot" else Behaviour.TAKEOFF
        return mode.behaviour is takeoff

    def _end_takeoff(self) -> None:
        """A climb cut short (a setpoint, another mode): in the air where it is, or still
        on the ground if it had not lifted off."""
        airborne = self.height > ON_GROUND_TOLERANCE
        self.landed_state = (
            MAV.MAV_LANDED_STATE_IN_AIR if airborne else MAV.MAV_LANDED_STATE_ON_GROUND
        )
        self._hold_enu = self._stopping_point()

    def _switch(self, mode: ModeInfo) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self._hold_enu = self._stopping_point()
        if self.landed_state == MAV.MAV_LANDED_STATE_TAKEOFF and not self._flies_takeoff(mode):
            # PX4 leaves AUTO.TAKEOFF for OFFBOARD (or a hold) at once, mid-climb.
            self._end_takeoff()
        self._braking = self.flavour == "ardupilot" and mode.behaviour is Behaviour.HOLD
        if self.flavour == "ardupilot" and mode.name == "BRAKE":
            # BRAKE slows down as a first-order lag (measured on the SITL, docs/sim_vehicle.md):
            # it holds a point one time constant of its speed ahead, at gain 1 / BRAKE_TAU.
            self._braking = False
            self._hold_enu[:2] = self.pos_enu[:2] + self.vel_enu[:2] * BRAKE_TAU
        if mode.behaviour is Behaviour.RTL:
            self._rtl_loiter_end = None
            self._rtl_up = float(self.pos_enu[2])
            if self.flavour == "ardupilot":
                rtl_height = min(self.param("RTL_ALT") / 100.0, self.config.max_altitude)
                self._rtl_up = max(self._rtl_up, float(self.home_enu[2]) + rtl_height)
        if (
            mode.behaviour is Behaviour.TAKEOFF
            and self.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND
        ):
            self._takeoff_up = float(self.home_enu[2] + self.param("MIS_TAKEOFF_ALT"))
            self.landed_state = MAV.MAV_LANDED_STATE_TAKEOFF
            self._flew = True
        if mode.behaviour is Behaviour.LAND and self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        self._event(MAV.MAV_SEVERITY_INFO, f"Mode {mode.name}")
        self._outbox.append(self.heartbeat())

    def _arm(self) -> None:
        self.armed = True
        self._armed_time = self.now
        self._flew = False
        self._landed_time = None
        self._touchdown_time = None
        self._hold_enu = self.pos_enu.copy()
        if self.flavour == "ardupilot":
            # ArduCopter sets home where it arms and announces it (the EKF origin stays).
            self.home_enu = self.pos_enu.copy()
            self._event(MAV.MAV_SEVERITY_INFO, "Arming motors")
            self._outbox.append(self._home_position())
        else:
            self._event(MAV.MAV_SEVERITY_INFO, "Armed")
        self._outbox.append(self.heartbeat())

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._setpoint_vel_enu = None
        self._setpoint_pos_enu = None
        text = "Disarming motors" if self.flavour == "ardupilot" else f"Disarmed ({why})"
        self._event(MAV.MAV_SEVERITY_INFO, text)
        self._outbox.append(self.heartbeat())

    def update(
        self,
        now: float,
        pos_enu: FloatArray,
        vel_enu: FloatArray,
        ground_up: float,
        lla: tuple[float, float, float] | None = None,
    ) -> None:
        """Take the vehicle's true state after a physics tick and run the state machine.

        ``lla`` is ``pos_enu`` already converted to (lat, lon, alt) from the mission's
        origin, when the caller converted every vehicle at once; else it is converted when
        a position message needs it."""
        dt = max(0.0, now - self.now)
        self.now = now
        self._pos_lla = lla
        self.pos_enu = np.asarray(pos_enu, dtype=np.float64).copy()
        self.vel_enu = np.asarray(vel_enu, dtype=np.float64).copy()
        self.ground_up = float(ground_up)
        if self.armed:
            self.battery = max(0.0, self.battery - BATTERY_DRAIN_PER_S * dt)
        near_ground = self.height <= ON_GROUND_TOLERANCE
        touched_down = near_ground and abs(self.vel_enu[2]) < TOUCHDOWN_SPEED
        state = self.landed_state
        if not self.armed:
            # Motors off: on the ground, or falling to it (a forced disarm or a crash).
            if near_ground and state != MAV.MAV_LANDED_STATE_ON_GROUND:
                self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
                self._landed_time = now
        elif state == MAV.MAV_LANDED_STATE_TAKEOFF:
            if not self._flies_takeoff(self.mode):
                self._end_takeoff()
            elif self.pos_enu[2] >= self._takeoff_up - ARRIVED_TOLERANCE:
                self.landed_state = MAV.MAV_LANDED_STATE_IN_AIR
                self._event(MAV.MAV_SEVERITY_INFO, "Takeoff complete")
                if self.flavour == "px4" and self.mode.behaviour is Behaviour.TAKEOFF:
                    self._switch(self._modes[_MODE_FOR["px4"]["hold"]])
                self._hold_enu = self.pos_enu.copy()
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.LAND:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.RTL:
            offset = self.home_enu[:2] - self.pos_enu[:2]
            stopped = float(np.hypot(*self.vel_enu[:2])) < PILOT_STOPPED
            if float(np.hypot(*offset)) <= RTL_HOME_RADIUS:
                self._hold_enu = np.array([*self.home_enu[:2], self.pos_enu[2]])
                if self._rtl_loiter_end is None and stopped:
                    # ArduCopter waits RTL_LOIT_TIME over home before it descends.
                    ardupilot = self.flavour == "ardupilot"
                    loiter = self.param("RTL_LOIT_TIME") / 1000.0 if ardupilot else 0.0
                    self._rtl_loiter_end = now + loiter
                if self._rtl_loiter_end is not None and now >= self._rtl_loiter_end:
                    self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and near_ground and self.vel_enu[2] <= 0:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_LANDING and touched_down:
            if self._touchdown_time is None:
                self._touchdown_time = now
            # ArduCopter's land detector wants a second on the ground (PX4 here: at once).
            detect = LAND_DETECT_S if self.flavour == "ardupilot" else 0.0
            if now - self._touchdown_time >= detect:
                self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
                self._landed_time = now
                self._event(MAV.MAV_SEVERITY_INFO, "Landed")
        elif (
            state == MAV.MAV_LANDED_STATE_ON_GROUND
            and self.armed
            and not near_ground
            and self.mode.behaviour is Behaviour.GUIDED
        ):
            self.landed_state = MAV.MAV_LANDED_STATE_IN_AIR
            self._flew = True
        if self.landed_state != MAV.MAV_LANDED_STATE_LANDING:
            self._touchdown_time = None
        flying = self.armed and self.landed_state == MAV.MAV_LANDED_STATE_IN_AIR
        # The throttle stick moves the held altitude; centred, the climb brakes to a stop
        # and the altitude where it stopped is held (it does not fly back).
        self._pilot_moving = (
            flying
            and self.mode.pilot
            and (self._pilot_climb() != 0.0 or abs(float(self.vel_enu[2])) > PILOT_STOPPED)
        )
        if self._pilot_moving:
            self._hold_enu[2] = self.pos_enu[2]
        if self._braking:
            # Until the shaped command has come to rest, so that the hold does not pull back.
            if float(np.hypot(*self._command_enu[:2])) < BRAKED:
                self._braking = False
            self._hold_enu[:2] = self.pos_enu[:2]
        self._check_timeouts()
        self._auto_disarm()
        self._boot_events()
        target = self._velocity_target()
        if not self.armed:
            self._targets.clear()  # motors off: nothing lags (a crash falls at once)
        self._command_enu = self._shape(self._lagged(target) if self.armed else target, dt)
        self._check_fence()

    def _check_fence(self) -> None:
        """The autopilot's own geofence (sim_vehicle.fence): its texts and breach action."""
        response = self.fence.check(
            self.now,
            self.param,
            self.pos_enu,
            self.home_enu,
            armed=self.armed,
            on_ground=self.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND,
            landing=self.mode.behaviour is Behaviour.LAND
            or self.landed_state == MAV.MAV_LANDED_STATE_LANDING,
        )
        for severity, text in response.texts:
            self._event(severity, text)
        if response.mode is not None:
            self._switch(self._modes[response.mode])
        if response.disarm and self.armed:
            self._disarm("geofence")

    def _check_timeouts(self) -> None:
        if self.mode.behaviour is not Behaviour.GUIDED or self._streaming():
            return
        if self.flavour == "px4":
            if self.armed and self._last_setpoint_time > -math.inf:
                self._event(MAV.MAV_SEVERITY_WARNING, "Offboard lost: hold")
                self._switch(self._modes[_MODE_FOR["px4"]["hold"]])
        elif self._setpoint_vel_enu is not None and self._setpoint_vel_enu.any():
            # ArduCopter: a velocity setpoint older than GUID_TIMEOUT becomes zero velocity
            # (it brakes and stays where it stopped, it does not fly back).
            self._setpoint_vel_enu = np.zeros(3)

    def _auto_disarm(self) -> None:
        if not self.armed or self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND:
            return
        if self._flew and self._landed_time is not None:
            delay = LAND_DISARM_S if self.flavour == "ardupilot" else self.param("COM_DISARM_LAND")
            if self.now - self._landed_time >= delay:
                self._disarm("landed")
                # ArduCopter stays in LAND/RTL (the client picks the next mode); here PX4
                # goes back to its start mode so it can arm again (not checked on real PX4).
                if self.flavour == "px4" and self.mode.behaviour in (Behaviour.LAND, Behaviour.RTL):
                    self._switch(self._modes[_MODE_FOR[self.flavour]["initial"]])
            return
        if not self._flew:
            delay = (
                self.param("DISARM_DELAY")
                if self.flavour == "ardupilot"
                else self.param("COM_DISARM_PRFLT")
            )
            if delay > 0 and self.now - self._armed_time >= delay:
                self._disarm("not flown")

    @property
    def velocity_setpoint_enu(self) -> FloatArray:
        """(3,) ENU m/s the vehicle's controllers ask for now, before ArduCopter's
        acceleration and jerk limits (``velocity_command_enu`` is what the physics gets)."""
        return self._velocity_target()

    @property
    def velocity_command_enu(self) -> FloatArray:
        """(3,) ENU m/s for the physics: ArduCopter's setpoint shaped to its position
        controller's acceleration and jerk limits (WPNAV_ACCEL, WPNAV_ACCEL_Z, PSC_JERK_*),
        as of the last ``update``; PX4's setpoint as it is."""
        if self.flavour == "ardupilot":
            return self._command_enu.copy()
        return self._velocity_target()

    def _velocity_target(self) -> FloatArray:
        zero = np.zeros(3)
        if not self.armed:
            # Motors off: a vehicle in the air drops (at the world's limits).
            if self.height > ON_GROUND_TOLERANCE:
                return np.array([0.0, 0.0, -self.config.max_speed])
            return zero
        state = self.landed_state
        if state == MAV.MAV_LANDED_STATE_ON_GROUND and not self._guided_climb():
            return zero
        behaviour = self.mode.behaviour
        limit = self.horizontal_speed_limit
        if state == MAV.MAV_LANDED_STATE_TAKEOFF:
            return self._takeoff_velocity(limit)
        if behaviour is Behaviour.LAND or state == MAV.MAV_LANDED_STATE_LANDING:
            hold = self._toward(self._hold_enu, limit, self._land_speed)
            return np.array([hold[0], hold[1], -self._land_speed])
        if behaviour is Behaviour.RTL:
            if self.flavour == "ardupilot" and self.pos_enu[2] < self._rtl_up - ARRIVED_TOLERANCE:
                # ArduCopter climbs to RTL_ALT first, straight up, then flies home.
                climb = np.array([self._hold_enu[0], self._hold_enu[1], self._rtl_up])
                return self._toward(climb, limit, self._climb_speed, share=1.0)
            home = np.array([self.home_enu[0], self.home_enu[1], self._rtl_up])
            return self._toward(home, self._rtl_speed(limit), self._climb_speed, share=1.0)
        if behaviour is Behaviour.GUIDED:
            if self._setpoint_vel_enu is not None:
                return _limit(self._setpoint_vel_enu, limit, self._climb_speed)
            if self._setpoint_pos_enu is not None:
                return self._toward(self._setpoint_pos_enu, limit, self._climb_speed)
        hold = self._toward(self._hold_enu, limit, self._climb_speed)
        if self._braking:
            hold[:2] = 0.0
        elif self.flavour == "ardupilot" and self.mode.name == "BRAKE":
            hold[:2] = (self._hold_enu[:2] - self.pos_enu[:2]) / BRAKE_TAU
        if self.mode.pilot and self._pilot_moving:
            hold[2] = self._pilot_climb()
        return hold

    def _takeoff_velocity(self, limit: float) -> FloatArray:
        """The NAV_TAKEOFF climb. ArduCopter stays on the ground while its motors spool up
        after arming and its throttle ramps (measured: lift-off 4.1 s after arming, or
        1.8 s after the command when armed long enough), then climbs toward the height
        as any position target (``_toward``: 1.8 m/s at most on a 5 m takeoff, as
        measured)."""
        target = np.array([self._hold_enu[0], self._hold_enu[1], self._takeoff_up])
        if self.flavour != "ardupilot":
            return self._toward(target, limit, self._climb_speed)
        lift_off = max(self._takeoff_time, self._armed_time + SPOOL_UP_S) + TAKEOFF_RAMP_S
        if self.now < lift_off:
            return np.zeros(3)
        return self._toward(target, limit, self._climb_speed)

    def _rtl_speed(self, limit: float) -> float:
        if self.flavour == "ardupilot" and self.param("RTL_SPEED") > 0:
            return min(limit, self.param("RTL_SPEED") / 100.0)
        return limit

    def _pilot_climb(self) -> float:
        """ArduCopter's climb rate from the throttle stick in a pilot mode, m/s: the RC
        override (from MAV_GCS_SYSID, for RC_OVERRIDE_TIME) or the RC's own stick."""
        if self.flavour != "ardupilot":
            return 0.0
        fresh = self.now - self._rc_time <= self.param("RC_OVERRIDE_TIME")
        throttle = self._rc_throttle if fresh else self.config.rc_throttle
        dead = self.param("THR_DZ")
        up = self.param("PILOT_SPEED_UP") / 100.0
        down = (self.param("PILOT_SPEED_DN") or self.param("PILOT_SPEED_UP")) / 100.0
        span = max(1.0, 500.0 - dead)
        if throttle > 1500 + dead:
            return min(up, (throttle - 1500 - dead) / span * up)
        if throttle < 1500 - dead:
            return -min(down, (1500 - dead - throttle) / span * down)
        return 0.0

    def _toward(
        self, target_enu: FloatArray, horizontal: float, vertical: float, share: float = 0.5
    ) -> FloatArray:
        """Velocity toward a position: ArduCopter's square-root controller, which plans
        with ``share`` of its acceleration and jerk limits so that the jerk-limited
        velocity (``_shape``) arrives without overshoot (half, as AC_PosControl's
        shape_pos_vel_accel, for holds and the takeoff; all of it for RTL's legs, as its
        waypoint planner brakes at WPNAV_ACCEL); P = 1 near the target. PX4 here: P = 1."""
        if self.flavour != "ardupilot":
            return _toward(self.pos_enu, target_enu, horizontal, vertical)
        error = target_enu - self.pos_enu
        out = np.zeros(3)
        distance = float(np.hypot(error[0], error[1]))
        accel_xy, accel_z = self._accel_xy, self._accel_z
        gain_xy = min(HOLD_GAIN, share * self.param("PSC_JERK_XY") / accel_xy)
        gain_z = min(HOLD_GAIN, share * self.param("PSC_JERK_Z") / accel_z)
        if distance > 0:
            speed = _sqrt_controller(distance, gain_xy, share * accel_xy)
            out[:2] = error[:2] * min(speed, horizontal) / distance
        climb = _sqrt_controller(float(error[2]), gain_z, share * accel_z)
        out[2] = float(np.clip(climb, -vertical, vertical))
        return out

    @property
    def _accel_xy(self) -> float:
        return min(self.param("WPNAV_ACCEL") / 100.0, self.config.max_accel)

    @property
    def _accel_z(self) -> float:
        # The pilot's modes climb and sink at PILOT_ACCEL_Z, the autopilot's at WPNAV_ACCEL_Z.
        name = "PILOT_ACCEL_Z" if self.mode.pilot else "WPNAV_ACCEL_Z"
        return min(self.param(name) / 100.0, self.config.max_accel)

    def _lagged(self, target_enu: FloatArray) -> FloatArray:
        """The target of RESPONSE_LAG_S ago: ArduCopter's setpoint-to-motion latency."""
        targets = self._targets
        targets.append((self.now, target_enu))
        while len(targets) > 1 and targets[1][0] <= self.now - RESPONSE_LAG_S:
            targets.popleft()
        return targets[0][1]

    def _shape(self, target_enu: FloatArray, dt: float) -> FloatArray:
        """ArduCopter's jerk-limited path from the last command to ``target_enu``: the
        acceleration moves toward the square-root controller's demand at PSC_JERK_*,
        within WPNAV_ACCEL (horizontal, as a vector) and WPNAV_ACCEL_Z (vertical)."""
        if self.flavour != "ardupilot" or dt <= 0:
            return self._command_enu
        if not self.armed or self.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND:
            self._command_acc_enu = np.zeros(3)
            return target_enu.copy()
        velocity = self._command_enu.copy()
        accel = self._command_acc_enu.copy()
        jerk_xy, jerk_z = self.param("PSC_JERK_XY"), self.param("PSC_JERK_Z")
        accel_xy, accel_z = self._accel_xy, self._accel_z
        error = target_enu[:2] - velocity[:2]
        size = float(np.hypot(*error))
        demand = np.zeros(2)
        if size > 0:
            wanted = _sqrt_controller(size, jerk_xy / accel_xy, jerk_xy)
            demand = error / size * min(accel_xy, wanted)
        change = demand - accel[:2]
        change_size = float(np.hypot(*change))
        if change_size > jerk_xy * dt:
            change *= jerk_xy * dt / change_size
        accel[:2] += change
        wanted_z = _sqrt_controller(float(target_enu[2] - velocity[2]), jerk_z / accel_z, jerk_z)
        demand_z = float(np.clip(wanted_z, -accel_z, accel_z))
        accel[2] += float(np.clip(demand_z - accel[2], -jerk_z * dt, jerk_z * dt))
        velocity += accel * dt
        if self.mode.name == "BRAKE":
            velocity[:2], accel[:2] = target_enu[:2], 0.0
        self._command_acc_enu = accel
        return velocity

    def _guided_climb(self) -> bool:
        """PX4 OFFBOARD lifts off an armed vehicle whose setpoint climbs."""
        if self.flavour != "px4" or self.mode.behaviour is not Behaviour.GUIDED:
            return False
        sp = self._setpoint_vel_enu
        return sp is not None and sp[2] > 0

    # ----------------------------------------------------------------- telemetry

    def outbox(self, now: float, channel: int = CHANNELS[0]) -> list[Message]:
        """Everything to send now for a vehicle with links on one channel only: the
        events, then that channel's telemetry that is due."""
        return self.events(now) + self.due(now, channel)

    def events(self, now: float) -> list[Message]:
        """What goes to every link of every channel now: events (mode changes, STATUSTEXT,
        confirmed parameters), and home and the EKF origin once they are known."""
        self.now = now
        out, self._outbox = self._outbox, []
        if not self._home_sent and self.home_set:
            # ArduPilot and PX4 both announce home and the EKF origin once they have them.
            self._home_sent = True
            out += [self._home_position(), self._gps_global_origin()]
        return out

    def due(self, now: float, channel: int) -> list[Message]:
        """The telemetry due now on ``channel`` at its stream rates."""
        self.now = now
        out: list[Message] = []
        started = self.telemetry_started
        next_due = self._next_due[channel]
        for msg_id, rate in self._rates[channel].items():
            if rate <= 0 or not self._available(msg_id):
                continue
            if not started and msg_id not in BOOT_MESSAGES:
                continue
            when = next_due.get(msg_id, now)
            if now + 1e-9 >= when:
                out.append(self._builders[msg_id]())
                # Never fall behind by more than one period after a stall.
                next_due[msg_id] = max(when + 1.0 / rate, now)
        return out

    def _boot_events(self) -> None:
        """ArduCopter's start-up texts when their time comes, and its pre-arm report: the
        first reason the checks fail, every 30 s and whenever they begin to fail."""
        while self._boot_texts_due and self.now >= self._boot_texts_due[0][0]:
            self._event(MAV.MAV_SEVERITY_INFO, self._boot_texts_due.pop(0)[1])
        if self.flavour != "ardupilot" or self.armed or not self.telemetry_started:
            return
        reasons = self.prearm_failures()
        if reasons and (self._prearm_passed or self.now - self._prearm_report_time >= 30.0):
            self._event(MAV.MAV_SEVERITY_CRITICAL, f"PreArm: {reasons[0]}")
            self._prearm_report_time = self.now
        self._prearm_passed = not reasons

    def _event(self, severity: int, text: str) -> None:
        self._outbox.append(self.mav.statustext_encode(severity, text[:50].encode()))
        # Nobody may be listening (outbox is only drained while a link is up): keep the last.
        del self._outbox[:-OUTBOX_LIMIT]

    def _time_boot_ms(self) -> int:
        return int(self.now * 1000) & 0xFFFFFFFF

    def _amsl(self, up: float) -> float:
        return self.config.origin[2] + float(up)

    def _geodetic(self, pos_enu: FloatArray) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.config.origin
        lat, lon, alt = pymap3d.enu2geodetic(
            float(pos_enu[0]), float(pos_enu[1]), float(pos_enu[2]), lat0, lon0, alt0
        )
        return float(lat), float(lon), float(alt)

    def _position_lla(self) -> tuple[float, float, float]:
        """The vehicle's own (lat, lon, alt), converted once per update."""
        if self._pos_lla is None:
            self._pos_lla = self._geodetic(self.pos_enu)
        return self._pos_lla

    def heartbeat(self) -> Message:
        """HEARTBEAT with this flavour's mode encoding and the armed bit."""
        base = CUSTOM_MODE_ENABLED | (SAFETY_ARMED if self.armed else 0)
        status = MAV.MAV_STATE_ACTIVE if self.armed else MAV.MAV_STATE_STANDBY
        if self.crashed:
            status = MAV.MAV_STATE_EMERGENCY
        return self.mav.heartbeat_encode(
            MAV.MAV_TYPE_QUADROTOR,
            HEARTBEAT_AUTOPILOT[self.flavour],
            base,
            self.mode.custom_mode,
            status,
            3,
        )

    def _sys_status(self) -> Message:
        enabled = SENSORS_PRESENT
        if self.flavour == "ardupilot" and not self.param("FENCE_ENABLE"):
            enabled &= ~SENSOR_GEOFENCE
        health = SENSORS_PRESENT
        if not self.gps_fixed:
            health &= ~SENSOR_GPS
        if not self.armed and self.prearm_failures():
            health &= ~SENSOR_PREARM
        if self.fence.breaches:
            health &= ~SENSOR_GEOFENCE
        voltage = BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * self.battery
        current = 1500 if self.armed else 50  # cA
        return self.mav.sys_status_encode(
            SENSORS_PRESENT,
            enabled,
            health,
            200,
            int(voltage * 1000),
            current,
            round(self.battery * 100),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _gps_raw_int(self) -> Message:
        if not self.gps_fixed:
            return self.mav.gps_raw_int_encode(
                int(self.now * 1e6), MAV.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 0, 0
            )
        lat, lon, alt = self._position_lla()
        speed = float(np.hypot(self.vel_enu[0], self.vel_enu[1]))
        cog = math.degrees(math.atan2(self.vel_enu[0], self.vel_enu[1])) % 360 if speed > 0.1 else 0
        return self.mav.gps_raw_int_encode(
            int(self.now * 1e6),
            MAV.GPS_FIX_TYPE_3D_FIX,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            80,
            120,
            round(speed * 100),
            round(cog * 100),
            16,
        )

    def _system_time(self) -> Message:
        unix_us = round((self._boot_unix + self.now) * 1e6)
        return self.mav.system_time_encode(unix_us, self._time_boot_ms())

    def _timesync_request(self) -> Message:
        return self.mav.timesync_encode(0, round(self.now * 1e9))

    def _attitude(self) -> Message:
        return self.mav.attitude_encode(self._time_boot_ms(), 0.0, 0.0, _wrap(self.yaw), 0, 0, 0)

    def _local_position_ned(self) -> Message:
        pos_ned = enu_to_ned(self.pos_enu - self.origin_enu)
        vel_ned = enu_to_ned(self.vel_enu)
        return self.mav.local_position_ned_encode(self._time_boot_ms(), *pos_ned, *vel_ned)

    def _global_position_int(self) -> Message:
        if self.flavour == "ardupilot" and not self.gps_fixed:
            # ArduPilot streams it from boot, at lat = lon = 0 until the GPS has a fix.
            return self.mav.global_position_int_encode(self._time_boot_ms(), *[0] * 8)
        lat, lon, alt = self._position_lla()
        vel_ned = enu_to_ned(self.vel_enu)
        return self.mav.global_position_int_encode(
            self._time_boot_ms(),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            round((self.pos_enu[2] - self.home_enu[2]) * 1000),
            *(round(v * 100) for v in vel_ned),
            round(math.degrees(self.yaw) % 360 * 100),
        )

    def _home_position(self) -> Message:
        lat, lon, alt = self._geodetic(self.home_enu)
        return self.mav.home_position_encode(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.now * 1e6),
        )

    def _gps_global_origin(self) -> Message:
        lat, lon, alt = self._geodetic(self.origin_enu)
        return self.mav.gps_global_origin_encode(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), int(self.now * 1e6)
        )

    def _extended_sys_state(self) -> Message:
        return self.mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _battery_status(self) -> Message:
        voltage_mv = int(
            (BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * self.battery) * 1000
        )
        cells = [voltage_mv // 4] * 4 + [65535] * 6
        return self.mav.battery_status_encode(
            0,
            MAV.MAV_BATTERY_FUNCTION_ALL,
            MAV.MAV_BATTERY_TYPE_LIPO,
            2500,
            cells,
            1500 if self.armed else 50,
            -1,
            -1,
            round(self.battery * 100),
        )

    def _autopilot_version(self) -> Message:
        capabilities = (
            MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
        )
        if self.flavour == "px4":
            capabilities |= MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        else:
            capabilities |= MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        # Version words: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL.
        version = (
            (1 << 24 | 15 << 16 | 0 << 8 | 255)
            if self.flavour == "px4"
            else (4 << 24 | 6 << 16 | 255)
        )
        return self.mav.autopilot_version_encode(
            capabilities,
            version,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            self.system_id,
        )


def ned_to_enu(vec_ned: FloatArray) -> FloatArray:
    """(3,) north-east-down to east-north-up."""
    return np.array([vec_ned[1], vec_ned[0], -vec_ned[2]], dtype=np.float64)


def enu_to_ned(vec_enu: FloatArray) -> tuple[float, float, float]:
    """(3,) east-north-up to north-east-down, as plain floats for a message."""
    return float(vec_enu[1]), float(vec_enu[0]), float(-vec_enu[2])


def _rotate(north_east: FloatArray, yaw: float) -> FloatArray:
    """Body (forward, right) to (north, east) for a heading ``yaw`` (radians)."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, right = north_east
    return np.array([c * fwd - s * right, s * fwd + c * right])


def _int_param(value: float, default: int = 0) -> int:
    """A command parameter that carries an integer; NaN (MAVSDK sends it for "unused")
    and infinities read as ``default``."""
    return round(value) if math.isfinite(value) else default


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _limit(vel_enu: FloatArray, horizontal: float, vertical: float) -> FloatArray:
    """Velocity with its horizontal norm and vertical part capped."""
    out = np.array(vel_enu, dtype=np.float64)
    speed = float(np.hypot(out[0], out[1]))
    if speed > horizontal:
        out[:2] *= horizontal / speed
    out[2] = float(np.clip(out[2], -vertical, vertical))
    return out


def _sqrt_controller(error: float, gain: float, accel: float) -> float:
    """ArduPilot's square-root controller: ``gain * error`` near zero; further out the
    response that brakes to zero at ``accel`` exactly (sign of ``error``)."""
    linear = accel / gain**2
    size = abs(error)
    if size <= linear:
        return error * gain
    return math.copysign(math.sqrt(2.0 * accel * (size - linear / 2.0)), error)


def _toward(
    pos_enu: FloatArray, target_enu: FloatArray, horizontal: float, vertical: float
) -> FloatArray:
    """A proportional position controller's velocity toward ``target_enu``, capped."""
    return _limit(HOLD_GAIN * (target_enu - pos_enu), horizontal, vertical)
