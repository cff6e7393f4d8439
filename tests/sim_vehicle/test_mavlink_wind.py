"""The vehicles' wind estimate on the wire, over loopback UDP to a listening pymavlink client.

ArduPilot's flavour sends ``WIND`` (ardupilotmega 168) in its EXTRA3 stream, at that
stream's rate (0 until asked, as the real ArduCopter); PX4's sends ``WIND_COV`` (common 231)
at 0.5 Hz by default. Both take SET_MESSAGE_INTERVAL for their own message and refuse the
other's. The values are compared with the simulator's own wind (truth read from the world,
never from the client): exactly with ``sensors.wind_noise_std`` 0, within the noise with it.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_mavlink_endpoints import Client

from missions import load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

SPEEDUP = 20.0
WIND_EN = (3.0, -1.0)
"""A steady mean wind (east, north), m/s: it blows toward the east-south-east, from 288.4°."""
CALM = {"sensors.wind_noise_std": 0.0, "world.plume.wind": list(WIND_EN)}
OWN = {"ardupilot": "WIND", "px4": "WIND_COV"}
OTHERS = {"ardupilot": mav.MAVLINK_MSG_ID_WIND_COV, "px4": mav.MAVLINK_MSG_ID_WIND}


class Watched:
    """One vehicle of ``flavour`` sending to a listening client (``udpin``), and the client."""

    def __init__(self, flavour: str, overrides: dict[str, Any]) -> None:
        self.mission = load_mission("quick", overrides)
        port = free_base(1, 1)
        self.client = Client(f"udpin:127.0.0.1:{port}")
        self.server = MavlinkServer(
            self.mission,
            n_vehicles=1,
            flavour=flavour,  # type: ignore[arg-type]
            speedup=SPEEDUP,
            ports=PortPlan(None, 10, port, None),
        )
        self.server.start()
        self.client.wait("HEARTBEAT")
        # pymavlink's udpin answers whoever it heard last: the vehicle.
        self.client.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self.client.close()
        self.server.stop()

    def truth_enu(self) -> np.ndarray:
        """(3,) the world's true wind now (east, north, 0)."""
        return np.array([*self.server.world.swarm.wind.vector, 0.0])

    def collect(self, kind: str, vehicle_s: float) -> list[tuple[float, Any, np.ndarray]]:
        """(vehicle time at receipt, message, true wind then) for ``vehicle_s`` seconds."""
        out = []
        end = time.monotonic() + vehicle_s / SPEEDUP
        while (left := end - time.monotonic()) > 0:
            msg = self.client.conn.recv_match(type=kind, blocking=True, timeout=left)
            if msg is not None:
                out.append((self.server.now, msg, self.truth_enu()))
        return out


@pytest.fixture()
def watched() -> Iterator[list[Watched]]:
    made: list[Watched] = []
    yield made
    for w in made:
        w.close()


def wind_enu(msg: Any) -> np.ndarray:
    """The air's velocity ENU from WIND (from-direction, speed) or WIND_COV (NED)."""
    if msg.get_type() == "WIND":
        to = math.radians(msg.direction) + math.pi
        return np.array([msg.speed * math.sin(to), msg.speed * math.cos(to), -msg.speed_z])
    return np.array([msg.wind_y, msg.wind_x, -msg.wind_z])


def rate(samples: list[tuple[float, Any, np.ndarray]]) -> float:
    """Messages per vehicle second: by the vehicle's own stamps where the message carries
    one (WIND_COV's ``time_usec``), else by the times of receipt, as the inverse of the
    least-squares interval (a busy host delays the client's reads now and then, and the
    first and last receipt alone were off by up to 5%)."""
    times = np.array(
        [msg.time_usec / 1e6 if hasattr(msg, "time_usec") else t for t, msg, _ in samples]
    )
    interval = np.polyfit(np.arange(len(times)), times, 1)[0]
    return float(1.0 / interval)


