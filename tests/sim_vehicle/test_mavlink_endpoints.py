"""Real flights over loopback sockets with pymavlink's own client (mavutil), both flavours.

The server runs in this process on a background thread at a speedup, on free ports picked
at random; everything is measured from what the client receives (vehicle-clock times come
from ``time_boot_ms``).
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

SPEEDUP = 10.0
WAIT = 5.0
"""Wall seconds any single expectation may take."""


def serve(mission: Any, flavour: str, ports: PortPlan, n: int = 2) -> MavlinkServer:
    server = MavlinkServer(mission, n_vehicles=n, flavour=flavour, speedup=SPEEDUP, ports=ports)  # type: ignore[arg-type]
    server.start()
    return server


class Client:
    """A pymavlink ground station (255/190) with waits that fail loudly instead of None."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.mav = self.conn.mav

    def close(self) -> None:
        self.conn.close()

    def wait(self, kind: str | list[str], until: Callable[[Any], bool] = lambda m: True) -> Any:
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=kind, blocking=True, timeout=0.2)
            if msg is not None and until(msg):
                return msg
        raise AssertionError(f"no {kind} as expected within {WAIT} s")

    def command(self, system: int, command: int, *params: float) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.mav.command_long_send(system, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command)
        assert ack.get_srcSystem() == system and ack.get_srcComponent() == 1
        return int(ack.result)

    def velocity_ned(self, system: int, vn: float, ve: float, vd: float) -> None:
        self.mav.set_position_target_local_ned_send(
            0, system, 1, mav.MAV_FRAME_LOCAL_NED, 0x9C7, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
        )

    def fly_velocity(
        self, system: int, vel_ned: tuple[float, float, float], seconds: float
    ) -> list[Any]:
        """Stream a velocity at 10 Hz (vehicle clock) for ``seconds``; LOCAL_POSITION_NED seen."""
        seen: list[Any] = []
        period = 0.1 / SPEEDUP
        end = time.monotonic() + seconds / SPEEDUP
        while time.monotonic() < end:
            self.velocity_ned(system, *vel_ned)
            stop = time.monotonic() + period
            while (left := stop - time.monotonic()) > 0:
                msg = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=left)
                if msg is not None:
                    seen.append(msg)
        return seen

    def heartbeat(self, system: int, until: Callable[[Any], bool]) -> Any:
        return self.wait("HEARTBEAT", lambda m: m.get_srcSystem() == system and until(m))


def speed_over(samples: list[Any], last_seconds: float) -> tuple[float, float, float]:
    """Mean (north, east, down) m/s between two LOCAL_POSITION_NED samples, vehicle clock."""
    end = samples[-1]
    start = next(s for s in samples if s.time_boot_ms >= end.time_boot_ms - last_seconds * 1000)
    dt = (end.time_boot_ms - start.time_boot_ms) / 1000
    return ((end.x - start.x) / dt, (end.y - start.y) / dt, (end.z - start.z) / dt)


