"""The flight state machine: mode switches, arming and disarming, the landed state.

A mode switch moves the hold to where braking ends, cuts a takeoff short or starts one,
sets up RTL and landing; arming and disarming announce themselves as each flavour does.
Once per tick ``_update_landed_state`` runs the land detector and the progress of a
takeoff, an RTL and a landing (ON_GROUND, TAKEOFF, IN_AIR, LANDING).
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import Message
from sim_vehicle.guidance import (
    ARRIVED_TOLERANCE,
    BRAKE_TAU,
    ON_GROUND_TOLERANCE,
    PILOT_STOPPED,
    TOUCHDOWN_SPEED,
)
from sim_vehicle.modes import CUSTOM_MODE_ENABLED, MODE_FOR, Behaviour, ModeInfo
from sim_vehicle.telemetry import Telemetry

__all__ = ["LAND_DETECT_S", "LAND_DISARM_S", "RTL_HOME_RADIUS", "StateMachine"]

MAV = mavlink

LAND_DETECT_S = 1.0
"""ArduCopter: seconds on the ground before the land detector says landed..."""
LAND_DISARM_S = 2.0
"""... and seconds from then until it disarms (SITL: ~3 s from touchdown to disarmed)."""
RTL_HOME_RADIUS = 0.5
"""RTL starts its descent within this horizontal distance of home, metres."""


class StateMachine(Telemetry):
    """Mode changes, arming, and the landed state's transitions."""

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

    def _set_behaviour_mode(self, which: str) -> int:
        return self._request_mode(self._modes[MODE_FOR[self.flavour][which]])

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

    def _update_landed_state(self, now: float) -> None:
        """One tick of the land detector and of a takeoff's, an RTL's or a landing's
        progress."""
        near_ground = self.height <= ON_GROUND_TOLERANCE
        touched_down = near_ground and abs(self.vel_enu[2]) < TOUCHDOWN_SPEED
        state = self.landed_state
        if not self.armed:
            # Motors off: on the ground, or falling to it (a forced disarm or a crash).
            if near_ground and state != MAV.MAV_LANDED_STATE_ON_GROUND:
                self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
                self._landed_time = now
        elif state == MAV.MAV_LANDED_STATE_TAKEOFF:
            self._takeoff_progress()
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.LAND:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and self.mode.behaviour is Behaviour.RTL:
            self._rtl_progress(now)
        elif state == MAV.MAV_LANDED_STATE_IN_AIR and near_ground and self.vel_enu[2] <= 0:
            self.landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif state == MAV.MAV_LANDED_STATE_LANDING and touched_down:
            self._touchdown(now)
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

    def _takeoff_progress(self) -> None:
        """A takeoff climb: cut short by another mode, or done at its altitude."""
        if not self._flies_takeoff(self.mode):
            self._end_takeoff()
        elif self.pos_enu[2] >= self._takeoff_up - ARRIVED_TOLERANCE:
            self.landed_state = MAV.MAV_LANDED_STATE_IN_AIR
            self._event(MAV.MAV_SEVERITY_INFO, "Takeoff complete")
            if self.flavour == "px4" and self.mode.behaviour is Behaviour.TAKEOFF:
                self._switch(self._modes[MODE_FOR["px4"]["hold"]])
            self._hold_enu = self.pos_enu.copy()

    def _rtl_progress(self, now: float) -> None:
        """RTL over home: it holds there and, stopped (and ArduCopter's RTL_LOIT_TIME
        later), begins to land."""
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

    def _touchdown(self, now: float) -> None:
        """Landing and on the ground: landed once the land detector says so."""
        if self._touchdown_time is None:
            self._touchdown_time = now
        # ArduCopter's land detector wants a second on the ground (PX4 here: at once).
        detect = LAND_DETECT_S if self.flavour == "ardupilot" else 0.0
        if now - self._touchdown_time >= detect:
            self.landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
            self._landed_time = now
            self._event(MAV.MAV_SEVERITY_INFO, "Landed")
