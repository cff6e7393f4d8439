"""The simulated autopilot's own geofence: the mission protocol for fences, the fence
parameters, breaches and the breach action, socketless with real pymavlink frames.

The client side of the protocol here is written out by hand, message by message, so that
each test reads as what goes over the wire; the companion's own client is tested against
it over sockets in tests/companion/test_autopilot_fence.py.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_mavlink_autopilot import ORIGIN, Bench

from sim_vehicle.fence import fence_names

FENCE = mav.MAV_MISSION_TYPE_FENCE
BOX = [(-30.0, -30.0), (30.0, -30.0), (30.0, 30.0), (-30.0, 30.0)]
STEP = 5.0 * 0.02 + 1e-9
"""How far 5 m/s goes in one physics tick (and a rounding error): one check past the edge."""


def vertex(east: float, north: float, count: int, command: int = 5001) -> dict[str, Any]:
    lat, lon, _ = pymap3d.enu2geodetic(east, north, 0.0, *ORIGIN)
    return {
        "command": command,
        "param1": float(count),
        "x": round(lat * 1e7),
        "y": round(lon * 1e7),
    }


def polygon(points: list[tuple[float, float]], command: int = 5001) -> list[dict[str, Any]]:
    return [vertex(e, n, len(points), command) for e, n in points]


def upload(bench: Bench, items: list[dict[str, Any]], mission_type: int = FENCE) -> list[Any]:
    """A client's upload, answering each request; every message the vehicle sent."""
    got = bench.send(bench.gcs.mission_count_encode(1, 1, len(items), mission_type))
    seen = list(got)
    while got and got[0].get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
        it = items[got[0].seq]
        msg = bench.gcs.mission_item_int_encode(
            1, 1, got[0].seq, mav.MAV_FRAME_GLOBAL, it["command"], 0, 0,
            it["param1"], 0, 0, 0, it["x"], it["y"], 0.0, mission_type,
        )  # fmt: skip
        got = bench.send(msg)
        seen += got
    return seen


def download(bench: Bench, mission_type: int = FENCE) -> list[Any]:
    (count,) = bench.send(bench.gcs.mission_request_list_encode(1, 1, mission_type))
    assert count.get_type() == "MISSION_COUNT" and count.mission_type == mission_type
    items = []
    for seq in range(count.count):
        (item,) = bench.send(bench.gcs.mission_request_int_encode(1, 1, seq, mission_type))
        items.append(item)
    assert bench.send(bench.gcs.mission_ack_encode(1, 1, 0, mission_type)) == []
    return items


def set_params(bench: Bench, **values: float) -> None:
    for name, value in values.items():
        kind = bench.ap.params[name][1]
        wire = float(value)
        if bench.ap.flavour == "px4" and kind == mav.MAV_PARAM_TYPE_INT32:  # bytewise
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        bench.send(bench.gcs.param_set_encode(1, 1, name.encode(), wire, kind))
        assert bench.ap.param(name) == value


def texts(out: list[Any]) -> list[str]:
    return [m.text for m in out if m.get_type() == "STATUSTEXT"]


def fence_health(bench: Bench) -> bool:
    return bool(bench.ap._sys_status().onboard_control_sensors_health & 0x100000)


@pytest.mark.parametrize(
    ("flavour", "request_kind"), [("ardupilot", "MISSION_REQUEST"), ("px4", "MISSION_REQUEST_INT")]
)
def test_a_fence_uploads_item_by_item_and_reads_back_the_same(
    flavour: str, request_kind: str
) -> None:
    bench = Bench(flavour)
    items = polygon(BOX)

    seen = upload(bench, items)
    back = download(bench)

    assert [m.get_type() for m in seen] == [request_kind] * 4 + ["MISSION_ACK"]
    assert [m.seq for m in seen[:4]] == [0, 1, 2, 3]
    assert all((m.target_system, m.target_component) == (255, 190) for m in seen)
    assert seen[-1].type == mav.MAV_MISSION_ACCEPTED and seen[-1].mission_type == FENCE
    assert [(m.command, m.param1, m.x, m.y, m.frame) for m in back] == [
        (5001, 4.0, it["x"], it["y"], mav.MAV_FRAME_GLOBAL) for it in items
    ]
    assert len(bench.ap.fence.zones) == 1
    assert download(bench, mav.MAV_MISSION_TYPE_MISSION) == []  # the other types are apart


