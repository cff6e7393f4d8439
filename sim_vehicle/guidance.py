"""Guidance: the velocity the vehicle's controllers ask for, from its mode and state.

Holds, GUIDED setpoints, the takeoff climb, RTL's legs, landing and the pilot's throttle
stick in LOITER/POSHOLD each give a velocity target (``velocity_setpoint_enu``).
ArduCopter's position controller is modelled as it flies: a square-root controller toward
a position, the response lag, and a jerk-limited path within WPNAV_ACCEL, WPNAV_ACCEL_Z
and PSC_JERK_* (``velocity_command_enu``, what the physics gets); PX4's is proportional.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.modes import Behaviour
from sim_vehicle.vehicle_state import VehicleState
from swarm_common.arrays import FloatArray

__all__ = ["ARRIVED_TOLERANCE", "BRAKE_TAU", "ON_GROUND_TOLERANCE", "Guidance"]

MAV = mavlink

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
ON_GROUND_TOLERANCE = 0.02
"""Height above the ground (m) under which the land detector says landed..."""
TOUCHDOWN_SPEED = 0.1
"""... once the ground has stopped its descent (vertical speed under this, m/s)."""
HOLD_GAIN = 1.0
"""Position-hold and position-target gain: commanded m/s per metre of error."""
MOTION_FLOORS = {
    "WPNAV_ACCEL": 50.0,
    "WPNAV_ACCEL_Z": 50.0,
    "PILOT_ACCEL_Z": 50.0,
    "PSC_JERK_XY": 1.0,
    "PSC_JERK_Z": 1.0,
}
"""The lowest motion limits flown (cm/s², m/s³): ArduCopter sanity-checks its
accelerations at WPNAV_ACCELERATION_MIN (50 cm/s², AC_WPNav.h); the jerks at the low end of
PSC_JERK_*'s documented range. A PARAM_SET below (0, negative) is stored and confirmed, as
on the autopilot, and flown at the floor."""
ARRIVED_TOLERANCE = 0.1
"""Takeoff altitude reached within this many metres."""


class Guidance(VehicleState):
    """The velocity target of the mode and state, and ArduCopter's shaping of it."""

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

    def _update_holds(self) -> None:
        """Move the held position where the pilot or a brake leaves the vehicle."""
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

    def _update_command(self, dt: float) -> None:
        """The command for the physics after ``dt`` seconds: the target, lagged and shaped."""
        target = self._velocity_target()
        if not self.armed:
            self._targets.clear()  # motors off: nothing lags (a crash falls at once)
        self._command_enu = self._shape(self._lagged(target) if self.armed else target, dt)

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
        gain_xy = min(HOLD_GAIN, share * self._motion("PSC_JERK_XY") / accel_xy)
        gain_z = min(HOLD_GAIN, share * self._motion("PSC_JERK_Z") / accel_z)
        if distance > 0:
            speed = _sqrt_controller(distance, gain_xy, share * accel_xy)
            out[:2] = error[:2] * min(speed, horizontal) / distance
        climb = _sqrt_controller(float(error[2]), gain_z, share * accel_z)
        out[2] = float(np.clip(climb, -vertical, vertical))
        return out

    @property
    def _accel_xy(self) -> float:
        return min(self._motion("WPNAV_ACCEL") / 100.0, self.config.max_accel)

    @property
    def _accel_z(self) -> float:
        # The pilot's modes climb and sink at PILOT_ACCEL_Z, the autopilot's at WPNAV_ACCEL_Z.
        name = "PILOT_ACCEL_Z" if self.mode.pilot else "WPNAV_ACCEL_Z"
        return min(self._motion(name) / 100.0, self.config.max_accel)

    def _motion(self, name: str) -> float:
        """A motion limit as flown: the parameter, at least its ``MOTION_FLOORS`` value."""
        return max(float(self.param(name)), MOTION_FLOORS[name])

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
        jerk_xy, jerk_z = self._motion("PSC_JERK_XY"), self._motion("PSC_JERK_Z")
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
