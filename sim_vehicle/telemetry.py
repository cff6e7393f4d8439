"""The telemetry the vehicle sends: one builder per message, from its true state.

HEARTBEAT with the flavour's mode encoding, SYS_STATUS with its sensor bits, GPS,
attitude, local and global position, home and the EKF origin, the battery,
AUTOPILOT_VERSION, SYSTEM_TIME, TIMESYNC, and the wind estimate in each autopilot's own
message (ArduPilot WIND, PX4 WIND_COV). When each goes out is sim_vehicle.streams'.
Geodetic positions come from ``pymap3d``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import pymap3d  # type: ignore[import-untyped]  # ships no type hints
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import AutopilotConfig, Message
from sim_vehicle.frames import enu_to_ned
from sim_vehicle.modes import CUSTOM_MODE_ENABLED
from sim_vehicle.startup import StartUp
from swarm_common.arrays import FloatArray

__all__ = [
    "BATTERY_EMPTY_V",
    "BATTERY_FULL_V",
    "HEARTBEAT_AUTOPILOT",
    "SENSORS_PRESENT",
    "Telemetry",
]

MAV = mavlink
HEARTBEAT_AUTOPILOT = {"px4": MAV.MAV_AUTOPILOT_PX4, "ardupilot": MAV.MAV_AUTOPILOT_ARDUPILOTMEGA}

# HEARTBEAT.base_mode bit (CUSTOM_MODE_ENABLED is the modes').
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

BATTERY_FULL_V = 16.8
BATTERY_EMPTY_V = 14.0


class Telemetry(StartUp):
    """Builds every message the vehicle streams or gives on request."""

    def __init__(self, config: AutopilotConfig) -> None:
        super().__init__(config)
        self._boot_unix = (
            time.time() if config.boot_unix_time is None else float(config.boot_unix_time)
        )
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
            MAV.MAVLINK_MSG_ID_WIND: self._wind,
            MAV.MAVLINK_MSG_ID_WIND_COV: self._wind_cov,
        }
        """Message id -> its builder, for the streams and MAV_CMD_REQUEST_MESSAGE."""

    def _on_timesync(self, msg: Message) -> None:
        # A request (tc1 = 0) is answered with this vehicle's clock in ns and the asker's
        # ts1 echoed; answers to this vehicle's own requests need nothing done here.
        if msg.tc1 == 0:
            self._replies.append(self.mav.timesync_encode(round(self.now * 1e9), msg.ts1))

    def _geodetic(self, pos_enu: FloatArray) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.config.origin
        lat, lon, alt = pymap3d.enu2geodetic(
            float(pos_enu[0]), float(pos_enu[1]), float(pos_enu[2]), lat0, lon0, alt0
        )
        return float(lat), float(lon), float(alt)

    def _position_lla(self) -> tuple[float, float, float]:
        """The vehicle's own (lat, lon, alt), converted once per update (by the caller's
        function where the update brought one)."""
        lla = self._pos_lla
        if lla is None:
            lla = self._geodetic(self.pos_enu)
        elif callable(lla):
            lla = lla()
        self._pos_lla = lla
        return lla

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

    def _wind_ned(self) -> FloatArray:
        return np.array(enu_to_ned(np.zeros(3) if self.wind_enu is None else self.wind_enu))

    def _wind(self) -> Message:
        """ArduCopter's WIND (GCS_MAVLINK_Copter::send_wind): ``direction`` the degrees the
        wind comes from, atan2(-east, -north) in [-180, 180] (so from the west is -90, and
        a calm reads -180, as the SITL on the ground), ``speed`` the estimate's length
        (horizontal: the EKF has no vertical wind), ``speed_z`` its NED down component."""
        wind = self._wind_ned()
        direction = math.degrees(math.atan2(-wind[1], -wind[0]))
        return self.mav.wind_encode(direction, float(np.linalg.norm(wind)), float(wind[2]) + 0.0)

    def _wind_cov(self) -> Message:
        """PX4's WIND_COV (mavlink streams/WIND_COV.hpp): the air's velocity NED (``wind_z``
        0), ``var_horiz`` the sum of the north and east variances, ``var_vert`` 0,
        ``wind_alt`` the vehicle's altitude AMSL, the accuracies 0 (PX4 fills none)."""
        wind = self._wind_ned()
        variance = 2.0 * self.config.wind_noise_std**2
        return self.mav.wind_cov_encode(
            int(self.now * 1e6),
            float(wind[0]),
            float(wind[1]),
            0.0,
            variance,
            0.0,
            self._amsl(self.pos_enu[2]),
            0.0,
            0.0,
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


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi
