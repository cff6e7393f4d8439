"""The socketless autopilot, driven with real pymavlink frames from a ground station (255/190).

Physics here is a perfect velocity tracker over flat ground at 0 m, so each test reads as
the autopilot's own behaviour; the flights over real sockets are in
test_mavlink_endpoints.py.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sim_vehicle.autopilot import PROFILES, Autopilot, AutopilotConfig, px4_custom_mode

ORIGIN = (36.3725, 127.3620, 60.0)
DT = 0.02


class Bench:
    """A ground station talking to one autopilot, and a trivial world under it."""

    def __init__(self, flavour: str, home: tuple[float, float, float] = (3.0, -4.0, 0.0)):
        self.ap = Autopilot(
            AutopilotConfig(system_id=1, flavour=flavour, origin=ORIGIN, home_enu=home)  # type: ignore[arg-type]
        )
        self.gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mav.MAVLink(None)
        self.now = 0.0
        self.pos = np.array(home, dtype=float)
        self.vel = np.zeros(3)
        self.sent: list[Any] = []
        self.ap.update(0.0, self.pos, self.vel, 0.0)
        self.sent += self.ap.outbox(0.0)

    def wire(self, msg: Any) -> Any:
        """The message as the autopilot would receive it: packed and parsed again."""
        (parsed,) = self.parser.parse_buffer(msg.pack(self.gcs))
        return parsed

    def send(self, msg: Any) -> list[Any]:
        return self.ap.handle(self.wire(msg), self.now)

    def command(self, command: int, *params: float) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        replies = self.send(self.gcs.command_long_encode(1, 1, command, 0, *p))
        acks = [r for r in replies if r.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == (255, 190)
        self.replies = replies
        return int(acks[0].result)

    def run(self, seconds: float) -> list[Any]:
        out: list[Any] = []
        for _ in range(round(seconds / DT)):
            self.now += DT
            self.vel = self.ap.velocity_setpoint_enu
            self.pos = self.pos + self.vel * DT
            if self.pos[2] < 0:
                self.pos[2], self.vel[2] = 0.0, 0.0
            self.ap.update(self.now, self.pos, self.vel, 0.0)
            out += self.ap.outbox(self.now)
        self.sent += out
        return out

    def velocity_ned(self, vn: float, ve: float, vd: float, mask: int = 0x9C7) -> None:
        self.send(
            self.gcs.set_position_target_local_ned_encode(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
            )
        )

    def heartbeats(self, out: list[Any]) -> list[Any]:
        return [m for m in out if m.get_type() == "HEARTBEAT"]


def fly_up(bench: Bench, height: float = 5.0) -> None:
    if bench.ap.flavour == "ardupilot":
        assert bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    altitude = height if bench.ap.flavour == "ardupilot" else math.nan
    assert bench.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, altitude) == mav.MAV_RESULT_ACCEPTED
    # ArduCopter spools up for ~4 s after arming before it lifts off (docs/sim_vehicle.md).
    for _ in range(30):
        bench.run(0.5)
        if bench.ap.landed_state == mav.MAV_LANDED_STATE_IN_AIR:
            break
    assert bench.ap.landed_state == mav.MAV_LANDED_STATE_IN_AIR


@pytest.mark.parametrize(
    ("flavour", "autopilot", "custom_mode"),
    [("ardupilot", 3, 0), ("px4", 12, px4_custom_mode(3))],
)
def test_heartbeat_names_the_flavour_and_its_initial_mode(
    flavour: str, autopilot: int, custom_mode: int
) -> None:
    hb = Bench(flavour).ap.heartbeat()

    assert (hb.type, hb.autopilot, hb.custom_mode) == (2, autopilot, custom_mode)
    assert hb.base_mode == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mav.MAV_STATE_STANDBY


def test_ardupilot_sends_only_heartbeats_until_streams_are_requested() -> None:
    bench = Bench("ardupilot")

    quiet = {m.get_type() for m in bench.run(3.0)}
    bench.send(bench.gcs.request_data_stream_encode(1, 1, mav.MAV_DATA_STREAM_POSITION, 4, 1))
    streamed = [m.get_type() for m in bench.run(2.0)]

    assert quiet == {"HEARTBEAT"}
    assert {"HOME_POSITION", "GPS_GLOBAL_ORIGIN"} <= {m.get_type() for m in bench.sent[:3]}
    assert 7 <= streamed.count("GLOBAL_POSITION_INT") <= 9
    assert "ATTITUDE" not in streamed


def test_px4_streams_by_default_and_set_message_interval_changes_a_rate() -> None:
    bench = Bench("px4")

    before = [m.get_type() for m in bench.run(2.0)]
    result = bench.command(
        mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000
    )
    after = [m.get_type() for m in bench.run(1.0)]

    assert {"SYS_STATUS", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "ATTITUDE"} <= set(before)
    assert result == mav.MAV_RESULT_ACCEPTED
    assert 19 <= after.count("LOCAL_POSITION_NED") <= 21


def test_sys_status_reports_healthy_sensors_and_the_prearm_bit() -> None:
    status = Bench("px4").ap._sys_status()

    wanted = 0x1 | 0x2 | 0x4 | 0x20 | 0x10000000
    for field in ("present", "enabled", "health"):
        assert getattr(status, f"onboard_control_sensors_{field}") & wanted == wanted
    assert 0 < status.battery_remaining <= 100


def test_global_position_comes_from_the_mission_origin_through_pymap3d() -> None:
    bench = Bench("px4", home=(100.0, 200.0, 0.0))

    pos = bench.ap._global_position_int()

    lat, lon, alt = pymap3d.enu2geodetic(100.0, 200.0, 0.0, *ORIGIN)
    assert pos.lat == round(lat * 1e7) and pos.lon == round(lon * 1e7)
    assert pos.alt == round(alt * 1000) and pos.relative_alt == 0


def test_arming_is_acked_to_the_sender_and_sends_a_heartbeat_at_once() -> None:
    bench = Bench("ardupilot")

    result = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    out = bench.ap.outbox(bench.now)

    assert result == mav.MAV_RESULT_ACCEPTED
    (hb,) = bench.heartbeats(out)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert any(m.get_type() == "STATUSTEXT" and m.text == "Arming motors" for m in out)


def test_refused_commands_get_denied_or_temporarily_rejected() -> None:
    ardu = Bench("ardupilot")
    px4 = Bench("px4")

    takeoff_disarmed = ardu.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 5.0)
    ardu.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    takeoff_not_guided = ardu.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 5.0)
    offboard_without_setpoints = px4.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    unknown_mode = px4.command(mav.MAV_CMD_DO_SET_MODE, 129, 42, 0)
    unsupported = px4.command(mav.MAV_CMD_DO_FENCE_ENABLE, 1)

    assert takeoff_disarmed == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert takeoff_not_guided == mav.MAV_RESULT_DENIED
    assert offboard_without_setpoints == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert unknown_mode == mav.MAV_RESULT_DENIED
    assert unsupported == mav.MAV_RESULT_UNSUPPORTED


def test_disarming_in_flight_is_denied_and_arming_while_flying_changes_nothing() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)

    disarm = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    arm = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    assert disarm == mav.MAV_RESULT_DENIED
    assert arm == mav.MAV_RESULT_ACCEPTED
    assert bench.ap.armed


def test_ardupilot_guided_velocity_lasts_guid_timeout_then_stops() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    bench.send(bench.gcs.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.5, mav.MAV_PARAM_TYPE_REAL32))

    bench.velocity_ned(2.0, 0.0, 0.0, mask=0xDC7)
    bench.run(1.4)
    still_moving = bench.ap.velocity_setpoint_enu.copy()
    bench.run(0.2)

    np.testing.assert_allclose(still_moving, [0.0, 2.0, 0.0])
    assert np.abs(bench.ap.velocity_setpoint_enu[:2]).max() < 0.1


def test_setpoints_outside_guided_are_ignored_by_ardupilot() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 5)

    bench.velocity_ned(2.0, 0.0, 0.0)
    bench.run(0.5)

    assert np.abs(bench.ap.velocity_setpoint_enu).max() < 0.01


def test_px4_takeoff_with_nan_climbs_to_mis_takeoff_alt_then_loiters() -> None:
    bench = Bench("px4")
    bench.send(bench.gcs.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mav.MAV_PARAM_TYPE_REAL32))
    bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    result = bench.command(mav.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    modes = [hb.custom_mode for hb in bench.heartbeats(bench.run(8.0))]

    assert result == mav.MAV_RESULT_ACCEPTED
    assert bench.ap.mode.name == "AUTO.LOITER"
    assert px4_custom_mode(4, 2) in modes and modes[-1] == px4_custom_mode(4, 3)
    assert bench.pos[2] == pytest.approx(4.0, abs=0.15)


def test_px4_offboard_needs_streaming_setpoints_and_falls_back_to_hold() -> None:
    bench = Bench("px4")
    fly_up(bench)

    bench.velocity_ned(0.0, 1.0, 0.0)
    accepted = bench.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    bench.run(0.9)
    in_offboard = bench.ap.mode.name
    bench.run(0.2)

    assert accepted == mav.MAV_RESULT_ACCEPTED
    assert in_offboard == "OFFBOARD"
    assert bench.ap.mode.name == "AUTO.LOITER"


def test_land_descends_lands_and_disarms() -> None:
    bench = Bench("px4")
    fly_up(bench)

    result = bench.command(mav.MAV_CMD_NAV_LAND)
    bench.run(3.0)
    descending = bench.ap.landed_state
    bench.run(6.0)

    assert result == mav.MAV_RESULT_ACCEPTED
    assert descending == mav.MAV_LANDED_STATE_LANDING
    assert bench.ap.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    assert not bench.ap.armed


def test_rtl_flies_home_and_lands() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    bench.velocity_ned(3.0, 0.0, 0.0)
    bench.run(2.0)

    result = bench.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    heights = [bench.run(1.0) and bench.pos[2] for _ in range(60)]

    # ArduCopter climbs to RTL_ALT (15 m) first, waits RTL_LOIT_TIME over home, then lands.
    assert result == mav.MAV_RESULT_ACCEPTED
    assert max(heights) == pytest.approx(15.0, abs=0.2)
    np.testing.assert_allclose(bench.pos, [3.0, -4.0, 0.0], atol=0.6)
    assert not bench.ap.armed


def test_global_int_position_target_is_flown_to() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    lat, lon, _ = pymap3d.enu2geodetic(13.0, -4.0, 0.0, *ORIGIN)

    bench.send(
        bench.gcs.set_position_target_global_int_encode(
            0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8,
            round(lat * 1e7), round(lon * 1e7), 8.0, 0, 0, 0, 0, 0, 0, 0, 0,
        )
    )  # fmt: skip
    bench.run(12.0)

    np.testing.assert_allclose(bench.pos, [13.0, -4.0, 8.0], atol=0.1)


def test_parameters_list_read_and_set_with_their_types() -> None:
    px4 = Bench("px4")
    ardu = Bench("ardupilot")

    listing = px4.send(px4.gcs.param_request_list_encode(1, 1))
    sys_id = px4.send(px4.gcs.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1))
    ardu.send(ardu.gcs.param_set_encode(1, 1, b"WPNAV_SPEED", 250.0, mav.MAV_PARAM_TYPE_REAL32))
    (confirmed,) = [m for m in ardu.ap.outbox(0.0) if m.get_type() == "PARAM_VALUE"]
    (sysid_ardu,) = ardu.send(ardu.gcs.param_request_read_encode(1, 1, b"", 0))

    names = {m.param_id for m in listing}
    assert {"MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "COM_OF_LOSS_T", "MAV_SYS_ID"} <= names
    assert all(m.param_count == len(listing) for m in listing)
    (value,) = sys_id
    assert value.param_type == mav.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", value.param_value))[0] == 1  # bytewise
    assert (confirmed.param_id, confirmed.param_value) == ("WPNAV_SPEED", 250.0)
    assert ardu.ap.horizontal_speed_limit == 2.5
    assert sysid_ardu.param_id == "MAV_SYSID" and sysid_ardu.param_value == 1.0  # C cast


def test_requested_messages_follow_their_ack() -> None:
    bench = Bench("px4")

    bench.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    version = bench.replies
    bench.command(mav.MAV_CMD_GET_HOME_POSITION)
    home = bench.replies
    capabilities = bench.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)

    assert [m.get_type() for m in version] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert version[1].capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert [m.get_type() for m in home] == ["COMMAND_ACK", "HOME_POSITION"]
    assert capabilities == mav.MAV_RESULT_ACCEPTED


def test_messages_for_another_system_are_counted_and_ignored() -> None:
    bench = Bench("ardupilot")

    replies = bench.ap.handle(
        bench.wire(bench.gcs.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), 0.0
    )

    assert replies == []
    assert bench.ap.counters.other_system == 1
    assert not bench.ap.armed


def test_set_mode_message_changes_mode() -> None:
    bench = Bench("ardupilot")

    bench.send(bench.gcs.set_mode_encode(1, 1, 4))

    assert bench.ap.mode.name == "GUIDED"
    assert bench.heartbeats(bench.ap.outbox(0.0))[0].custom_mode == 4


def test_command_int_is_handled_like_command_long() -> None:
    bench = Bench("ardupilot")
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
    bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    (ack,) = bench.send(
        bench.gcs.command_int_encode(1, 1, 6, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 3.0)
    )
    bench.run(10.0)

    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert bench.pos[2] == pytest.approx(3.0, abs=0.15)


def test_ardupilot_stream_rate_parameters_start_streams() -> None:
    bench = Bench("ardupilot")

    bench.send(bench.gcs.param_set_encode(1, 1, b"MAV1_POSITION", 5.0, mav.MAV_PARAM_TYPE_INT16))
    streamed = [m.get_type() for m in bench.run(2.0)]

    assert 9 <= streamed.count("LOCAL_POSITION_NED") <= 11
    assert bench.ap.param("MAV1_POSITION") == 5


def test_nan_in_unused_command_params_is_read_as_unused() -> None:
    # MAVSDK 4.1 fills unused params with NaN (seen on the wire against this simulator).
    bench = Bench("px4")

    armed = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, *[math.nan] * 6)
    mode = bench.command(mav.MAV_CMD_DO_SET_MODE, 129, 4, 3, math.nan, math.nan)

    assert armed == mode == mav.MAV_RESULT_ACCEPTED
    assert bench.ap.armed and bench.ap.mode.name == "AUTO.LOITER"


def test_ardupilot_stays_in_land_after_landing_and_refuses_to_arm_there() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    bench.command(mav.MAV_CMD_NAV_LAND)
    bench.run(16.0)  # 10 s down at LAND_SPEED, a second to detect it, 2 s to disarm
    landed = not bench.ap.armed

    rearm = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    assert landed and bench.ap.mode.name == "LAND"
    assert rearm == mav.MAV_RESULT_FAILED  # "Arm: Mode not armable", as ArduPilot's arm checks


# ------------------------------------------------ what the ArduCopter SITL does (issue 11)


def sitl_booting() -> tuple[Autopilot, Bench]:
    """A Bench whose autopilot boots as the measured ArduCopter SITL (PROFILES)."""
    bench = Bench("ardupilot")
    config = AutopilotConfig(
        system_id=1, flavour="ardupilot", origin=ORIGIN, home_enu=(3.0, -4.0, 0.0),
        **PROFILES["arducopter-sitl"],  # type: ignore[arg-type]  # rc_throttle is an int
    )  # fmt: skip
    bench.ap = Autopilot(config)
    bench.ap.update(0.0, bench.pos, bench.vel, 0.0)
    bench.sent = bench.ap.outbox(0.0)
    return bench.ap, bench


def test_the_sitl_profile_boots_as_the_sitl_was_measured() -> None:
    ap, bench = sitl_booting()
    bench.send(bench.gcs.request_data_stream_encode(1, 1, mav.MAV_DATA_STREAM_ALL, 4, 1))

    silent = {m.get_type() for m in bench.run(2.4)}
    zeros = [m for m in bench.run(7.4) if m.get_type() == "GLOBAL_POSITION_INT"]
    bench.run(0.4)
    fixed = [m for m in bench.run(9.9) if m.get_type() == "GLOBAL_POSITION_INT"]
    home = [m for m in bench.sent if m.get_type() == "HOME_POSITION"]
    stabilize_ok = bench.run(3.5) and ap.prearm_failures()
    guided = bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
    reasons = ap.prearm_failures()
    refused = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    bench.run(18.0)
    accepted = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    assert "GLOBAL_POSITION_INT" not in silent and "SYS_STATUS" not in silent
    assert zeros and all(m.lat == m.lon == 0 for m in zeros)
    assert fixed and all(m.lat != 0 for m in fixed)
    assert len(home) == 1 and home[0].time_usec == pytest.approx(20e6, abs=0.05e6)
    assert stabilize_ok == []  # the pre-arm bit is set in STABILIZE at 23.5 s ...
    assert guided == mav.MAV_RESULT_ACCEPTED
    assert reasons == ["Need Position Estimate"]  # ... and clear again in GUIDED
    assert refused == mav.MAV_RESULT_FAILED
    assert accepted == mav.MAV_RESULT_ACCEPTED and bench.now >= 41.5


def test_ardupilot_flies_setpoints_in_the_middle_of_a_takeoff() -> None:
    bench = Bench("ardupilot")
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
    bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    bench.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 5.0)
    while bench.pos[2] < 2.0:
        bench.run(0.02)

    bench.velocity_ned(2.0, 1.0, 0.0)

    np.testing.assert_allclose(bench.ap.velocity_setpoint_enu, [1.0, 2.0, 0.0])
    assert bench.ap.landed_state == mav.MAV_LANDED_STATE_IN_AIR


def test_px4_flies_offboard_setpoints_the_moment_it_leaves_auto_takeoff() -> None:
    bench = Bench("px4")
    bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    bench.command(mav.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    while bench.pos[2] < 1.0:
        bench.run(0.02)

    bench.velocity_ned(2.0, 1.0, 0.0)
    offboard = bench.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0)

    assert offboard == mav.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(bench.ap.velocity_setpoint_enu, [1.0, 2.0, 0.0])
    assert bench.ap.landed_state == mav.MAV_LANDED_STATE_IN_AIR


def test_ardupilot_loiter_follows_the_throttle_stick_and_its_rc_override() -> None:
    ap, bench = sitl_booting()  # the SITL's RC: throttle at 1000
    bench.run(42.0)
    fly_up(bench)
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 5)
    bench.run(0.1)

    sinking = ap.velocity_setpoint_enu[2]
    bench.send(bench.gcs.rc_channels_override_encode(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0))
    bench.run(1.0)
    held = ap.velocity_setpoint_enu[2]
    bench.run(3.5)  # RC_OVERRIDE_TIME: the stick goes back to the RC's

    assert sinking == pytest.approx(-2.5)  # PILOT_SPEED_DN 0: PILOT_SPEED_UP
    assert abs(held) < 0.3
    assert ap.velocity_setpoint_enu[2] == pytest.approx(-2.5)


def test_ardupilot_interval_zero_goes_back_to_the_stream_parameter_rate() -> None:
    bench = Bench("ardupilot")
    bench.send(bench.gcs.param_set_encode(1, 1, b"MAV1_POSITION", 2.0, mav.MAV_PARAM_TYPE_INT16))
    interval = mav.MAV_CMD_SET_MESSAGE_INTERVAL
    bench.command(interval, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000)
    fast = [m.get_type() for m in bench.run(2.0)].count("GLOBAL_POSITION_INT")

    bench.command(interval, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0)
    back = [m.get_type() for m in bench.run(2.0)].count("GLOBAL_POSITION_INT")

    assert 19 <= fast <= 21 and 3 <= back <= 5


def north_commands(bench: Bench, speed: float, ticks: int) -> list[float]:
    """Ask for ``speed`` m/s north every 0.02 s; the velocity commanded after each tick."""
    bench.velocity_ned(speed, 0.0, 0.0)
    commands = []
    for _ in range(ticks):
        bench.run(0.02)
        commands.append(float(bench.ap.velocity_command_enu[1]))
        bench.velocity_ned(speed, 0.0, 0.0)
    return commands


def test_ardupilot_shapes_its_velocity_command_to_its_acceleration_and_jerk() -> None:
    bench = Bench("ardupilot")
    fly_up(bench)
    commands = north_commands(bench, 2.0, 150)

    rates = np.diff(commands) / 0.02
    assert bench.ap.velocity_setpoint_enu[1] == 2.0  # asked at once, ...
    assert max(rates) <= 2.5 + 1e-6  # ... flown at WPNAV_ACCEL at most, ...
    assert np.all(np.diff(rates) / 0.02 <= 5.0 + 1e-6)  # ... and PSC_JERK_XY
    assert commands[-1] == pytest.approx(2.0, abs=0.05)


def test_ardupilot_flies_zeroed_motion_limits_at_its_sanity_floors() -> None:
    """A PARAM_SET of 0 to an acceleration or jerk limit is stored and confirmed, as the
    autopilot does, and flown at ArduCopter's floor (WPNAV_ACCELERATION_MIN, 50 cm/s²):
    before, the motion model divided by it and the vehicle's loop died."""
    bench = Bench("ardupilot")
    for name in ("WPNAV_ACCEL", "WPNAV_ACCEL_Z", "PSC_JERK_XY", "PSC_JERK_Z"):
        bench.send(bench.gcs.param_set_encode(1, 1, name.encode(), 0.0, mav.MAV_PARAM_TYPE_REAL32))
    confirmed = {
        m.param_id: m.param_value for m in bench.ap.outbox(0.0) if m.get_type() == "PARAM_VALUE"
    }
    fly_up(bench)
    commands = north_commands(bench, 2.0, 400)

    assert confirmed == dict.fromkeys(
        ("WPNAV_ACCEL", "WPNAV_ACCEL_Z", "PSC_JERK_XY", "PSC_JERK_Z"), 0.0
    )
    rates = np.diff(commands) / 0.02
    assert 0.4 < max(rates) <= 0.5 + 1e-6  # 50 cm/s²
    assert commands[-1] > 1.0
