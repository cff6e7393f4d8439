"""The live companion through MAVSDK (``companion.onboard.link_mavsdk.MavsdkLink``), both flavours.

The same ``companion.onboard.agent.Agent`` as over pymavlink, driving sim_vehicle's MAVLink vehicle
on loopback (in this process, on its own thread, at a speedup) through MAVSDK-Python 4.x:
PX4 style over ``udpin://`` (the vehicle sends to MAVSDK), ArduPilot style over
``tcpout://`` (MAVSDK is a TCP client of the vehicle). Truth (where the source is, where
the vehicle is, its mode) is read from the simulator, never from the companion.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

pytest.importorskip("mavsdk.asyncio", reason="needs MAVSDK-Python 4.x (native binding)")

from companion.core.actions import DIRECTIONS
from companion.onboard.agent import Agent, FlyOptions
from companion.onboard.link import Telemetry
from companion.onboard.link_mavsdk import MavsdkLink, flight_mode_name, raw_fields
from missions import Mission, load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

SPEEDUP = 5.0
RULES = {"safety.separation_rule": True, "safety.obstacle_rule": True}
HOLD = {"px4": "AUTO.LOITER", "ardupilot": "BRAKE"}
"""The mode MAVSDK's offboard.stop() leaves each autopilot in."""


class Sim:
    """One simulated vehicle: a UDP client link (PX4 style), a TCP server (ArduPilot
    style) and a UDP server for a ground station."""

    def __init__(self, flavour: str, seed: int = 3) -> None:
        self.mission: Mission = load_mission("quick", RULES)
        base = free_base(1, 3)
        self.ports = PortPlan(
            tcp_base=base, udp_client_base=base + 1, udp_server_base=base + 2, tcp_stride=10
        )
        self.server = MavlinkServer(
            self.mission,
            n_vehicles=1,
            flavour=flavour,  # type: ignore[arg-type]
            speedup=SPEEDUP,
            ports=self.ports,
            seed=seed,
        )
        self.flavour = flavour
        self.truth: list[np.ndarray] = []
        self._watching = threading.Event()
        self._watcher = threading.Thread(target=self._watch, daemon=True)

    def link(self, udp: bool = False) -> MavsdkLink:
        """Start the vehicle and a MavsdkLink to it, in the order each style needs
        (``udp``: over the vehicle's UDP endpoint to a listening client, either flavour)."""
        if self.flavour == "px4" or udp:  # MAVSDK listens first, as for PX4 SITL
            link = MavsdkLink(f"udpin://127.0.0.1:{self.ports.udp_client(0)}", self.mission)
            self.server.start()
        else:  # the TCP server must be up before MAVSDK connects
            self.server.start()
            link = MavsdkLink(f"tcpout://127.0.0.1:{self.ports.tcp(0)}", self.mission)
        self._watching.set()
        self._watcher.start()
        return link

    def _watch(self) -> None:
        while self._watching.is_set():
            self.truth.append(self.position.copy())
            time.sleep(0.01)

    def stop(self) -> None:
        self._watching.clear()
        if self._watcher.is_alive():
            self._watcher.join(1.0)
        self.server.stop()

    @property
    def source(self) -> np.ndarray:
        return np.asarray(self.server.world.swarm.map.sources[0])

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.server.world.state.positions[0])

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.server.world.state.velocities[0]))

    @property
    def autopilot(self) -> Any:
        return self.server.vehicles[0].autopilot

    def mode(self) -> str:
        return str(self.autopilot.mode.name)

    def fence_excursion(self) -> float:
        """How far outside the mission's area (east, north) the vehicle ever was, truth."""
        (e0, e1), (n0, n1) = self.mission.area.bounds
        pts = np.array(self.truth)
        e, n = pts[:, 0], pts[:, 1]
        return float(max(0.0, (e0 - e).max(), (e - e1).max(), (n0 - n).max(), (n - n1).max()))


