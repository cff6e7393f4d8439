"""One vehicle's state, which every part of the autopilot reads and writes.

``VehicleState`` holds the flight state (mode, armed, landed state, the true position and
velocity, holds, setpoints and their timers), the MAVLink encoder, the events waiting for
a link and the replies to the message being handled, and the few queries every part asks
(``param``, ``height``, whether setpoints stream). The autopilot's concerns are mixins on
top of it, each in its own module (startup, telemetry, streams, guidance, state_machine,
failsafes, setpoints, commands, parameters); sim_vehicle.autopilot puts them together.
Times are vehicle-clock seconds.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import AutopilotConfig, Flavour, Message
from sim_vehicle.fence import Geofence
from sim_vehicle.mission_protocol import MissionStore
from sim_vehicle.modes import MODE_FOR, MODES, Behaviour
from swarm_common.arrays import FloatArray

__all__ = ["OUTBOX_LIMIT", "AutopilotCounters", "VehicleState"]

MAV = mavlink
OUTBOX_LIMIT = 64
"""Events kept for the next client when nobody is connected."""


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


class VehicleState:
    """The state of one vehicle's flight controller, and the queries its parts share."""

    params: dict[str, tuple[float, int]]
    """Parameter name -> (value, MAV_PARAM_TYPE); filled by sim_vehicle.parameters."""

    def __init__(self, config: AutopilotConfig) -> None:
        self.config = config
        self.flavour: Flavour = config.flavour
        self.system_id = config.system_id
        self.component_id = 1
        self.mav = mavlink.MAVLink(None, srcSystem=config.system_id, srcComponent=1)
        self.counters = AutopilotCounters()
        self._modes = MODES[config.flavour]
        self._by_custom = {m.custom_mode: m for m in self._modes.values()}
        self.mode = self._modes[MODE_FOR[self.flavour]["initial"]]
        self.armed = False
        self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
        self.home_enu = np.asarray(config.home_enu, dtype=np.float64)
        self.origin_enu = self.home_enu.copy()
        """The EKF origin: where LOCAL_POSITION_NED counts from. It stays where the vehicle
        booted; ArduCopter moves home (not the origin) to where it arms."""
        self.pos_enu: FloatArray = self.home_enu.copy()
        self._pos_lla: tuple[float, float, float] | Callable[[], tuple[float, float, float]] | None
        self._pos_lla = None
        self.vel_enu: FloatArray = np.zeros(3)
        self.wind_enu: FloatArray | None = None
        """(3,) ENU m/s: the vehicle's estimate of the wind (the air's velocity) now, as its
        EKF would report it; None until the world gives one (``Autopilot.update``)."""
        self.ground_up = float(self.home_enu[2])
        self.yaw = 0.0
        """Heading, radians from north clockwise (NED yaw); set by setpoints only."""
        self.now = 0.0
        self.battery = 1.0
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
        self._pilot_moving = False
        self._braking = False
        """ArduCopter entered a hold mode moving: it brakes to a stop, then holds there."""
        self._command_enu: FloatArray = np.zeros(3)
        self._command_acc_enu: FloatArray = np.zeros(3)
        self._targets: collections.deque[tuple[float, FloatArray]] = collections.deque()
        self._outbox: list[Message] = []
        self._replies: list[Message] = []
        self.fence = Geofence(config.flavour, config.origin)
        self.missions = MissionStore(self.mav, config.flavour, self.fence.load)

    def param(self, name: str) -> float:
        """A parameter's current value."""
        return self.params[name][0]

    def _event(self, severity: int, text: str) -> None:
        self._outbox.append(self.mav.statustext_encode(severity, text[:50].encode()))
        # Nobody may be listening (outbox is only drained while a link is up): keep the last.
        del self._outbox[:-OUTBOX_LIMIT]

    def _time_boot_ms(self) -> int:
        return int(self.now * 1000) & 0xFFFFFFFF

    def _amsl(self, up: float) -> float:
        return self.config.origin[2] + float(up)

    @property
    def height(self) -> float:
        """Height above the ground under the vehicle, m."""
        return float(self.pos_enu[2] - self.ground_up)

    def _stopping_point(self) -> FloatArray:
        """Where braking at the world's acceleration limit ends: a hold does not fly back."""
        speed = float(np.linalg.norm(self.vel_enu))
        return self.pos_enu + self.vel_enu * speed / (2.0 * self.config.max_accel)

    @property
    def _setpoint_timeout(self) -> float:
        name = "GUID_TIMEOUT" if self.flavour == "ardupilot" else "COM_OF_LOSS_T"
        return self.param(name)

    def _streaming(self) -> bool:
        return self.now - self._last_setpoint_time <= self._setpoint_timeout

    @property
    def keeps_altitude_floor(self) -> bool:
        """Flying the client's setpoints in the air: the world holds it above the altitude
        band's floor (the mission's minimum height), as the training world does."""
        return (
            self.armed
            and self.landed_state == MAV.MAV_LANDED_STATE_IN_AIR
            and self.mode.behaviour is Behaviour.GUIDED
        )
