"""The conformance suite's ground station: a pymavlink GCS on one vehicle that keeps the
vehicle's clock (``Gcs``), and the constants the scenarios share. Used alike against the
real ArduCopter SITL and sim_vehicle (conformance_scenarios.py)."""

from __future__ import annotations

import math
import os
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

GCS_SYSTEM, GCS_COMPONENT = 255, 190
"""A ground station's ids; 255 is ArduPilot's MAV_GCS_SYSID, whose RC override counts."""
PREARM = 0x10000000
"""SYS_STATUS pre-arm check bit (onboard_control_sensors_health)."""
GUIDED, LOITER, RTL, LAND, STABILIZE = 4, 5, 6, 9, 0
"""ArduCopter mode numbers."""
SETPOINT_PERIOD = 0.2
"""Vehicle seconds between two GUIDED setpoints (5 Hz, as measured in MAVLINK_NOTES)."""
VELOCITY_MASK = 0x0DC7
"""SET_POSITION_TARGET_LOCAL_NED type_mask: velocity only (ArduPilot's own)."""


EXTRAPOLATION_S = 0.3
"""Vehicle seconds the clock may run past the newest stamp while stamped streams flow..."""
STREAM_GAP_WALL_S = 1.0
"""... for this many wall seconds after it; then the vehicle went quiet, and it runs on."""


class NoAnswer(AssertionError):
    """The vehicle did not do what a scenario waited for within its vehicle-time limit."""