# ArduPilot's flavour of these flights runs with -m slow: the default run flies the real
# ArduCopter SITL instead (tests/sitl), which is what the simulated flavour stands in for.
@pytest.fixture(params=["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
def sim(request: pytest.FixtureRequest) -> Iterator[Sim]:
    s = Sim(request.param)
    yield s
    s.stop()


class Fixed:
    """A policy that always picks one action (``act`` as ``ActorCritic``'s)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(
        self, obs: np.ndarray, generator: torch.Generator, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([self.action]), np.zeros(1), np.zeros(1)


def make_agent(link: MavsdkLink, sim: Sim, opt: FlyOptions, policy: Any) -> Agent:
    # Agent takes any VehicleLink; MavsdkLink is one.
    return Agent(link, sim.mission, opt, policy=policy)


def options(sim: Sim, seconds: float, end: str) -> FlyOptions:
    return FlyOptions(
        decision_period_s=sim.mission.episode.decision_period,
        takeoff_altitude=sim.mission.swarm.start_altitude,
        time_limit_s=seconds,
        end=end,  # type: ignore[arg-type]
    )


def wait_for(what: str, predicate: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, f"{what}: not within {timeout} s"
        time.sleep(0.02)


def test_flies_to_the_source_on_gas_read_through_mavsdk_and_lands(sim: Sim) -> None:
    # No policy: the agent follows the gas gradient, so the gas must come through MAVSDK
    # (its MavlinkDirect plugin) and the clock must be the vehicle's.
    link = sim.link()
    agent = make_agent(link, sim, options(sim, 60.0, "land"), None)
    try:
        summary = agent.run()
        speedup, clock, decoder = link.speedup, link.has_vehicle_clock, link.decoder
    finally:
        link.close()

    assert summary["flavour"] == sim.flavour
    assert clock and speedup == pytest.approx(SPEEDUP, rel=0.15)
    assert decoder is not None and decoder.rejected == 0
    assert summary["reached_source"] and summary["end_reason"] == "arrived", summary
    arrived = np.array(summary["arrived_position_enu"])
    assert np.linalg.norm(arrived - sim.source) <= sim.mission.episode.success_threshold
    assert summary["landed"] and sim.position[2] < sim.source[2] - 3.0  # on the ground now
    assert sim.mode() in ("LAND", "AUTO.LAND", "POSCTL")  # PX4 goes back after disarming
    assert summary["max_fence_excursion_m"] == 0.0 and sim.fence_excursion() == 0.0
    assert summary["setpoint_rate_hz"] >= 5.0
    kinds = [e["event"] for e in agent.events]
    assert kinds.index("in_control") < kinds.index("arrived") < kinds.index("landed")


@pytest.mark.slow  # the cold SITL flight through MAVSDK needs the same, by default
def test_ardupilot_streams_start_on_whichever_port_mavsdk_is_on() -> None:
    # ArduPilot keeps stream rates per port: on its UDP endpoint (the simulator's channel 2)
    # the MAV1_* parameters would start nothing; REQUEST_DATA_STREAM on that port does.
    sim = Sim("ardupilot")
    link = sim.link(udp=True)
    agent = make_agent(link, sim, options(sim, 60.0, "land"), None)
    try:
        summary = agent.run()
    finally:
        link.close()
        sim.stop()

    assert summary["reached_source"] and summary["landed"], summary
    assert sim.autopilot.param("MAV2_POSITION") == 10  # that port's rate, set by the request
    assert sim.autopilot.param("MAV1_POSITION") == 0


FLAVOURS_FAST_PX4 = ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)]
"""The default run flies ArduPilot in the gas test only, to stay near 20 s."""


@pytest.fixture
def sim_of(request: pytest.FixtureRequest) -> Iterator[Sim]:
    s = Sim(request.param)
    yield s
    s.stop()


@pytest.mark.parametrize("sim_of", FLAVOURS_FAST_PX4, indirect=True)
def test_a_leaving_policy_is_flown_then_fenced_and_the_vehicle_holds_after(sim_of: Sim) -> None:
    sim = sim_of
    # Away from the area's centre: the fence must stop it (truth), and after
    # the end ("hold": the companion just stops) the link stops MAVSDK's setpoint
    # re-sending, so the autopilot brakes as its own setpoint-loss failsafe would.
    link = sim.link()
    home = sim.position.copy()
    away = np.array([*(home[:2] / np.linalg.norm(home[:2])), 0.0])
    action = int(np.argmax(DIRECTIONS @ away))
    direction = DIRECTIONS[action]
    agent = make_agent(link, sim, options(sim, 15.0, "hold"), Fixed(action))
    out: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: out.update(agent.run()))
    thread.start()
    try:
        wait_for("in control", lambda: any(e["event"] == "in_control" for e in agent.events))
        start = sim.position.copy()
        time.sleep(1.0)  # 5 vehicle seconds
        moved = sim.position - start
        thread.join(20.0)
        assert not thread.is_alive()
        wait_for("hold after the end", lambda: sim.mode() == HOLD[sim.flavour], timeout=5.0)
        wait_for("stopped", lambda: sim.speed < 0.2, timeout=5.0)
    finally:
        link.close()

    # It flew the companion's setpoints: along the commanded direction (from a hover).
    speed = sim.mission.episode.speed
    assert float(moved @ direction) > 0.4 * speed * 5.0
    assert float(moved @ direction) > 0.95 * np.linalg.norm(moved)
    assert out["end_reason"] == "time_limit"
    assert out["interventions"].get("geofence", 0) >= 1
    assert out["max_fence_excursion_m"] == 0.0 and sim.fence_excursion() == 0.0
    assert link.watchdog_stops == 1


def mavlink2_gcs_set_mode(port: int, flavour: str) -> None:
    """A ground station's DO_SET_MODE to the hold mode, in MAVLink 2, over UDP."""
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    main, sub = (4, 3) if flavour == "px4" else (5, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):
            s.sendto(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav), ("127.0.0.1", port))
            cmd = mav.command_long_encode(1, 1, 176, 0, 1, main, sub, 0, 0, 0, 0)
            s.sendto(cmd.pack(mav), ("127.0.0.1", port))
            time.sleep(0.05)


@pytest.mark.parametrize("sim_of", FLAVOURS_FAST_PX4, indirect=True)
def test_operator_override_stops_the_commanding_and_mavsdks_resending(sim_of: Sim) -> None:
    sim, flavour = sim_of, sim_of.flavour
    link = sim.link()
    east = int(np.argmax(DIRECTIONS @ np.array([1.0, 0.0, 0.0])))
    # After an override the agent waits, hands off, for a resume request until its time
    # limit; a short limit lets the run end soon after.
    agent = make_agent(link, sim, options(sim, 15.0, "hold"), Fixed(east))
    out: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: out.update(agent.run()))
    thread.start()
    try:
        wait_for("in control", lambda: any(e["event"] == "in_control" for e in agent.events))
        time.sleep(0.3)
        mavlink2_gcs_set_mode(sim.ports.udp_server(0) or 0, flavour)
        thread.join(10.0)
        assert not thread.is_alive()
        time.sleep(1.0)  # 5 vehicle seconds
        last_setpoint_age = sim.autopilot.now - sim.autopilot._last_setpoint_time
    finally:
        link.close()

    assert out["end_reason"] == "operator_override"
    assert sim.mode() == ("AUTO.LOITER" if flavour == "px4" else "LOITER")  # the operator's
    if flavour == "px4":  # PX4 takes setpoints in any mode: none came after the override
        assert last_setpoint_age > 3.0
    # The link neither changed the operator's mode nor left MAVSDK re-sending.
    assert link.watchdog_stops == 0 and link.offboard_renewals == 1