@pytest.mark.parametrize(
    ("items", "result"),
    [
        ([vertex(0, 0, 4), vertex(10, 0, 4), vertex(0, 10, 4)], mav.MAV_MISSION_INVALID_PARAM1),
        (polygon(BOX[:2]), mav.MAV_MISSION_INVALID_PARAM1),  # a polygon needs 3 vertices
        ([{**vertex(0, 0, 3), "command": 16}] * 3, mav.MAV_MISSION_UNSUPPORTED),
    ],
    ids=["count_mismatch", "two_vertices", "not_a_fence_command"],
)
def test_a_bad_fence_is_refused_and_the_old_one_stays(
    items: list[dict[str, Any]], result: int
) -> None:
    bench = Bench("ardupilot")
    upload(bench, polygon(BOX))

    seen = upload(bench, items)

    assert seen[-1].get_type() == "MISSION_ACK" and seen[-1].type == result
    assert len(download(bench)) == 4


def test_items_out_of_order_are_refused_and_a_repeated_one_is_asked_past() -> None:
    bench = Bench("px4")
    items = polygon(BOX)
    bench.send(bench.gcs.mission_count_encode(1, 1, 4, FENCE))

    def item(seq: int) -> list[Any]:
        it = items[seq]
        return bench.send(
            bench.gcs.mission_item_int_encode(
                1, 1, seq, 0, 5001, 0, 0, 4.0, 0, 0, 0, it["x"], it["y"], 0, FENCE
            )
        )

    first = item(0)
    again = item(0)  # the request for 1 was "lost": the client sends 0 again
    skipped = item(2)

    assert first[0].seq == 1 and again[0].seq == 1
    assert skipped[0].get_type() == "MISSION_ACK"
    assert skipped[0].type == mav.MAV_MISSION_INVALID_SEQUENCE
    assert download(bench) == []  # nothing half-uploaded is kept


def test_clear_all_empties_the_fence() -> None:
    bench = Bench("ardupilot")
    upload(bench, polygon(BOX))

    (ack,) = bench.send(bench.gcs.mission_clear_all_encode(1, 1, FENCE))

    assert ack.type == mav.MAV_MISSION_ACCEPTED
    assert download(bench) == [] and bench.ap.fence.zones == []


def test_fence_names_read_like_ardupilot_s() -> None:
    assert fence_names(4) == "Polygon fence"
    assert fence_names(1 | 4) == "Max Alt and Polygon fences"
    assert fence_names(1 | 2 | 4) == "Max Alt, Circle and Polygon fences"


def take_off(bench: Bench, height: float) -> None:
    """Arm and take off to ``height`` above home (PX4: MIS_TAKEOFF_ALT), until in the air."""
    if bench.ap.flavour == "ardupilot":
        assert bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    else:
        set_params(bench, MIS_TAKEOFF_ALT=height)
    assert bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    altitude = height if bench.ap.flavour == "ardupilot" else math.nan
    assert bench.command(mav.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, altitude) == mav.MAV_RESULT_ACCEPTED
    while bench.ap.landed_state != mav.MAV_LANDED_STATE_IN_AIR:
        bench.run(0.5)
        assert bench.now < 60.0, "never got into the air"
    bench.run(1.0)


def arm_fenced(flavour: str, **params: float) -> Bench:
    bench = Bench(flavour)
    upload(bench, polygon(BOX))
    set_params(bench, **params)
    take_off(bench, 10.0)
    return bench


ARDU_FENCE = {"FENCE_TYPE": 13, "FENCE_ALT_MAX": 25.0, "FENCE_ALT_MIN": 5.0, "FENCE_ENABLE": 1}


@pytest.mark.parametrize(("action", "mode"), [(1, "RTL"), (4, "BRAKE"), (2, "LAND")])
def test_ardupilot_answers_a_polygon_breach_with_fence_action(action: int, mode: str) -> None:
    bench = arm_fenced("ardupilot", **ARDU_FENCE, FENCE_ACTION=action)
    out = bench.run(0.1)
    assert "Min Alt fence enabled (auto enable)" in texts(bench.sent)

    bench.velocity_ned(0.0, 5.0, 0.0)  # east, out of the box
    while bench.ap.mode.name == "GUIDED":
        bench.velocity_ned(0.0, 5.0, 0.0)
        out = bench.run(0.02)
        assert bench.now < 30

    assert bench.ap.mode.name == mode
    assert 30.0 <= bench.pos[0] <= 30.0 + STEP  # caught at the first check past the edge
    assert texts(out)[:2] == ["Polygon fence breached", "Manual recovery started"]
    assert not fence_health(bench)


def test_ardupilot_rtl_brings_it_back_and_the_breach_clears() -> None:
    bench = arm_fenced("ardupilot", **ARDU_FENCE, FENCE_ACTION=1)
    while bench.ap.mode.name == "GUIDED":
        bench.velocity_ned(0.0, 5.0, 0.0)
        bench.run(0.1)

    out = bench.run(20.0)

    assert "Fence breach cleared" in texts(out) and fence_health(bench)
    assert bench.pos[0] < 30.0