def test_ardupilot_sends_wind_in_extra3_at_the_rate_asked(watched: list[Watched]) -> None:
    # Prepare: an ArduPilot vehicle in a steady wind, its estimate without noise.
    w = Watched("ardupilot", CALM)
    watched.append(w)
    gcs = w.client

    # Execute: listen with the default (zero) stream rates; then EXTRA3 at 4 Hz; then WIND
    # alone at 1 Hz; then ask for PX4's WIND_COV.
    unasked = w.collect("WIND", 3.0)
    gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA3, 4, 1)
    gcs.wait("WIND")
    streamed = w.collect("WIND", 10.0)
    one_hz = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_WIND, 1e6)
    gcs.wait("WIND")
    slow = w.collect("WIND", 10.0)
    other = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_WIND_COV, 1e6)

    # Assert: nothing before it is asked (ArduPilot's streams start at 0), then the rates
    # asked for, each WIND the world's wind exactly: from 288.4° (-71.6° as ArduPilot
    # sends it, atan2(-east, -north)) at |wind|.
    assert unasked == []
    assert rate(streamed) == pytest.approx(4.0, rel=0.05)
    assert one_hz == mav.MAV_RESULT_ACCEPTED
    assert rate(slow) == pytest.approx(1.0, rel=0.05)
    assert other == mav.MAV_RESULT_DENIED
    for _, msg, _ in streamed + slow:
        assert msg.direction == pytest.approx(math.degrees(math.atan2(-3.0, 1.0)), abs=1e-4)
        assert msg.speed == pytest.approx(math.hypot(*WIND_EN), abs=1e-5)
        assert msg.speed_z == 0.0
        np.testing.assert_allclose(wind_enu(msg), [*WIND_EN, 0.0], atol=1e-5)


def test_px4_sends_wind_cov_at_half_a_hertz_and_at_the_interval_asked(
    watched: list[Watched],
) -> None:
    # Prepare: a PX4 vehicle in a steady wind, its estimate without noise.
    w = Watched("px4", CALM)
    watched.append(w)
    gcs = w.client

    # Execute: the default rate; then 4 Hz; then ask for ArduPilot's WIND.
    gcs.wait("WIND_COV")
    default = w.collect("WIND_COV", 12.0)
    fast_ack = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_WIND_COV, 2.5e5)
    gcs.wait("WIND_COV")
    fast = w.collect("WIND_COV", 10.0)
    other = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_WIND, 1e6)
    asked = gcs.command(1, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_WIND)

    # Assert: PX4's default 0.5 Hz, then 4 Hz; the air's velocity NED, as PX4's EKF2 gives
    # it (no vertical wind, a zero variance for a noiseless estimate, the altitude AMSL).
    assert rate(default) == pytest.approx(0.5, rel=0.05)
    assert fast_ack == mav.MAV_RESULT_ACCEPTED
    assert rate(fast) == pytest.approx(4.0, rel=0.05)
    assert (other, asked) == (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_DENIED)
    home_amsl = w.mission.area.origin.alt + w.server.world.homes[0, 2]
    for _, msg, _ in default + fast:
        assert (msg.wind_x, msg.wind_y, msg.wind_z) == (WIND_EN[1], WIND_EN[0], 0.0)
        assert (msg.var_horiz, msg.var_vert) == (0.0, 0.0)
        assert msg.wind_alt == pytest.approx(home_amsl, abs=1e-3)


# ArduPilot's flavour with -m slow: the same code path (the per-flavour message is tested
# above), 4 s more in the default run.
@pytest.mark.parametrize("flavour", [pytest.param("ardupilot", marks=pytest.mark.slow), "px4"])
def test_a_wandering_wind_is_reported_as_it_turns_within_the_estimate_noise(
    flavour: str, watched: list[Watched]
) -> None:
    # Prepare: a wind whose direction wanders (30° over 20 s) and gusts, an estimate with
    # the default 0.3 m/s of noise per component; each flavour's message at 4 Hz.
    noise = 0.3
    wander = {
        "world.plume.wind": [3.0, 0.0],
        "world.plume.wind_direction_std_deg": 30.0,
        "world.plume.wind_direction_tau_s": 20.0,
        "world.plume.gust_std": 0.5,
        "sensors.wind_noise_std": noise,
    }
    w = Watched(flavour, wander)
    watched.append(w)
    kind = OWN[flavour]
    msg_id = getattr(mav, f"MAVLINK_MSG_ID_{kind}")
    assert w.client.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 2.5e5) == 0

    # Execute: 80 vehicle seconds of reports.
    w.client.wait(kind)
    samples = w.collect(kind, 80.0)

    # Assert: the reported direction turns with the true wind, each report is the true
    # wind at that moment plus noise of the stated size, and PX4 states that noise.
    reported = np.array([wind_enu(msg) for _, msg, _ in samples])
    truth = np.array([t for _, _, t in samples])
    headings = np.degrees(np.arctan2(truth[:, 1], truth[:, 0]))
    assert headings.max() - headings.min() > 10.0
    error = reported - truth
    assert np.abs(error).max() < 6 * noise
    assert np.std(error[:, :2]) == pytest.approx(noise, rel=0.25)
    assert np.all(error[:, 2] == 0.0)
    if flavour == "px4":
        assert samples[0][1].var_horiz == pytest.approx(2 * noise**2, rel=1e-5)