def test_flight_modes_map_back_to_the_pymavlink_links_names() -> None:
    assert flight_mode_name("ardupilot", "OFFBOARD") == "GUIDED"
    assert flight_mode_name("ardupilot", "HOLD") == "LOITER"
    assert flight_mode_name("ardupilot", "RETURN_TO_LAUNCH") == "RTL"
    assert flight_mode_name("px4", "OFFBOARD") == "OFFBOARD"
    assert flight_mode_name("px4", "HOLD") == "AUTO.LOITER"
    assert flight_mode_name("px4", "LAND") == "AUTO.LAND"


def test_a_mavlink_direct_message_decodes_as_the_same_message_through_pymavlink() -> None:
    # MavlinkDirect hands a message over as JSON, NaN as null; its fields go to the payload
    # decoder as they are (no imitation of a pymavlink message) and read the same.
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from swarm_common.geodesy import GeodeticFrame
    from swarm_common.payload import PayloadDecoder, encode_gas

    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    sent = encode_gas(mav, [0.5, 0.25, 0.125, 1.0], time_usec=5)
    frame = GeodeticFrame(36.3725, 127.3620, 60.0)
    direct, parsed = PayloadDecoder(frame, system_id=3), PayloadDecoder(frame, system_id=3)
    for msg in mav.parse_buffer(b"".join(m.pack(mav) for m in sent)) or []:
        as_json = {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in msg.to_dict().items()
        }
        as_json = {
            k: [None if math.isnan(x) else x for x in v] if isinstance(v, list) else v
            for k, v in as_json.items()
            if k != "mavpackettype"
        }

        class Message:
            message_name = msg.get_type()
            system_id = 3
            component_id = 1
            fields_json = json.dumps(as_json)

        fields = raw_fields(Message())
        assert direct.handle_fields(Message.message_name, 3, fields)
        assert parsed.handle(msg)
    assert direct.gas is not None and parsed.gas is not None
    assert direct.gas.tolist() == parsed.gas.tolist() == [0.5, 0.25, 0.125, 1.0]
    assert direct.gas_time_usec == parsed.gas_time_usec == 5
    assert direct.rejected == parsed.rejected == 0


