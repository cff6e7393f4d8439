"""Failsafes: the battery, the loss of a client's setpoints, the geofence, auto-disarm.

PX4 leaves OFFBOARD for a hold when setpoints stop (COM_OF_LOSS_T); ArduCopter brakes to
a stop when a velocity setpoint is older than GUID_TIMEOUT. The autopilot's own geofence
(sim_vehicle.fence) answers a breach with its texts and action. A vehicle disarms on its
own once landed, or when armed and never flown (DISARM_DELAY, COM_DISARM_PRFLT).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.modes import MODE_FOR, Behaviour
from sim_vehicle.state_machine import LAND_DISARM_S, StateMachine

__all__ = ["BATTERY_DRAIN_PER_S", "Failsafes"]

MAV = mavlink

BATTERY_DRAIN_PER_S = 1.0 / 1200.0
"""Share of the battery an armed vehicle uses per second (20 min from full to empty)."""


class Failsafes(StateMachine):
    """What the vehicle does on its own when something runs out or goes wrong."""

    def _drain_battery(self, dt: float) -> None:
        """An armed vehicle uses BATTERY_DRAIN_PER_S of its battery per second."""
        if self.armed:
            self.battery = max(0.0, self.battery - BATTERY_DRAIN_PER_S * dt)

    def _check_timeouts(self) -> None:
        if self.mode.behaviour is not Behaviour.GUIDED or self._streaming():
            return
        if self.flavour == "px4":
            if self.armed and self._last_setpoint_time > -math.inf:
                self._event(MAV.MAV_SEVERITY_WARNING, "Offboard lost: hold")
                self._switch(self._modes[MODE_FOR["px4"]["hold"]])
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
                    self._switch(self._modes[MODE_FOR[self.flavour]["initial"]])
            return
        if not self._flew:
            delay = (
                self.param("DISARM_DELAY")
                if self.flavour == "ardupilot"
                else self.param("COM_DISARM_PRFLT")
            )
            if delay > 0 and self.now - self._armed_time >= delay:
                self._disarm("not flown")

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