class Gcs:
    """A pymavlink ground station (255/190) on one vehicle, on the vehicle's clock.

    The clock is the newest vehicle time seen (``time_boot_ms``, the vehicle's own TIMESYNC
    requests), run on between two stamps at the target's speedup. Every message received
    is kept by type with its arrival time, so a scenario can count rates afterwards.
    """

    def __init__(self, url: str, speedup: float, system: int = 1, wall_limit: float = 120.0):
        self.conn = mavutil.mavlink_connection(
            url, source_system=GCS_SYSTEM, source_component=GCS_COMPONENT
        )
        self.mav = self.conn.mav
        self.speedup = speedup
        self.system = system
        self.talking = True
        """Send a HEARTBEAT every vehicle second (a silent client gets no STATUSTEXT)."""
        self.wall_end = time.monotonic() + wall_limit
        self._stamp = 0.0
        self._stamp_wall = time.monotonic()
        self._streamed = False
        self._next_heartbeat = 0.0
        self.arrivals: dict[str, list[float]] = defaultdict(list)
        """Message type -> vehicle times of arrival."""
        self.last: dict[str, Any] = {}
        """Message type -> the newest one."""
        self.texts: list[tuple[float, str]] = []
        self.acks: list[tuple[float, int, int]] = []
        """(time, command, result) of every COMMAND_ACK."""
        self.watchers: list[Callable[[float, Any], None]] = []
        """Called with (time, message) for every message from the vehicle."""

    def close(self) -> None:
        self.conn.close()

    # -- the clock --------------------------------------------------------------------

    @property
    def now(self) -> float:
        """Vehicle seconds since boot, as best known: the newest stamp, run on at the
        speedup. While stamped streams flow (a stamp every 0.25 s at most), it runs on by
        EXTRAPOLATION_S at most: a host stall that holds the vehicle's clock back (an
        in-process sim_vehicle) must not move ours ahead of it."""
        wall = time.monotonic() - self._stamp_wall
        ahead = wall * self.speedup
        if self._streamed and wall < STREAM_GAP_WALL_S:
            ahead = min(ahead, EXTRAPOLATION_S)
        return self._stamp + ahead

    def _restamp(self, vehicle_s: float) -> None:
        # The vehicle's own time: an older stamp (a late message) changes nothing.
        if vehicle_s >= self._stamp:
            self._stamp = vehicle_s
            self._stamp_wall = time.monotonic()

    # -- receiving --------------------------------------------------------------------

    def pump(self, vehicle_s: float = 0.05, until: Callable[[], bool] | None = None) -> bool:
        """Handle everything that arrives within ``vehicle_s`` (at least one read), or
        until ``until()`` holds after a message: True then. Checked message by message, so
        that the clock is that message's time even when a host stall queued up many."""
        if time.monotonic() > self.wall_end:
            raise NoAnswer("the scenario ran past its wall-time limit")
        deadline = time.monotonic() + max(vehicle_s / self.speedup, 0.001)
        while True:
            self._heartbeat()
            left = deadline - time.monotonic()
            msg = self.conn.recv_match(blocking=left > 0, timeout=max(left, 0.0))
            if msg is not None:
                self._process(msg)
                if until is not None and until():
                    return True
            elif left <= 0:
                return False

    def _heartbeat(self) -> None:
        if self.talking and self.now >= self._next_heartbeat:
            self.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._next_heartbeat = self.now + 1.0

    def _process(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or msg.get_srcSystem() != self.system:
            return
        stamp = getattr(msg, "time_boot_ms", None)
        if stamp is not None:
            self._streamed = True
            self._restamp(stamp / 1000.0)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._restamp(msg.ts1 / 1e9)
        now = self.now
        self.arrivals[kind].append(now)
        self.last[kind] = msg
        if kind == "STATUSTEXT":
            self.texts.append((now, str(msg.text)))
        elif kind == "COMMAND_ACK":
            self.acks.append((now, int(msg.command), int(msg.result)))
        for watch in self.watchers:
            watch(now, msg)

    def run_for(
        self, vehicle_s: float, every: float = 0.0, tick: Callable[[], None] | None = None
    ) -> None:
        """Pump for ``vehicle_s``, calling ``tick`` first and then every ``every`` seconds."""
        end = self.now + vehicle_s
        next_tick = self.now
        while (now := self.now) < end:
            if tick is not None and now >= next_tick:
                tick()
                next_tick = now + every
            self.pump(min(0.05, end - now) if tick is None else min(0.02, end - now))

    def run_until(
        self,
        what: str,
        done: Callable[[], bool],
        vehicle_s: float,
        every: float = 0.0,
        tick: Callable[[], None] | None = None,
    ) -> float:
        """Pump until ``done()``; returns the vehicle time it became true, else NoAnswer."""
        end = self.now + vehicle_s
        next_tick = self.now
        while not done():
            now = self.now
            if now > end:
                raise NoAnswer(f"{what}: not within {vehicle_s:g} vehicle s (now {now:.1f})")
            if tick is not None and now >= next_tick:
                tick()
                next_tick = now + every
            if self.pump(0.02, done):
                break
        return self.now

    def wait(self, kind: str, until: Callable[[Any], bool], vehicle_s: float) -> Any:
        """The first ``kind`` message from now on for which ``until`` holds."""
        got: list[Any] = []

        def watch(now: float, msg: Any) -> None:
            if not got and msg.get_type() == kind and until(msg):
                got.append(msg)

        self.watchers.append(watch)
        try:
            self.run_until(f"a {kind}", lambda: bool(got), vehicle_s)
        finally:
            self.watchers.remove(watch)
        return got[0]

    # -- sending ----------------------------------------------------------------------

    def command(self, command: int, *params: float, vehicle_s: float = 3.0) -> int:
        """COMMAND_LONG; its MAV_RESULT (NoAnswer without an ACK)."""
        p = [*params, *[0.0] * (7 - len(params))]
        self.mav.command_long_send(self.system, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, vehicle_s)
        return int(ack.result)

    def set_mode(self, mode: int) -> int:
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def velocity(self, north: float, east: float, down: float = 0.0) -> None:
        self.mav.set_position_target_local_ned_send(
            0, self.system, 1, mav.MAV_FRAME_LOCAL_NED, VELOCITY_MASK,
            0, 0, 0, north, east, down, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def request_streams(self, stream: int, hz: float, start: bool = True) -> None:
        self.mav.request_data_stream_send(self.system, 1, stream, round(hz), int(start))

    def mode(self) -> int | None:
        hb = self.last.get("HEARTBEAT")
        return None if hb is None else int(hb.custom_mode)

    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def local(self) -> tuple[float, float, float]:
        """The newest (north, east, up) from home, from GLOBAL_POSITION_INT, metres."""
        gpi = self.last["GLOBAL_POSITION_INT"]
        home = self.last["HOME_POSITION"]
        north = (gpi.lat - home.latitude) * 1e-7 * math.radians(1) * 6378137.0
        east = (
            (gpi.lon - home.longitude)
            * 1e-7
            * math.radians(1)
            * 6378137.0
            * math.cos(math.radians(home.latitude * 1e-7))
        )
        return north, east, gpi.relative_alt / 1000.0

    def rate(self, kind: str, start: float, end: float) -> float:
        """Messages of ``kind`` per vehicle second that arrived in [start, end)."""
        n = sum(1 for t in self.arrivals.get(kind, ()) if start <= t < end)
        return n / (end - start)
