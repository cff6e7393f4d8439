"""The vehicle's cold start: GPS fix, position estimate, home, pre-arm checks and their texts.

``AutopilotConfig``'s delays (``PROFILES``: ``arducopter-sitl`` as the ArduCopter SITL was
measured) say when each comes; ``StartUp`` answers what the vehicle has now and sends
ArduCopter's start-up STATUSTEXTs and its pre-arm report when their time comes.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilot_config import AutopilotConfig
from sim_vehicle.vehicle_state import VehicleState

__all__ = ["StartUp"]

MAV = mavlink


class StartUp(VehicleState):
    """What the vehicle knows yet (fix, estimate, home) and why it may not arm."""

    def __init__(self, config: AutopilotConfig) -> None:
        super().__init__(config)
        self._prearm_report_time = -math.inf
        self._prearm_passed = False
        self._boot_texts_due = self._boot_texts(config)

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