def test_no_autopilot_is_a_link_error() -> None:
    from companion.onboard.link import LinkError

    port = free_base(1, 1)
    link = MavsdkLink(f"udpin://127.0.0.1:{port}", load_mission("quick"))
    try:
        with pytest.raises(LinkError, match="no autopilot"):
            link.wait_autopilot(0.3)
        assert isinstance(link.telemetry(), Telemetry)
    finally:
        link.close()


@pytest.mark.slow
def test_without_raw_messages_it_flies_on_virtual_gas_and_the_given_speedup() -> None:
    # MAVSDK's plugins only (no MavlinkDirect): no gas on the link and no vehicle clock, so
    # the agent's virtual gas sensor and the speedup the caller states.
    from companion.onboard.virtual_gas import VirtualGas

    fixed = {**RULES, "world.sources": [{"position": [12.0, -8.0], "height": 12.0}]}
    sim = Sim("px4")
    sim.mission = load_mission("quick", fixed)
    sim.server = MavlinkServer(
        sim.mission, n_vehicles=1, flavour="px4", speedup=SPEEDUP, ports=sim.ports, payload_rate=0
    )
    link = MavsdkLink(
        f"udpin://127.0.0.1:{sim.ports.udp_client(0)}",
        sim.mission,
        speedup=SPEEDUP,
        raw_messages=False,
    )
    sim.server.start()
    virtual = VirtualGas(sim.mission, np.random.default_rng(0))
    agent = Agent(
        link,
        sim.mission,
        options(sim, 60.0, "land"),
        virtual_gas=virtual,
    )
    try:
        summary = agent.run()
        tel = link.telemetry()
    finally:
        link.close()
        sim.stop()

    assert not link.has_vehicle_clock and link.speedup == SPEEDUP
    assert tel.gas is None and link.decoder is None
    assert summary["reached_source"], summary
    arrived = np.array(summary["arrived_position_enu"])
    assert np.linalg.norm(arrived - [12.0, -8.0, 12.0]) <= sim.mission.episode.success_threshold
    assert summary["landed"] and summary["max_fence_excursion_m"] == 0.0


@pytest.mark.parametrize("sim_of", FLAVOURS_FAST_PX4, indirect=True)
def test_link_loss_stops_the_commanding(sim_of: Sim) -> None:
    sim = sim_of
    link = sim.link()
    agent = make_agent(link, sim, options(sim, 60.0, "hold"), None)
    out: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: out.update(agent.run()))
    thread.start()
    try:
        wait_for("in control", lambda: any(e["event"] == "in_control" for e in agent.events))
        sim.stop()
        lost = time.monotonic()
        thread.join(10.0)
        assert not thread.is_alive()
    finally:
        link.close()
    closed = time.monotonic()

    assert out["end_reason"] == "link_lost"
    assert agent._shared.sent_wall[-1] - lost < 3.0 / SPEEDUP + 1.0
    assert closed - lost < 10.0  # close() does not hang on a vehicle that is gone


def test_the_command_line_flies_through_mavsdk(tmp_path: Any) -> None:
    from companion.cli import main

    sim = Sim("px4")
    sim.server.start()
    summary = tmp_path / "summary.json"
    try:
        code = main(
            ["fly", "--link", "mavsdk", "--connect", f"udpin://127.0.0.1:{sim.ports.udp_client(0)}",
             "--mission", "quick", "--policy", "gradient", "--set", "safety.separation_rule=true",
             "--set", "safety.obstacle_rule=true", "--summary", str(summary)]
        )  # fmt: skip
    finally:
        sim.stop()
    result = json.loads(summary.read_text())
    assert code == 0 and result["reached_source"] and result["landed"]


def test_mavsdk_cannot_sign(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from companion.cli import main

    key = tmp_path / "key"
    key.write_bytes(bytes(32))
    code = main(
        ["fly", "--link", "mavsdk", "--connect", "udpin://127.0.0.1:1", "--policy", "gradient",
         "--signing-key", str(key)]
    )  # fmt: skip
    assert code == 2
    assert "MAVSDK has no MAVLink signing" in capsys.readouterr().err
