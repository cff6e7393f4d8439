"""Episodes, collisions and the altitude floor over real loopback sockets with pymavlink.

A training client resets the world (or one vehicle) with SIM_CMD_RESET (MAV_CMD_USER_1,
31010), keeps or changes the map, and sees crashes as a real ground station would: a
STATUSTEXT, a disarmed HEARTBEAT in MAV_STATE_EMERGENCY, a fall to the ground, arming
refused until the reset. Truth is read from the server's world.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np
import pymap3d  # type: ignore[import-untyped]
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_mavlink_endpoints import Client

from sim_vehicle.mavlink import SIM_CMD_RESET, MavlinkServer, PortPlan, free_base

SPEEDUP = 10.0
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED


def start(running: list[MavlinkServer], mission: Any, n: int = 2, seed: int = 0) -> Client:
    """A server with n ArduPilot vehicles over TCP and a ground station on vehicle 1."""
    base = free_base(10, n)
    server = MavlinkServer(
        mission,
        n_vehicles=n,
        flavour="ardupilot",
        speedup=SPEEDUP,
        ports=PortPlan(base, 10, None, None),
        seed=seed,
    )
    server.start()
    running.append(server)
    gcs = Client(f"tcp:127.0.0.1:{base}")
    gcs.wait("HEARTBEAT")
    gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 10, 1)
    gcs.wait("GLOBAL_POSITION_INT")
    return gcs


def take_off(gcs: Client, height: float = 8.0, system: int = 1) -> None:
    assert gcs.command(system, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert gcs.command(system, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    takeoff = gcs.command(system, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height)
    assert takeoff == mav.MAV_RESULT_ACCEPTED
    gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_IN_AIR)


def fly_to(gcs: Client, home: np.ndarray, target_enu: np.ndarray) -> None:
    """One position setpoint (LOCAL_NED from home): ArduCopter GUIDED flies to it."""
    north, east, down = (
        target_enu[1] - home[1],
        target_enu[0] - home[0],
        -(target_enu[2] - home[2]),
    )
    gcs.mav.set_position_target_local_ned_send(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0xDF8, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0
    )


def nearest_tower(server: MavlinkServer) -> np.ndarray:
    """(east, north) of the tower nearest vehicle 1's home."""
    centres = server.world.swarm.map.towers.centres
    return centres[np.linalg.norm(centres - server.world.homes[0, :2], axis=1).argmin()]


def home_enu(msg: Any, server: MavlinkServer) -> np.ndarray:
    origin = server.mission.area.origin
    e, n, u = pymap3d.geodetic2enu(
        msg.latitude / 1e7,
        msg.longitude / 1e7,
        msg.altitude / 1e3,
        origin.lat,
        origin.lon,
        origin.alt,
    )
    return np.array([e, n, u])


