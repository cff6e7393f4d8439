"""A socketless MAVLink autopilot for one simulated UAV, in a PX4 or ArduCopter flavour.

The autopilot is the adapter between MAVLink and the point-mass world: pymavlink message
objects go in through ``handle``, the vehicle's true state goes in through ``update`` (once
per physics tick), and out come pymavlink messages (replies, events, telemetry) and a
velocity setpoint in ENU for the physics. It never touches a socket, so tests drive it
directly (docs/sim_vehicle.md, issue 3). Times are vehicle-clock seconds, so timeouts and
stream rates scale with the simulator's speedup as SITL's do.

Frames: MAVLink speaks NED (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED, relative
to the vehicle's home, which is its EKF origin); the world is ENU around the mission's
geodetic origin (sim_vehicle.frames).

``Autopilot`` puts together the parts, one concern a module (issue 14): the state they
share (sim_vehicle.vehicle_state), the start-up (startup), telemetry and stream rates
(telemetry, streams), guidance and the flight state machine (guidance, state_machine),
failsafes, setpoints, commands and parameters; the mode tables are sim_vehicle.modes'
and the configuration sim_vehicle.autopilot_config's. This module dispatches each message
to its part, runs one tick's steps in order, and takes the simulator's calls (contacts,
resets). Every public name this module defined before the split is still importable here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import PROFILES, AutopilotConfig, Flavour, Message
from sim_vehicle.commands import Commands
from sim_vehicle.failsafes import BATTERY_DRAIN_PER_S as BATTERY_DRAIN_PER_S
from sim_vehicle.failsafes import Failsafes
from sim_vehicle.frames import enu_to_ned, ned_to_enu
from sim_vehicle.guidance import ARRIVED_TOLERANCE as ARRIVED_TOLERANCE
from sim_vehicle.guidance import BRAKE_TAU as BRAKE_TAU
from sim_vehicle.guidance import BRAKED as BRAKED
from sim_vehicle.guidance import HOLD_GAIN as HOLD_GAIN
from sim_vehicle.guidance import ON_GROUND_TOLERANCE as ON_GROUND_TOLERANCE
from sim_vehicle.guidance import PILOT_STOPPED as PILOT_STOPPED
from sim_vehicle.guidance import RESPONSE_LAG_S as RESPONSE_LAG_S
from sim_vehicle.guidance import SPOOL_UP_S as SPOOL_UP_S
from sim_vehicle.guidance import TAKEOFF_RAMP_S as TAKEOFF_RAMP_S
from sim_vehicle.guidance import TOUCHDOWN_SPEED as TOUCHDOWN_SPEED
from sim_vehicle.guidance import Guidance
from sim_vehicle.mission_protocol import MISSION_MESSAGES
from sim_vehicle.modes import (
    ARDUCOPTER_MODES,
    MODE_FOR,
    MODES,
    PX4_MODES,
    Behaviour,
    ModeInfo,
    px4_custom_mode,
)
from sim_vehicle.modes import CUSTOM_MODE_ENABLED as CUSTOM_MODE_ENABLED
from sim_vehicle.modes import PX4_ACRO as PX4_ACRO
from sim_vehicle.modes import PX4_ALTCTL as PX4_ALTCTL
from sim_vehicle.modes import PX4_AUTO as PX4_AUTO
from sim_vehicle.modes import PX4_AUTO_LAND as PX4_AUTO_LAND
from sim_vehicle.modes import PX4_AUTO_LOITER as PX4_AUTO_LOITER
from sim_vehicle.modes import PX4_AUTO_MISSION as PX4_AUTO_MISSION
from sim_vehicle.modes import PX4_AUTO_READY as PX4_AUTO_READY
from sim_vehicle.modes import PX4_AUTO_RTL as PX4_AUTO_RTL
from sim_vehicle.modes import PX4_AUTO_TAKEOFF as PX4_AUTO_TAKEOFF
from sim_vehicle.modes import PX4_MANUAL as PX4_MANUAL
from sim_vehicle.modes import PX4_OFFBOARD as PX4_OFFBOARD
from sim_vehicle.modes import PX4_POSCTL as PX4_POSCTL
from sim_vehicle.modes import PX4_STABILIZED as PX4_STABILIZED
from sim_vehicle.parameters import ARDUCOPTER_MOTION_PARAMS as ARDUCOPTER_MOTION_PARAMS
from sim_vehicle.parameters import INT8 as INT8
from sim_vehicle.parameters import INT16 as INT16
from sim_vehicle.parameters import INT32 as INT32
from sim_vehicle.parameters import REAL32 as REAL32
from sim_vehicle.parameters import ParameterProtocol, default_parameters
from sim_vehicle.setpoints import IGNORE_POSITION as IGNORE_POSITION
from sim_vehicle.setpoints import IGNORE_VELOCITY as IGNORE_VELOCITY
from sim_vehicle.setpoints import IGNORE_YAW as IGNORE_YAW
from sim_vehicle.setpoints import Setpoints
from sim_vehicle.state_machine import LAND_DETECT_S as LAND_DETECT_S
from sim_vehicle.state_machine import LAND_DISARM_S as LAND_DISARM_S
from sim_vehicle.state_machine import RTL_HOME_RADIUS as RTL_HOME_RADIUS
from sim_vehicle.streams import ARDUPILOT_STREAM_PARAMS as ARDUPILOT_STREAM_PARAMS
from sim_vehicle.streams import BOOT_MESSAGES as BOOT_MESSAGES
from sim_vehicle.streams import CHANNELS as CHANNELS
from sim_vehicle.streams import DATA_STREAMS as DATA_STREAMS
from sim_vehicle.streams import DEFAULT_RATES
from sim_vehicle.streams import NEEDS_POSITION as NEEDS_POSITION
from sim_vehicle.streams import STREAMABLE as STREAMABLE
from sim_vehicle.telemetry import BATTERY_EMPTY_V as BATTERY_EMPTY_V
from sim_vehicle.telemetry import BATTERY_FULL_V as BATTERY_FULL_V
from sim_vehicle.telemetry import HEARTBEAT_AUTOPILOT as HEARTBEAT_AUTOPILOT
from sim_vehicle.telemetry import SAFETY_ARMED as SAFETY_ARMED
from sim_vehicle.telemetry import SENSOR_ACCEL as SENSOR_ACCEL
from sim_vehicle.telemetry import SENSOR_AHRS as SENSOR_AHRS
from sim_vehicle.telemetry import SENSOR_ATTITUDE_CONTROL as SENSOR_ATTITUDE_CONTROL
from sim_vehicle.telemetry import SENSOR_BARO as SENSOR_BARO
from sim_vehicle.telemetry import SENSOR_BATTERY as SENSOR_BATTERY
from sim_vehicle.telemetry import SENSOR_GEOFENCE as SENSOR_GEOFENCE
from sim_vehicle.telemetry import SENSOR_GPS as SENSOR_GPS
from sim_vehicle.telemetry import SENSOR_GYRO as SENSOR_GYRO
from sim_vehicle.telemetry import SENSOR_MAG as SENSOR_MAG
from sim_vehicle.telemetry import SENSOR_MOTORS as SENSOR_MOTORS
from sim_vehicle.telemetry import SENSOR_PREARM as SENSOR_PREARM
from sim_vehicle.telemetry import SENSOR_RATE_CONTROL as SENSOR_RATE_CONTROL
from sim_vehicle.telemetry import SENSOR_XY_CONTROL as SENSOR_XY_CONTROL
from sim_vehicle.telemetry import SENSOR_YAW_POSITION as SENSOR_YAW_POSITION
from sim_vehicle.telemetry import SENSOR_Z_CONTROL as SENSOR_Z_CONTROL
from sim_vehicle.telemetry import SENSORS_PRESENT as SENSORS_PRESENT
from sim_vehicle.vehicle_state import OUTBOX_LIMIT as OUTBOX_LIMIT
from sim_vehicle.vehicle_state import AutopilotCounters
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

MAV = mavlink


class Autopilot(Commands, Setpoints, ParameterProtocol, Failsafes, Guidance):
    """One vehicle's flight controller: state machine, modes, commands, params, telemetry.

    Call ``handle(msg, now)`` for each message a link received (it returns the replies for
    that link), ``update(now, pos_enu, vel_enu, ground_up)`` once per physics tick, then
    ``velocity_setpoint_enu`` for the physics and ``outbox(now)`` for what to send on every
    link (events and due telemetry).
    """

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
        self.mode = self._modes[MODE_FOR[self.flavour]["initial"]]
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

    # ------------------------------------------------------------------- a tick

    def update(
        self,
        now: float,
        pos_enu: FloatArray,
        vel_enu: FloatArray,
        ground_up: float,
        lla: tuple[float, float, float] | Callable[[], tuple[float, float, float]] | None = None,
        wind_enu: FloatArray | None = None,
    ) -> None:
        """Take the vehicle's true state after a physics tick and run the state machine.

        ``lla`` is ``pos_enu`` already converted to (lat, lon, alt) from the mission's
        origin, or a function that gives it (the caller converts every vehicle at once, on
        the first call of a tick), called when a position message needs it; None: this
        vehicle converts its own then. ``wind_enu``: the vehicle's (3,) ENU estimate of the
        wind now, m/s (None keeps the last one; the wind goes out once there is one)."""
        dt = max(0.0, now - self.now)
        self.now = now
        self._pos_lla = lla
        self.pos_enu = np.asarray(pos_enu, dtype=np.float64).copy()
        self.vel_enu = np.asarray(vel_enu, dtype=np.float64).copy()
        self.ground_up = float(ground_up)
        if wind_enu is not None:
            self.wind_enu = np.asarray(wind_enu, dtype=np.float64).copy()
        self._drain_battery(dt)
        self._update_landed_state(now)
        self._update_holds()
        self._check_timeouts()
        self._auto_disarm()
        self._boot_events()
        self._update_command(dt)
        self._check_fence()