def test_ardupilot_flight_over_tcp(mission: Any, running: list[MavlinkServer]) -> None:
    # Prepare: two vehicles; fly the second (sysid 2) while a second client watches it.
    base = free_base(10, 2)
    running.append(serve(mission, "ardupilot", PortPlan(base, 10, None, None)))
    gcs = Client(f"tcp:127.0.0.1:{base + 10}")
    watcher = Client(f"tcp:127.0.0.1:{base + 10}")
    try:
        hb = gcs.wait("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.autopilot, hb.type) == (2, 3, 2)

        gcs.mav.request_data_stream_send(2, 1, mav.MAV_DATA_STREAM_ALL, 10, 1)
        gcs.wait("GLOBAL_POSITION_INT")
        assert gcs.command(2, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(2, lambda m: m.custom_mode == 4)
        assert gcs.command(2, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        watcher.heartbeat(2, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        takeoff = gcs.command(2, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
        assert takeoff == mav.MAV_RESULT_ACCEPTED
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_IN_AIR)
        top = gcs.wait("LOCAL_POSITION_NED")
        assert top.z == pytest.approx(-5.0, abs=0.2)

        # Execute: 2 m/s north for 4 s, then nothing.
        moving = gcs.fly_velocity(2, (2.0, 0.0, 0.0), 4.0)
        last_setpoint_ms = moving[-1].time_boot_ms
        coasting = gcs.wait(
            "LOCAL_POSITION_NED", lambda m: m.time_boot_ms > last_setpoint_ms + 2500
        )
        # Braking at WPNAV_ACCEL and PSC_JERK_XY takes ~2 s, as on the SITL.
        stopped = gcs.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > last_setpoint_ms + 6000)

        # Assert: the commanded direction and speed; GUID_TIMEOUT (3 s) keeps it, then stops.
        vn, ve, vd = speed_over(moving, 1.5)
        assert vn == pytest.approx(2.0, abs=0.1)
        assert abs(ve) < 0.05 and abs(vd) < 0.05
        assert coasting.vx == pytest.approx(2.0, abs=0.05)
        assert math.hypot(stopped.vx, stopped.vy) < 0.05

        assert gcs.command(2, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(2, lambda m: m.custom_mode == 9)
        gcs.heartbeat(2, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        landed = gcs.wait("LOCAL_POSITION_NED")
        assert abs(landed.vz) < 0.05  # on the terrain under it (home's height may differ)
        assert running[0].autopilot(1).height == pytest.approx(0.0, abs=0.06)
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND)
    finally:
        gcs.close()
        watcher.close()


def test_px4_flight_over_udp_to_a_listening_client(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: the vehicle sends to the client's udpin port, as PX4 SITL does to 14540 + i.
    base = free_base(1, 1)
    gcs = Client(f"udpin:127.0.0.1:{base}")
    running.append(serve(mission, "px4", PortPlan(None, 10, base, None), n=1))
    try:
        hb = gcs.wait("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.autopilot) == (1, 12)
        gcs.wait("GLOBAL_POSITION_INT")  # PX4 streams without being asked
        interval = gcs.command(
            1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000
        )
        assert interval == mav.MAV_RESULT_ACCEPTED
        gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mav.MAV_PARAM_TYPE_REAL32)
        value = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
        assert value.param_value == 4.0 and value.param_type == mav.MAV_PARAM_TYPE_REAL32

        assert gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        nan = math.nan
        assert gcs.command(1, mav.MAV_CMD_NAV_TAKEOFF, *[nan] * 7) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(1, lambda m: m.custom_mode == (4 << 16 | 2 << 24))  # AUTO.TAKEOFF
        gcs.heartbeat(1, lambda m: m.custom_mode == (4 << 16 | 3 << 24))  # AUTO.LOITER
        top = gcs.wait("LOCAL_POSITION_NED")
        assert top.z == pytest.approx(-4.0, abs=0.2)
        refused = gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
        assert refused == mav.MAV_RESULT_TEMPORARILY_REJECTED

        # Execute: setpoints stream first (as MAVSDK requires), then OFFBOARD, 1.5 m/s east.
        gcs.fly_velocity(1, (0.0, 1.5, 0.0), 0.5)
        assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 129, 6, 0) == mav.MAV_RESULT_ACCEPTED
        moving = gcs.fly_velocity(1, (0.0, 1.5, 0.0), 4.0)
        last_setpoint_ms = moving[-1].time_boot_ms
        hold = gcs.heartbeat(1, lambda m: m.custom_mode == (4 << 16 | 3 << 24))
        stopped = gcs.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > last_setpoint_ms + 3000)

        # Assert: east at the commanded speed; COM_OF_LOSS_T (1 s) later PX4 holds.
        vn, ve, vd = speed_over(moving, 1.5)
        assert ve == pytest.approx(1.5, abs=0.08)
        assert abs(vn) < 0.05 and abs(vd) < 0.05
        assert hold is not None
        assert math.hypot(stopped.vx, stopped.vy) < 0.05

        assert gcs.command(1, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(1, lambda m: m.custom_mode == (4 << 16 | 6 << 24))  # AUTO.LAND
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND)
        gcs.heartbeat(1, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    finally:
        gcs.close()


def test_bad_input_is_counted_and_a_command_after_it_is_acked(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare
    base = free_base(10, 1)
    server = serve(mission, "ardupilot", PortPlan(base, 10, None, None), n=1)
    running.append(server)
    gcs = Client(f"tcp:127.0.0.1:{base}")
    other = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        gcs.wait("HEARTBEAT")
        v1 = other.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(
            other, force_mavlink1=True
        )
        corrupt = bytearray(
            other.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(other)
        )
        corrupt[-1] ^= 0xFF  # break the checksum
        wrong_system = other.command_long_encode(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(other)

        # Execute
        gcs.conn.write(bytes(random.Random(1).randrange(256) for _ in range(3000)))
        truncated = b"\xfd\x09\x00" + bytes(40)  # a header claiming more than follows
        gcs.conn.write(truncated + v1 + wrong_system + bytes(corrupt))
        result = gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4)
        armed = gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        counters = server.counters(0)

        # Assert
        assert result == armed == mav.MAV_RESULT_ACCEPTED
        assert counters.bad_data >= 2 and counters.mavlink1 == 1
        assert server.autopilot(0).counters.other_system == 1
        assert server.late_ticks == 0
    finally:
        gcs.close()


def test_udp_server_endpoint_answers_whoever_talks_to_it(
    mission: Any, running: list[MavlinkServer]
) -> None:
    base = free_base(1, 2)
    running.append(serve(mission, "ardupilot", PortPlan(None, 10, None, base), n=2))
    gcs = Client(f"udpout:127.0.0.1:{base + 1}")
    try:
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        hb = gcs.wait("HEARTBEAT")
        result = gcs.command(2, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)

        assert hb.get_srcSystem() == 2
        assert result == mav.MAV_RESULT_ACCEPTED
        gcs.wait("HOME_POSITION")
    finally:
        gcs.close()


def test_a_client_that_vanishes_and_comes_back_is_served_again(
    mission: Any, running: list[MavlinkServer]
) -> None:
    base = free_base(10, 2)
    server = serve(mission, "px4", PortPlan(base, 10, None, None), n=2)
    running.append(server)
    first = Client(f"tcp:127.0.0.1:{base}")
    first.wait("HEARTBEAT")
    first.close()
    before = server.now

    again = Client(f"tcp:127.0.0.1:{base}")
    try:
        hb = again.wait("HEARTBEAT")
        result = again.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        other = Client(f"tcp:127.0.0.1:{base + 10}")
        other_hb = other.wait("HEARTBEAT")
        other.close()
    finally:
        again.close()

    assert hb.get_srcSystem() == 1 and other_hb.get_srcSystem() == 2
    assert result == mav.MAV_RESULT_ACCEPTED
    assert server.now > before
    assert server.counters(0).clients <= 1


def rate_of(client: Client, kind: str, vehicle_seconds: float) -> float:
    """Messages per vehicle second of ``kind`` over the next ``vehicle_seconds``."""
    first = client.wait(kind)
    last = first
    count = 0
    while last.time_boot_ms - first.time_boot_ms < vehicle_seconds * 1000:
        last = client.wait(kind)
        count += 1
    return count / ((last.time_boot_ms - first.time_boot_ms) / 1000)


def test_each_endpoint_keeps_its_own_stream_rates(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: one ArduPilot vehicle; a companion on its TCP server (channel 1) and a
    # ground station on its UDP server (channel 3), as a real vehicle's serial ports.
    tcp, udp = free_base(10, 1), free_base(1, 1)
    running.append(serve(mission, "ardupilot", PortPlan(tcp, 10, None, udp), n=1))
    companion = Client(f"tcp:127.0.0.1:{tcp}")
    gcs = Client(f"udpout:127.0.0.1:{udp}")
    try:
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.wait("HEARTBEAT")

        # Execute: 10 Hz of POSITION for the companion, 2 Hz for the ground station; then
        # the ground station turns GLOBAL_POSITION_INT off with SET_MESSAGE_INTERVAL.
        companion.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 10, 1)
        gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 2, 1)
        fast = rate_of(companion, "GLOBAL_POSITION_INT", 3.0)
        slow = rate_of(gcs, "GLOBAL_POSITION_INT", 3.0)
        off = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 33, -1)
        off_ms = running[0].now * 1000
        still = rate_of(companion, "GLOBAL_POSITION_INT", 2.0)
        gcs.mav.param_request_read_send(1, 1, b"MAV1_POSITION", -1)
        mav1 = gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MAV1_POSITION")
        mav3 = running[0].autopilot(0).param("MAV3_POSITION")
        seen_after = []
        end = time.monotonic() + 2.0 / SPEEDUP  # two vehicle seconds
        while (left := end - time.monotonic()) > 0:
            msg = gcs.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=left)
            if msg is not None and msg.time_boot_ms > off_ms:
                seen_after.append(msg)

        # Assert: each channel at its own rate, the stream parameters per channel, and
        # turning a message off on one channel leaves the other as it was.
        assert fast == pytest.approx(10.0, rel=0.1)
        assert slow == pytest.approx(2.0, rel=0.2)
        assert off == mav.MAV_RESULT_ACCEPTED
        assert still == pytest.approx(10.0, rel=0.1)
        assert (mav1.param_value, mav3) == (10.0, 2.0)
        assert seen_after == []
    finally:
        companion.close()
        gcs.close()
