"""The payload on the wire: two vehicles over loopback TCP, read with ``PayloadDecoder``.

Vehicle 1 climbs 10 m toward the source (seed 80 puts it nearer the source than vehicle 2
and the vehicles nearer each other than any tower); everything asserted is measured from
what the clients receive, against the world's geometry and true concentration.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_mavlink_endpoints import SPEEDUP, Client

from missions import load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base
from swarm_common.payload import PayloadDecoder
from swarm_common.sensors import sensor_offsets

SEED = 80
CLIMB = 10.0


def pump(
    client: Client, decoder: PayloadDecoder, positions: dict[int, Any], wall: float
) -> list[int]:
    """Feed ``wall`` seconds of one client's messages to its decoder; keep GLOBAL_POSITION_INT.

    Returns the ``time_usec`` of every GAS array seen.
    """
    times = []
    end = time.monotonic() + wall
    while (left := end - time.monotonic()) > 0:
        msg = client.conn.recv_match(blocking=True, timeout=left)
        if msg is None:
            continue
        if msg.get_type() == "GLOBAL_POSITION_INT":
            positions[msg.get_srcSystem()] = msg
        if msg.get_type() == "DEBUG_FLOAT_ARRAY" and msg.name == "GAS":
            times.append(msg.time_usec)
        decoder.handle(msg)
    return times


def test_payload_of_two_vehicles_matches_the_world() -> None:
    # Prepare: two ArduPilot vehicles; one client per vehicle, each with a decoder.
    mission = load_mission("quick")
    base = free_base(10, 2)
    server = MavlinkServer(
        mission,
        n_vehicles=2,
        speedup=SPEEDUP,
        ports=PortPlan(base, 10, None, None),
        seed=SEED,
        payload_rate=5.0,
    )
    server.start()
    clients = [Client(f"tcp:127.0.0.1:{base + 10 * i}") for i in range(2)]
    decoders = [
        PayloadDecoder(server.frame, system_id=i + 1, expected_k=12, strict=True) for i in range(2)
    ]
    positions: dict[int, Any] = {}
    gas_times = []
    try:
        for i, client in enumerate(clients):
            client.wait("HEARTBEAT")
            client.mav.request_data_stream_send(i + 1, 1, mav.MAV_DATA_STREAM_POSITION, 10, 1)

        # Execute: vehicle 1 takes off; both hover/stand; then 1 s of wall time is read.
        gcs = clients[0]
        assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        takeoff = gcs.command(1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, CLIMB)
        assert takeoff == mav.MAV_RESULT_ACCEPTED
        gcs.wait("LOCAL_POSITION_NED", lambda m: abs(m.z + CLIMB) < 0.2 and abs(m.vz) < 0.01)
        for client, decoder in zip(clients, decoders, strict=True):
            gas_times.append(pump(client, decoder, positions, 1.0))
    finally:
        for client in clients:
            client.close()
        server.stop()

    # Assert
    frame = server.frame
    enu = {
        s: frame.to_enu([[m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3]])[0]
        for s, m in positions.items()
    }
    assert sorted(enu) == [1, 2]
    assert enu[1][2] - server.world.homes[0, 2] == pytest.approx(CLIMB, abs=0.2)
    world = server.world.swarm
    offsets = sensor_offsets(mission.sensors)
    noise = world.map.noise_std
    means = []
    for i, decoder in enumerate(decoders):
        me, other = enu[i + 1], enu[2 - i]
        assert decoder.rejected == 0
        # Gas: k = 12 readings, noisy around the true concentration at the sensors.
        gas = decoder.gas
        assert gas is not None and gas.shape == (12,)
        truth = world.concentration(me + offsets)
        assert np.abs(gas - truth).max() < 6 * noise + 1e-4
        means.append(gas.mean())
        # Nearest object: the other vehicle, at its centre distance minus uav_radius.
        distance = float(np.linalg.norm(other - me))
        towers = world.map.towers
        tower_clearance = np.linalg.norm(towers.centres - me[:2], axis=1).min() - towers.radius
        assert distance - mission.swarm.uav_radius < tower_clearance
        assert decoder.nearest_clearance == pytest.approx(
            distance - mission.swarm.uav_radius, abs=0.03
        )
        direction = decoder.nearest_direction
        assert direction is not None
        np.testing.assert_allclose(direction, (other - me) / distance, atol=1e-3)
        # Neighbours: the other vehicle where its own GLOBAL_POSITION_INT puts it.
        assert decoder.neighbour_ids.tolist() == [2 - i]
        assert np.linalg.norm(decoder.neighbours[0] - other) < 0.5
        # Layout: the mission's sensor offsets, in float32.
        layout = decoder.sensor_offsets
        assert layout is not None
        np.testing.assert_array_equal(layout, offsets.astype(np.float32))
    # 5 Hz of vehicle time, on both links.
    for times in gas_times:
        assert len(times) >= 0.8 * SPEEDUP * 5
        assert set(np.diff(times).tolist()) == {200_000}
    sources = world.map.sources
    to_source = [float(np.linalg.norm(sources - enu[s], axis=1).min()) for s in (1, 2)]
    assert to_source[0] < to_source[1] - 3.0
    assert means[0] > means[1]


def test_payload_rate_0_sends_no_payload() -> None:
    base = free_base(10, 1)
    server = MavlinkServer(
        load_mission("quick"),
        n_vehicles=1,
        speedup=SPEEDUP,
        ports=PortPlan(base, 10, None, None),
        payload_rate=0.0,
    )
    server.start()
    client = Client(f"tcp:127.0.0.1:{base}")
    decoder = PayloadDecoder(server.frame, system_id=1)
    try:
        client.wait("HEARTBEAT")
        times = pump(client, decoder, {}, 0.5)
    finally:
        client.close()
        server.stop()

    assert times == []
    assert decoder.gas is None and decoder.sensor_offsets is None
