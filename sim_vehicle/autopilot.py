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

from sim_vehicle._arrays import FloatArray

__all__ = [
    "ARDUCOPTER_MODES",
    "DEFAULT_RATES",
    "MODES",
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


ARDUCOPTER_MODES = (
    ModeInfo("STABILIZE", 0, Behaviour.HOLD),
    ModeInfo("GUIDED", 4, Behaviour.GUIDED),
    ModeInfo("LOITER", 5, Behaviour.HOLD),
    ModeInfo("RTL", 6, Behaviour.RTL, armable=False),
    ModeInfo("LAND", 9, Behaviour.LAND, armable=False),
    ModeInfo("POSHOLD", 16, Behaviour.HOLD),
    # MAVSDK 4.1's offboard.stop() asks an ArduCopter for BRAKE (seen on the wire here).
    ModeInfo("BRAKE", 17, Behaviour.HOLD, armable=False),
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
            "FENCE_ENABLE": (0, INT8),
            "FENCE_TYPE": (7, INT8),
            "FENCE_ACTION": (1, INT8),
            "FENCE_ALT_MAX": (100.0, REAL32),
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
"""Not sent, and not given on request, before the position estimate is good."""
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
    """Vehicle seconds from boot to a 3D GPS fix (ArduCopter SITL here: about 10 s)."""
    ekf_delay: float = 0.0
    """Vehicle seconds from boot until the position estimate is good (at least
    ``gps_delay``; ArduCopter SITL here: pre-arm healthy ~24 s, EKF on GPS ~41 s). Until
    then no position messages, no home, and arming is refused."""
    boot_unix_time: float | None = None
    """Wall-clock (UNIX) seconds at boot for SYSTEM_TIME; None: the time of construction."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id: expected 1..255, got {self.system_id}")
        for name in ("gps_delay", "ekf_delay"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected seconds >= 0, got {value}")
        if self.flavour not in MODES:
            raise ValueError(f"flavour: expected px4 or ardupilot, got {self.flavour!r}")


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
        self._flew = False
        self._outbox: list[Message] = []
        self._rates: dict[int, dict[int, float]] = {
            channel: dict(DEFAULT_RATES[self.flavour]) for channel in CHANNELS
        }
        """Per channel: message id -> Hz."""
        self._next_due: dict[int, dict[int, float]] = {channel: {} for channel in CHANNELS}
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
        self.pos_enu = self.home_enu.copy()
        self.vel_enu = np.zeros(3)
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
        """The position estimate is good (GPS fixed and ``ekf_delay`` passed): position
        messages and home go out, and the vehicle may arm."""
        return self.gps_fixed and self.now >= self.config.ekf_delay

    def _not_ready_text(self) -> str:
        if self.flavour == "ardupilot":
            return (
                "PreArm: GPS 1: Bad fix" if not self.gps_fixed else "PreArm: Need Position Estimate"
            )
        return (
            "Preflight Fail: GPS fix not found"
            if not self.gps_fixed
            else ("Preflight Fail: No valid position estimate")
        )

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
        }.get(kind)
        if handler is None:
            if kind != "HEARTBEAT":
                self.counters.unhandled += 1
            return []
        handler(msg)
        return self._replies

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
            if self.crashed:
                self._event(MAV.MAV_SEVERITY_CRITICAL, "PreArm: crashed, reset the vehicle")
                return MAV.MAV_RESULT_DENIED
            if not self.position_ok:
                self._event(MAV.MAV_SEVERITY_CRITICAL, self._not_ready_text())
                return MAV.MAV_RESULT_DENIED
            if self.landed_state != MAV.MAV_LANDED_STATE_ON_GROUND:
                return MAV.MAV_RESULT_DENIED
            if not self.mode.armable and not force:
                self._event(MAV.MAV_SEVERITY_CRITICAL, f"Arm: mode {self.mode.name} not armable")
                return MAV.MAV_RESULT_DENIED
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
            rates[msg_id] = DEFAULT_RATES[self.flavour].get(msg_id, 0.0)
        else:
            rates[msg_id] = 1e6 / interval_us
        self._next_due[self._channel].pop(msg_id, None)
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, params: tuple[float, ...], msg: Message) -> int:
        msg_id = _int_param(params[0], -1)
        builder = self._builders.get(msg_id)
        if builder is None:
            return MAV.MAV_RESULT_DENIED
        if msg_id in NEEDS_POSITION and not self.position_ok:
            return MAV.MAV_RESULT_FAILED  # no home or position yet, as both autopilots say
        self._replies.append(builder())
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, params: tuple[float, ...], msg: Message) -> int:
        self._replies.append(self._autopilot_version())
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, params: tuple[float, ...], msg: Message) -> int:
        if not self.position_ok:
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
        self._outbox.append(self._param_value(name))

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
            base = self.pos_enu if frame != MAV.MAV_FRAME_LOCAL_NED else self.home_enu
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
        if not mask & IGNORE_YAW and math.isfinite(yaw):
            self.yaw = float(yaw)

    def _streaming(self) -> bool:
        return self.now - self._last_setpoint_time <= self._setpoint_timeout

    # ------------------------------------------------------------ state machine

    def _switch(self, mode: ModeInfo) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self._hold_enu = self._stopping_point()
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
        self._hold_enu = self.pos_enu.copy()
        self._event(MAV.MAV_SEVERITY_INFO, "Armed")
        self._outbox.append(self.heartbeat())

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._setpoint_vel_enu = None
        self._setpoint_pos_enu = None
        self._event(MAV.MAV_SEVERITY_INFO, f"Disarmed ({why})")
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
            if self.pos_enu[2] >= self._takeoff_up - ARRIVED_TOLERANCE:
                self.landed_state = MAV.MAV_LANDED_STATE_IN_AIR
                self._event(MAV.MAV_SEVERITY_INFO, "Takeoff complete")
                if self.flavour == "px4" and self.mode.behaviour is Behaviour.TAKEOFF:
                    self._switch(self._modes[_MODE_FOR["px4"]["hold"]])
                self._hold_enu = self.pos_enu.copy()
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.LAND:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.RTL:
            offset = self.home_enu[:2] - self.pos_enu[:2]
            if float(np.hypot(*offset)) <= RTL_HOME_RADIUS:
                self._hold_enu = np.array([*self.home_enu[:2], self.pos_enu[2]])
                self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and near_ground and self.vel_enu[2] <= 0:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_LANDING and touched_down:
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
        self._check_timeouts()
        self._auto_disarm()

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
            delay = 0.0 if self.flavour == "ardupilot" else self.param("COM_DISARM_LAND")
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
        """(3,) ENU m/s the vehicle's controllers ask of the physics now."""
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
            target = np.array([self._hold_enu[0], self._hold_enu[1], self._takeoff_up])
            return _toward(self.pos_enu, target, limit, self._climb_speed)
        if behaviour is Behaviour.LAND or state == MAV.MAV_LANDED_STATE_LANDING:
            hold = _toward(self.pos_enu, self._hold_enu, limit, self._land_speed)
            return np.array([hold[0], hold[1], -self._land_speed])
        if behaviour is Behaviour.RTL:
            home = np.array([self.home_enu[0], self.home_enu[1], self.pos_enu[2]])
            return _toward(self.pos_enu, home, limit, self._climb_speed)
        if behaviour is Behaviour.GUIDED:
            if self._setpoint_vel_enu is not None:
                return _limit(self._setpoint_vel_enu, limit, self._climb_speed)
            if self._setpoint_pos_enu is not None:
                return _toward(self.pos_enu, self._setpoint_pos_enu, limit, self._climb_speed)
        return _toward(self.pos_enu, self._hold_enu, limit, self._climb_speed)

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
        if not self._home_sent and self.position_ok:
            # ArduPilot and PX4 both announce home and the EKF origin once they have them.
            self._home_sent = True
            out += [self._home_position(), self._gps_global_origin()]
        return out

    def due(self, now: float, channel: int) -> list[Message]:
        """The telemetry due now on ``channel`` at its stream rates."""
        self.now = now
        out: list[Message] = []
        ready = self.position_ok
        next_due = self._next_due[channel]
        for msg_id, rate in self._rates[channel].items():
            if rate <= 0 or (not ready and msg_id in NEEDS_POSITION):
                continue
            when = next_due.get(msg_id, now)
            if now + 1e-9 >= when:
                out.append(self._builders[msg_id]())
                # Never fall behind by more than one period after a stall.
                next_due[msg_id] = max(when + 1.0 / rate, now)
        return out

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
        if not self.position_ok:
            health &= ~SENSOR_PREARM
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
        pos_ned = enu_to_ned(self.pos_enu - self.home_enu)
        vel_ned = enu_to_ned(self.vel_enu)
        return self.mav.local_position_ned_encode(self._time_boot_ms(), *pos_ned, *vel_ned)

    def _global_position_int(self) -> Message:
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
        lat, lon, alt = self._geodetic(self.home_enu)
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


def _toward(
    pos_enu: FloatArray, target_enu: FloatArray, horizontal: float, vertical: float
) -> FloatArray:
    """A proportional position controller's velocity toward ``target_enu``, capped."""
    return _limit(HOLD_GAIN * (target_enu - pos_enu), horizontal, vertical)
