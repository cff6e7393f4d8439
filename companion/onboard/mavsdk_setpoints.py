"""``MavsdkLink``'s setpoints: the sender task on MAVSDK's loop and the setpoint-loss watchdog.

Why the link has a watchdog of its own (MAVSDK re-sends the last setpoint at 20 Hz until
``offboard.stop()``) is in ``companion.onboard.link_mavsdk``'s docstring, "Setpoints".

Locking: the caller's thread hands the newest setpoint over under ``_setpoint_lock``, held
only to copy it, and wakes the sender; the sender and the watchdog run on the loop and take
it under the same lock. The vehicle state is only read here (``boot_ms``, ``mode``), never
written (links change it only through ``VehicleState.take_*``); the offboard plugin and
``_streaming`` are changed only on the loop.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.onboard.vehicle_state import VehicleState

log = logging.getLogger("companion.onboard.link_mavsdk")  # the link's own logger, as before


class SetpointSender:
    """``MavsdkLink``'s part that streams the caller's velocity setpoints to MAVSDK."""

    if TYPE_CHECKING:  # what this part uses of the link
        state: VehicleState
        send_errors: int
        _loop: asyncio.AbstractEventLoop
        _system: Any
        _offboard: Any
        _closed: bool
        _raw_clock: bool

        @property
        def control_mode(self) -> str: ...

        def vehicle_seconds_since(self, wall: float) -> float: ...

    def _init_setpoints(self, setpoint_timeout_s: float | None) -> None:
        """The setpoint fields, before the loop starts (``setpoint_timeout_s``: the
        constructor's)."""
        self._setpoint_timeout_arg = setpoint_timeout_s
        self.setpoint_timeout_s = 1.0 if setpoint_timeout_s is None else setpoint_timeout_s
        """Vehicle seconds of caller silence before the watchdog stops the re-sending."""
        self.watchdog_stops = 0
        """How often the caller went quiet in the control mode and the link called
        offboard.stop() (the vehicle then holds)."""
        self.offboard_renewals = 0
        """How often the caller went quiet outside the control mode and the link replaced
        the offboard plugin to end MAVSDK's re-sending without a mode change."""
        self._setpoint_lock = threading.Lock()

        # Setpoints: the newest from the caller, handed to the sender task.
        self._setpoint: np.ndarray | None = None
        self._setpoint_wall = 0.0
        self._setpoint_boot_ms = 0
        self._setpoint_event: asyncio.Event | None = None
        self._streaming = False
        """A setpoint has gone to MAVSDK since the last offboard.stop()."""

    async def _start_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        if not self._streaming:  # MAVSDK refuses start() before a first setpoint
            await self._offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            self._streaming = True
        await self._offboard.start()

    def send_velocity_enu(self, vel_enu: np.ndarray) -> None:
        """The newest velocity setpoint (ENU m/s), for the sender task; never blocks or
        raises (a closed or broken link counts it in ``send_errors``)."""
        v = np.asarray(vel_enu, dtype=np.float64).reshape(3).copy()
        event = self._setpoint_event
        boot_ms = self.state.boot_ms
        with self._setpoint_lock:
            self._setpoint = v
            self._setpoint_wall = time.monotonic()
            self._setpoint_boot_ms = boot_ms
        if event is None or self._closed:
            self.send_errors += 1
            return
        try:
            self._loop.call_soon_threadsafe(event.set)
        except RuntimeError:  # the loop is closed
            self.send_errors += 1

    async def _send_setpoints(self) -> None:
        """Hand each newest setpoint to MAVSDK; the setpoint-loss watchdog."""
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        event = self._setpoint_event
        assert event is not None
        while True:
            try:
                await asyncio.wait_for(event.wait(), timeout=0.05)
            except asyncio.TimeoutError:
                await self._watchdog()
                continue
            event.clear()
            with self._setpoint_lock:
                v = self._setpoint
            if v is None:
                continue
            if not np.isfinite(v).all():
                v = np.zeros(3)
            ve, vn, vu = (float(x) for x in v)
            try:
                await self._offboard.set_velocity_ned(VelocityNedYaw(vn, ve, -vu, 0.0))
                self._streaming = True
            except Exception as err:  # never into the caller's loop
                self.send_errors += 1
                if self.send_errors <= 3:
                    log.warning("set_velocity_ned failed: %s", err)

    async def _watchdog(self) -> None:
        """The caller went quiet: stop MAVSDK's re-sending while the vehicle still flies it."""
        if self.setpoint_timeout_s is None or not self._streaming:
            return
        with self._setpoint_lock:
            last, last_ms = self._setpoint_wall, self._setpoint_boot_ms
        now_ms = self.state.boot_ms
        in_control = self.state.mode == self.control_mode
        if not last:
            return
        # On the vehicle's own clock when there is one, as its failsafe would judge it.
        raw = self._raw_clock
        quiet = (now_ms - last_ms) / 1000.0 if raw else self.vehicle_seconds_since(last)
        if quiet <= self.setpoint_timeout_s:
            return
        self._streaming = False
        if not in_control:
            # Someone else has the vehicle: no mode change, but MAVSDK would go on re-sending
            # the last setpoint (flown again if anyone picks the control mode): a new offboard
            # plugin ends the old one's re-sending.
            self._renew_offboard()
            return
        self.watchdog_stops += 1
        log.warning("no setpoint for %.1f vehicle s: offboard.stop()", quiet)
        try:
            await self._offboard.stop()
        except Exception as err:
            log.warning("offboard.stop failed: %s", err)

    def _renew_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        old, self._offboard = self._offboard, OffboardAsync(self._system)
        old.destroy()
        self.offboard_renewals += 1