def test_ardupilot_ceiling_and_floor_are_heights_above_home() -> None:
    bench = arm_fenced("ardupilot", **ARDU_FENCE, FENCE_ACTION=1)
    while bench.ap.mode.name == "GUIDED":
        bench.velocity_ned(0.0, 0.0, -2.0)  # up
        out = bench.run(0.1)

    assert texts(out)[0] == "Max Alt fence breached"
    assert 25.0 <= bench.pos[2] - bench.ap.home_enu[2] <= 25.3


def test_ardupilot_does_nothing_with_the_fence_off_or_report_only() -> None:
    for params in ({**ARDU_FENCE, "FENCE_ENABLE": 0}, {**ARDU_FENCE, "FENCE_ACTION": 0}):
        bench = arm_fenced("ardupilot", **params)
        for _ in range(100):
            bench.velocity_ned(0.0, 5.0, 0.0)
            bench.run(0.1)
        assert bench.ap.mode.name == "GUIDED" and bench.pos[0] > 40.0


def test_ardupilot_lands_through_its_floor_without_a_breach() -> None:
    bench = arm_fenced("ardupilot", **ARDU_FENCE, FENCE_ACTION=1)
    assert bench.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED

    out = bench.run(30.0)

    assert bench.ap.mode.name == "LAND" and not bench.ap.armed
    assert not any("breached" in t for t in texts(out))


def test_ardupilot_refuses_to_arm_outside_its_fence() -> None:
    bench = Bench("ardupilot", home=(40.0, 0.0, 0.0))
    upload(bench, polygon(BOX))
    set_params(bench, **ARDU_FENCE)
    assert bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED

    result = bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    assert result == mav.MAV_RESULT_FAILED
    assert "PreArm: Vehicle breaching Polygon fence" in texts(bench.ap.outbox(bench.now))


def test_ardupilot_refuses_a_band_thinner_than_twice_the_margin() -> None:
    bench = Bench("ardupilot")
    upload(bench, polygon(BOX))
    set_params(bench, **{**ARDU_FENCE, "FENCE_ALT_MAX": 8.0, "FENCE_MARGIN": 2.0})
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)

    assert bench.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
    assert "PreArm: FENCE_MARGIN too big" in texts(bench.ap.outbox(bench.now))


@pytest.mark.parametrize(
    ("action", "mode"), [(2, "AUTO.LOITER"), (3, "AUTO.RTL"), (5, "AUTO.LAND")]
)
def test_px4_answers_a_breach_with_gf_action(action: int, mode: str) -> None:
    bench = arm_fenced("px4", GF_ACTION=action)
    bench.velocity_ned(0.0, 0.0, 0.0)
    bench.run(0.1)
    assert bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED

    while bench.ap.mode.name == "OFFBOARD":
        bench.velocity_ned(-5.0, 0.0, 0.0)  # south, out of the box
        out = bench.run(0.02)
        assert bench.now < 30

    assert bench.ap.mode.name == mode
    assert -30.0 - STEP <= bench.pos[1] <= -30.0
    assert texts(out)[0] == "Geofence violation: fence"


def test_px4_max_vertical_distance_is_a_ceiling_above_home() -> None:
    bench = arm_fenced("px4", GF_ACTION=2, GF_MAX_VER_DIST=20.0)
    bench.velocity_ned(0.0, 0.0, 0.0)
    bench.run(0.1)
    bench.command(mav.MAV_CMD_DO_SET_MODE, 1, 6)

    while bench.ap.mode.name == "OFFBOARD":
        bench.velocity_ned(0.0, 0.0, -2.0)
        out = bench.run(0.1)

    assert texts(out)[0] == "Geofence violation: max altitude"
    assert 20.0 <= bench.pos[2] <= 20.3
    assert np.isclose(bench.ap.vel_enu[2], 0.0) or bench.ap.mode.name == "AUTO.LOITER"


def test_ardupilot_confirms_a_fence_action_set_as_real32_like_the_sitl() -> None:
    bench = Bench("ardupilot")
    bench.send(bench.gcs.param_set_encode(1, 1, b"FENCE_ACTION", 4.0, mav.MAV_PARAM_TYPE_INT8))
    (confirm,) = [m for m in bench.ap.outbox(bench.now) if m.get_type() == "PARAM_VALUE"]
    (read,) = bench.send(bench.gcs.param_request_read_encode(1, 1, b"FENCE_ACTION", -1))

    assert (confirm.param_value, confirm.param_type) == (4.0, mav.MAV_PARAM_TYPE_REAL32)
    assert (read.param_value, read.param_type) == (4.0, mav.MAV_PARAM_TYPE_INT8)