def test_world_reset_puts_every_vehicle_down_at_new_starts_on_the_same_map(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: vehicle 1 in the air.
    gcs = start(running, mission)
    server = running[0]
    try:
        take_off(gcs)
        towers_before = server.world.swarm.map.towers.centres.copy()
        homes_before = server.world.homes.copy()

        # Execute: reset the world, keeping the map.
        reply = gcs.command(1, SIM_CMD_RESET, 0, 1)
        episode = gcs.wait("NAMED_VALUE_INT", lambda m: m.name == "EPISODE")
        map_number = gcs.wait("NAMED_VALUE_INT", lambda m: m.name == "MAP")
        home = gcs.wait("HOME_POSITION")  # right after them, in the same tick
        hb = gcs.heartbeat(1, lambda m: not m.base_mode & ARMED)
        landed = gcs.wait(
            "EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        )

        # Assert: acknowledged; episode 1 on map 0; on the ground, disarmed, in the start
        # mode, at new homes (announced), on the same towers; it flies again.
        assert reply == mav.MAV_RESULT_ACCEPTED
        assert (episode.value, map_number.value) == (1, 0)
        assert hb.custom_mode == 0 and landed is not None
        np.testing.assert_array_equal(server.world.swarm.map.towers.centres, towers_before)
        assert not np.allclose(server.world.homes, homes_before)
        np.testing.assert_allclose(home_enu(home, server), server.world.homes[0], atol=0.05)
        np.testing.assert_allclose(server.world.state.positions, server.world.homes, atol=1e-9)
        assert [server.autopilot(i).armed for i in range(2)] == [False, False]
        take_off(gcs)
    finally:
        gcs.close()


def test_new_map_from_a_seed_is_the_same_map_on_every_server(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: two independent servers with different world seeds.
    first = start(running, mission, seed=1)
    second = start(running, mission, seed=2)
    try:
        sources_before = running[0].world.swarm.map.sources.copy()

        # Execute: a new map from seed 7 on both; then a drawn one on the first.
        assert first.command(1, SIM_CMD_RESET, 0, 2, 7) == mav.MAV_RESULT_ACCEPTED
        assert second.command(1, SIM_CMD_RESET, 0, 2, 7) == mav.MAV_RESULT_ACCEPTED
        seeded = [s.world.swarm.map for s in running]
        number = first.wait("NAMED_VALUE_INT", lambda m: m.name == "MAP")
        assert first.command(1, SIM_CMD_RESET, 0, 2, math.nan) == mav.MAV_RESULT_ACCEPTED
        drawn = running[0].world.swarm.map

        # Assert: the same seed, the same sources and towers; a different map than before.
        np.testing.assert_array_equal(seeded[0].sources, seeded[1].sources)
        np.testing.assert_array_equal(seeded[0].towers.centres, seeded[1].towers.centres)
        assert not np.allclose(seeded[0].sources, sources_before)
        assert not np.allclose(drawn.sources, seeded[0].sources)
        assert number.value == 1 and running[0].world.map_number == 2
    finally:
        first.close()
        second.close()


def test_bad_reset_parameters_are_denied_with_a_reason(
    mission: Any, running: list[MavlinkServer]
) -> None:
    gcs = start(running, mission)
    server = running[0]
    try:
        homes = server.world.homes.copy()
        outside = server.mission.area.bounds[0][1] + 5.0
        cases = [
            ((5,), "param 1"),
            ((0, 9), "param 2"),
            ((0, 2, -1), "map seed"),
            ((0, 2, 1.5), "map seed"),
            ((1, 2), "keeps the map"),
            ((1, 0, 0, 0, outside, 0.0), "outside the area"),
            ((1, 0, 0, 0, 3.0, math.nan), "both NaN"),
        ]
        for params, reason in cases:
            assert gcs.command(1, SIM_CMD_RESET, *params) == mav.MAV_RESULT_DENIED, params
            text = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("Reset:"))
            assert reason in text.text, (params, text.text)
        np.testing.assert_array_equal(server.world.homes, homes)
        assert server.world.episode == 0
    finally:
        gcs.close()


def test_vehicle_reset_moves_one_vehicle_and_leaves_the_others(
    mission: Any, running: list[MavlinkServer]
) -> None:
    gcs = start(running, mission)
    server = running[0]
    try:
        other = server.world.state.positions[1].copy()
        target = server.world.homes[0, :2] + np.array([3.0, -2.0])

        reply = gcs.command(1, SIM_CMD_RESET, 1, 0, 0, 0, *target)
        home = gcs.wait("HOME_POSITION", lambda m: abs(home_enu(m, server)[0] - target[0]) < 0.5)

        assert reply == mav.MAV_RESULT_ACCEPTED
        np.testing.assert_allclose(home_enu(home, server)[:2], target, atol=0.05)
        np.testing.assert_allclose(server.world.state.positions[0, :2], target)
        np.testing.assert_array_equal(server.world.state.positions[1], other)
        assert server.world.episode == 0  # a vehicle reset is not a new episode
    finally:
        gcs.close()


def test_hitting_a_tower_crashes_until_the_vehicle_is_reset(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: vehicle 1 in the air; the tower nearest its home.
    gcs = start(running, mission)
    server = running[0]
    try:
        take_off(gcs)
        home, tower = server.world.homes[0], nearest_tower(server)

        # Execute: fly into the tower's axis at the current height.
        fly_to(gcs, home, np.array([tower[0], tower[1], server.world.state.positions[0, 2]]))
        crash = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("Crash"))
        hb = gcs.heartbeat(1, lambda m: not m.base_mode & ARMED)
        down = gcs.wait(
            "EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        )
        refused = gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        pos = server.world.state.positions[0]
        ground = server.world.ground(pos[None, :])[0]

        # Assert: a crash at the tower's surface, motors off, on the ground, out of the
        # episode (not an obstacle), and not armable until a reset.
        assert crash.text == "Crash: hit a tower, disarming"
        assert crash.severity == mav.MAV_SEVERITY_CRITICAL
        assert hb.system_status == mav.MAV_STATE_EMERGENCY and down is not None
        radius = server.mission.world.obstacles.radius + server.mission.swarm.uav_radius
        assert np.linalg.norm(pos[:2] - tower) == pytest.approx(radius, abs=0.15)
        assert pos[2] == pytest.approx(ground, abs=0.05)
        assert refused == mav.MAV_RESULT_FAILED  # an ArduPilot arming check fails
        assert not server.world.active[0] and server.autopilot(0).counters.collisions == 1

        assert gcs.command(1, SIM_CMD_RESET, 1) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(1, lambda m: m.system_status == mav.MAV_STATE_STANDBY)
        assert server.world.active[0]
        take_off(gcs)
    finally:
        gcs.close()


def test_two_vehicles_that_meet_both_crash(mission: Any, running: list[MavlinkServer]) -> None:
    gcs = start(running, mission)
    server = running[0]
    second = Client(f"tcp:127.0.0.1:{server.ports.tcp(1)}")
    try:
        take_off(gcs)
        second.wait("HEARTBEAT")
        second.mav.request_data_stream_send(2, 1, mav.MAV_DATA_STREAM_ALL, 10, 1)
        take_off(second, system=2)
        other = server.world.state.positions[1].copy()  # vehicle 2 hovers at 8 m
        fly_to(gcs, server.world.homes[0], other)

        first = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("Crash"))
        hit = second.wait("STATUSTEXT", lambda m: m.text.startswith("Crash"))

        assert first.text == "Crash: hit vehicle 2, disarming"
        assert hit.text == "Crash: hit vehicle 1, disarming"
        assert server.autopilot(1).crashed and server.autopilot(0).crashed
        assert not server.world.active.any()
    finally:
        gcs.close()
        second.close()


def test_without_end_on_collision_a_contact_is_a_warning_and_it_flies_on(
    mission: Any, running: list[MavlinkServer]
) -> None:
    mission = mission.model_copy(
        update={"episode": mission.episode.model_copy(update={"end_on_collision": False})}
    )
    gcs = start(running, mission)
    server = running[0]
    try:
        take_off(gcs)
        home, tower = server.world.homes[0], nearest_tower(server)
        fly_to(gcs, home, np.array([tower[0], tower[1], server.world.state.positions[0, 2]]))

        warning = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("Collision"))
        gcs.wait("GLOBAL_POSITION_INT")  # a few ticks more in contact

        assert warning.text == "Collision with a tower"
        assert warning.severity == mav.MAV_SEVERITY_WARNING
        assert server.autopilot(0).armed and server.world.active[0]
        assert server.autopilot(0).counters.collisions == 1  # counted once per contact
    finally:
        gcs.close()


def test_guided_flight_stops_at_the_altitude_floor_and_landing_still_lands(
    mission: Any, running: list[MavlinkServer]
) -> None:
    gcs = start(running, mission, n=1)
    server = running[0]
    floor = server.mission.area.altitude.min
    try:
        take_off(gcs, height=floor + 3.0)

        gcs.fly_velocity(1, (0.0, 0.0, 1.0), 6.0)  # 1 m/s down for 6 s: 3 m past the floor
        pos = server.world.state.positions[0]
        height = pos[2] - server.world.ground(pos[None, :])[0]
        assert height == pytest.approx(floor, abs=0.05)

        assert gcs.command(1, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND)
        assert server.autopilot(0).height == pytest.approx(0.0, abs=0.05)
    finally:
        gcs.close()


def test_sim_world_reset_follows_the_mission_map_schedule(mission: Any) -> None:
    # Socketless: the default (param 2 = 0) reset changes the map every map_change_period.
    server = MavlinkServer(mission, n_vehicles=2, ports=PortPlan(None, 10, None, None))
    period = mission.world.map_change_period
    maps = []
    for _ in range(2 * period):
        server.world.reset()
        maps.append(server.world.map_number)
    assert maps == [0] * (period - 1) + [1] * period + [2]


# ------------------------------------------------------- start-up, time sync, system time


def test_startup_delays_hold_back_the_fix_home_and_arming(
    mission: Any, running: list[MavlinkServer]
) -> None:
    # Prepare: GPS fix after 2 s and a good position estimate (and with it home and the
    # pre-arm checks) after 4 s of vehicle time, at speedup 10: 0.4 s of wall time.
    base = free_base(10, 1)
    server = MavlinkServer(
        mission,
        n_vehicles=1,
        flavour="ardupilot",
        speedup=SPEEDUP,
        ports=PortPlan(base, 10, None, None),
        gps_delay=2.0,
        ekf_delay=4.0,
    )
    server.start()
    running.append(server)
    gcs = Client(f"tcp:127.0.0.1:{base}")
    try:
        gcs.wait("HEARTBEAT")
        gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 10, 1)

        # Execute: watch the first 6 vehicle seconds, trying to arm early.
        early_gps = gcs.wait("GPS_RAW_INT")
        early_position = gcs.wait("GLOBAL_POSITION_INT")
        early_status = gcs.wait("SYS_STATUS")
        assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        refused = gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        why = gcs.wait("STATUSTEXT", lambda m: m.text.startswith("Arm: "))
        home_early = gcs.command(1, mav.MAV_CMD_GET_HOME_POSITION)
        fixed = gcs.wait("GPS_RAW_INT", lambda m: m.fix_type == mav.GPS_FIX_TYPE_3D_FIX)
        first_fix = gcs.wait("GLOBAL_POSITION_INT", lambda m: m.lat != 0)
        home = gcs.wait("HOME_POSITION")  # announced once it is set
        local = gcs.wait("LOCAL_POSITION_NED")
        healthy = gcs.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & 0x10000000)
        armed = gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

        # Assert: as ArduPilot: positions at lat = lon = 0 before the fix, no pre-arm
        # health, arming FAILED with a reason, no home; the fix at 2 s; home, local position
        # and arming from 4 s.
        assert early_gps.fix_type == mav.GPS_FIX_TYPE_NO_FIX and early_gps.lat == 0
        assert early_position.time_boot_ms < 2000 and early_position.lat == 0
        assert not early_status.onboard_control_sensors_health & 0x10000000
        assert not early_status.onboard_control_sensors_health & 0x20  # GPS
        assert refused == mav.MAV_RESULT_FAILED
        assert home_early == mav.MAV_RESULT_FAILED
        assert 2000 <= fixed.time_usec / 1000 < 3000
        assert 2000 <= first_fix.time_boot_ms < 3000
        assert home is not None and local.time_boot_ms >= 4000
        assert healthy.onboard_control_sensors_health & 0x20
        assert armed == mav.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
    assert why.text in ("Arm: Gyros inconsistent", "Arm: AHRS: waiting for home")


