"""Setpoints from the client: SET_POSITION_TARGET_* and the RC throttle override.

Local (NED, body) and global (relative or AMSL) targets become an ENU position or
velocity setpoint, taken as each flavour takes them: ArduCopter in GUIDED only, PX4 in
any mode (they must stream before OFFBOARD). RC_CHANNELS_OVERRIDE's throttle moves an
ArduCopter's climb in LOITER and POSHOLD (sim_vehicle.guidance).
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d  # type: ignore[import-untyped]  # ships no type hints
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import Message
from sim_vehicle.frames import ned_to_enu
from sim_vehicle.modes import Behaviour
from sim_vehicle.state_machine import StateMachine
from swarm_common.arrays import FloatArray

__all__ = ["IGNORE_POSITION", "IGNORE_VELOCITY", "IGNORE_YAW", "Setpoints"]

MAV = mavlink

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore".
IGNORE_POSITION = 0x7
IGNORE_VELOCITY = 0x38
IGNORE_YAW = 0x400


class Setpoints(StateMachine):
    """Takes position and velocity targets and the pilot's throttle override."""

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


def _rotate(north_east: FloatArray, yaw: float) -> FloatArray:
    """Body (forward, right) to (north, east) for a heading ``yaw`` (radians)."""
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, right = north_east
    return np.array([c * fwd - s * right, s * fwd + c * right])
