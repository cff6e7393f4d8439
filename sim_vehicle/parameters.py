"""Parameters: each flavour's table, and the PARAM_* protocol that reads and sets them.

``default_parameters`` is a realistic set per flavour, in the autopilots' own units
(ArduCopter speeds in cm/s, PX4's in m/s). PARAM_VALUE encodes integers as each does
(PX4 bytewise in the float field, ArduPilot cast numerically); a PARAM_SET is confirmed on
every link, and ArduPilot's MAVn_* stream-rate parameters set the channel's streams.
"""

from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import AutopilotConfig, Flavour, Message
from sim_vehicle.fence import SET_CONFIRMED_AS_REAL32
from sim_vehicle.streams import ARDUPILOT_STREAM_PARAMS, StreamRates

__all__ = [
    "ARDUCOPTER_MOTION_PARAMS",
    "INT8",
    "INT16",
    "INT32",
    "REAL32",
    "ParameterProtocol",
    "default_parameters",
]

MAV = mavlink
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


class ParameterProtocol(StreamRates):
    """PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET over the vehicle's parameters."""

    def __init__(self, config: AutopilotConfig) -> None:
        super().__init__(config)
        self.params = default_parameters(config.flavour, config.system_id)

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