def test_timesync_is_answered_and_system_time_streams(
    mission: Any, running: list[MavlinkServer]
) -> None:
    gcs = start(running, mission, n=1)
    server = running[0]
    try:
        # Execute: a TIMESYNC request as MAVSDK sends it (tc1 = 0, ts1 = our clock in ns).
        before = server.now
        gcs.mav.timesync_send(0, 123_456_789)
        reply = gcs.wait("TIMESYNC", lambda m: m.ts1 == 123_456_789)
        after = server.now
        own = gcs.wait("TIMESYNC", lambda m: m.tc1 == 0)  # ArduPilot asks too, every 10 s
        system_time = gcs.wait("SYSTEM_TIME")  # EXTRA3, asked for by the data stream

        # Assert: the vehicle's clock in ns, echoing ours; the UNIX time near now.
        assert before * 1e9 - 1e6 <= reply.tc1 <= after * 1e9 + 1e6
        assert own.ts1 > 0
        assert abs(system_time.time_unix_usec / 1e6 - time.time()) < 60 + server.now
        assert system_time.time_boot_ms == pytest.approx(server.now * 1000, abs=500)
    finally:
        gcs.close()


def test_a_burst_of_world_resets_gets_one_per_physics_step(
    mission: Any, running: list[MavlinkServer]
) -> None:
    gcs = start(running, mission)
    server = running[0]
    try:
        frames = [
            gcs.mav.command_long_encode(1, 1, SIM_CMD_RESET, 0, 0, 2, seed, 0, 0, 0, 0).pack(
                gcs.mav
            )
            for seed in (1, 2, 3)
        ]
        gcs.conn.write(b"".join(frames))  # one TCP write: handled within one tick

        results = [gcs.wait("COMMAND_ACK").result for _ in frames]

        rejected = mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert results == [mav.MAV_RESULT_ACCEPTED, rejected, rejected]
        assert server.world.episode == 1
        gcs.wait("GLOBAL_POSITION_INT")  # sent by a later tick than the ACKs
        assert gcs.command(1, SIM_CMD_RESET, 0, 1) == mav.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
