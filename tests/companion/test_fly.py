"""The live companion over real sockets against sim_vehicle, both flavours.

Every flight is the real thing end to end: the simulator's MAVLink vehicle on loopback (in
this process, on its own thread, at a speedup), the companion's pymavlink link, its
decision loop and setpoint thread. Truth (where the source is, where the vehicle is, its
mode) is read from the simulator's world, never from the companion.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pymavlink import mavutil

from companion.cli import main
from companion.core.step import make_policy
from companion.onboard.agent import Agent, FlyOptions
from companion.onboard.link import MavlinkLink
from fedserver.client import FedClient
from fedserver.codec import save_file
from fedserver.local import LocalServer
from missions import Mission, load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

CHECKPOINT = Path(__file__).parent.parent / "data" / "quick_frl_rules.safetensors"
SPEEDUP = 5.0
RULES = {"safety.separation_rule": True, "safety.obstacle_rule": True}
SOURCE_ENU = (12.0, -8.0, 12.0)
"""A source at a known place (east, north, height above the terrain)."""
FIXED_SOURCE = {"world.sources": [{"position": list(SOURCE_ENU[:2]), "height": SOURCE_ENU[2]}]}
FIXED_SOURCE_SET = (
    f"world.sources=[{{position: [{SOURCE_ENU[0]}, {SOURCE_ENU[1]}], height: {SOURCE_ENU[2]}}}]"
)
"""``FIXED_SOURCE`` as the companion's ``--set``."""


class Sim:
    """One simulated vehicle with a PX4-style UDP link, a TCP server and a UDP server."""

    def __init__(
        self,
        flavour: str,
        seed: int = 3,
        mission: Mission | None = None,
        speedup: float = SPEEDUP,
        **server_args: Any,
    ) -> None:
        """``server_args``: more ``MavlinkServer`` arguments (payload rate, signing key,
        start-up delays)."""
        self.mission = mission or load_mission("quick", RULES)
        base = free_base(1, 3)
        self.ports = PortPlan(
            tcp_base=base, udp_client_base=base + 1, udp_server_base=base + 2, tcp_stride=10
        )
        self.server = MavlinkServer(
            self.mission,
            n_vehicles=1,
            flavour=flavour,  # type: ignore[arg-type]
            speedup=speedup,
            ports=self.ports,
            seed=seed,
            **server_args,
        )
        self.server.start()
        self.flavour = flavour

    def url(self) -> str:
        if self.flavour == "px4":
            return f"udpin:127.0.0.1:{self.ports.udp_client(0)}"
        return f"tcp:127.0.0.1:{self.ports.tcp(0)}"

    @property
    def source(self) -> np.ndarray:
        return np.asarray(self.server.world.swarm.map.sources[0])

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.server.world.state.positions[0])

    def mode(self) -> str:
        return str(self.server.vehicles[0].autopilot.mode.name)


# ArduPilot's flavour of these flights runs with -m slow: the default run flies the real
# ArduCopter SITL instead (tests/sitl), which is what the simulated flavour stands in for.
@pytest.fixture(params=["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
def sim(request: pytest.FixtureRequest) -> Iterator[Sim]:
    s = Sim(request.param)
    yield s
    s.server.stop()


def fly(sim: Sim, tmp_path: Path, *extra: str) -> dict[str, Any]:
    summary = tmp_path / "summary.json"
    code = main(
        ["fly", "--connect", sim.url(), "--mission", "quick",
         "--set", "safety.separation_rule=true", "--set", "safety.obstacle_rule=true",
         "--summary", str(summary),
         "--log", str(tmp_path / "flight.jsonl"), *extra]
    )  # fmt: skip
    result: dict[str, Any] = json.loads(summary.read_text())
    result["exit_code"] = code
    return result


def test_flies_a_trained_checkpoint_to_the_source_holds_and_lands(sim: Sim, tmp_path: Path) -> None:
    summary = fly(sim, tmp_path, "--model", str(CHECKPOINT))

    assert summary["exit_code"] == 0
    assert summary["reached_source"] and summary["end_reason"] == "arrived"
    arrived = np.array(summary["arrived_position_enu"])
    assert np.linalg.norm(arrived - sim.source) <= sim.mission.episode.success_threshold
    assert summary["landed"] and sim.position[2] < sim.source[2] - 3.0  # on the ground now
    assert summary["max_fence_excursion_m"] == 0.0
    assert summary["setpoint_rate_hz"] >= 5.0
    log = [json.loads(line) for line in (tmp_path / "flight.jsonl").read_text().splitlines()]
    kinds = [r["event"] for r in log]
    assert kinds.index("in_control") < kinds.index("arrived") < kinds.index("landed")


class Leaver:
    """A policy that always flies toward one wall (or up): it tries to leave the area."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(
        self, obs: np.ndarray, generator: torch.Generator, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([self.action]), np.zeros(1), np.zeros(1)


def run_agent(
    sim: Sim, policy: Any, seconds: float, mission: Mission | None = None, **opts: Any
) -> tuple[Agent, dict[str, Any]]:
    mission = sim.mission if mission is None else mission
    link = MavlinkLink(sim.url(), mission)
    options = FlyOptions(
        decision_period_s=sim.mission.episode.decision_period,
        takeoff_altitude=sim.mission.swarm.start_altitude,
        time_limit_s=seconds,
        end="hold",
        **opts,
    )
    agent = Agent(link, mission, options, policy=policy)
    try:
        return agent, agent.run()
    finally:
        link.close()


def leave_flights(flavour: str, directions: list[np.ndarray], seed: int) -> list[float]:
    """Fly a leaving policy once per direction (each from a new map); fence excursions."""
    from companion.core.actions import DIRECTIONS

    crossings = []
    for i, direction in enumerate(directions):
        action = int(np.argmax(DIRECTIONS @ direction))
        # ArduPilot at speedup 10 (its 3 s GUID_TIMEOUT is 0.3 s of wall time): the clock is
        # the vehicle's. PX4 at 5: at 10 its 1 s COM_OF_LOSS_T is 0.1 s of wall time, less
        # than a busy 2-core host may stall a Python process.
        sim = Sim(flavour, seed=seed + i, speedup=10.0 if flavour == "ardupilot" else 5.0)
        try:
            _, summary = run_agent(sim, Leaver(action), seconds=30.0)
        finally:
            sim.server.stop()
        assert summary["interventions"].get("geofence", 0) >= 1, summary
        crossings.append(summary["max_fence_excursion_m"])
    return crossings


@pytest.mark.slow  # 12 s and 23 s; by default the fence is held by the MAVSDK leaving flight,
# the autopilot-fence kill tests and the pure geofence tests
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_geofence_is_never_crossed_by_a_policy_that_tries_to_leave(flavour: str) -> None:
    directions = [np.array(v, float) for v in ((1, 0, 1), (-1, -1, 0), (0, 1, -1))]
    assert leave_flights(flavour, directions, seed=20) == [0.0] * 3


@pytest.mark.slow
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_geofence_holds_over_many_randomized_flights(flavour: str) -> None:
    rng = np.random.default_rng(11)
    directions = [rng.normal(size=3) for _ in range(12)]
    assert leave_flights(flavour, directions, seed=100) == [0.0] * 12


def wait_event(agent: Agent, kind: str, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not any(e["event"] == kind for e in agent.events):
        assert time.monotonic() < end, f"no {kind} event"
        time.sleep(0.02)


def start_agent(
    sim: Sim, policy: Any, seconds: float
) -> tuple[Agent, dict[str, Any], threading.Thread]:
    link = MavlinkLink(sim.url(), sim.mission)
    options = FlyOptions(
        decision_period_s=sim.mission.episode.decision_period,
        takeoff_altitude=sim.mission.swarm.start_altitude,
        time_limit_s=seconds,
        end="hold",
    )
    agent = Agent(link, sim.mission, options, policy=policy)
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out.update(agent.run())
        finally:
            link.close()

    thread = threading.Thread(target=run)
    thread.start()
    return agent, out, thread


class GroundStation:
    """A pilot's GCS on the vehicle's UDP server port, switching it to a hold mode."""

    def __init__(self, sim: Sim) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{sim.ports.udp_server(0)}", source_system=255, source_component=190
        )

    def set_mode(self, flavour: str) -> str:
        name, params = ("AUTO.LOITER", (4, 3)) if flavour == "px4" else ("LOITER", (5, 0))
        flag = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        cmd = mavutil.mavlink.MAV_CMD_DO_SET_MODE
        for _ in range(3):
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            self.conn.mav.command_long_send(1, 1, cmd, 0, flag, *params, 0, 0, 0, 0)
            time.sleep(0.05)
        return name

    def close(self) -> None:
        self.conn.close()


def test_operator_override_stops_the_commanding_for_good(sim: Sim) -> None:
    from companion.core.actions import DIRECTIONS

    east = int(np.argmax(DIRECTIONS @ np.array([1.0, 0.0, 0.0])))
    agent, summary, thread = start_agent(sim, Leaver(east), seconds=15.0)
    wait_event(agent, "in_control")
    time.sleep(0.3)
    gcs = GroundStation(sim)
    hold = gcs.set_mode(sim.flavour)
    overridden = time.monotonic()
    thread.join(20)

    assert summary["end_reason"] == "operator_override"
    assert summary["interventions"]["operator_override"] == 1
    last_setpoint = agent._shared.sent_wall[-1]
    assert last_setpoint - overridden < 0.5  # it stopped at once
    time.sleep(1.0)
    assert sim.mode() == hold  # and never took control back
    gcs.close()


def test_after_an_override_it_takes_control_back_only_when_asked(sim: Sim) -> None:
    agent, summary, thread = start_agent(sim, None, seconds=25.0)
    wait_event(agent, "in_control")
    gcs = GroundStation(sim)
    gcs.set_mode(sim.flavour)
    wait_event(agent, "intervention")
    time.sleep(1.0)
    assert sim.mode() in ("LOITER", "AUTO.LOITER")  # hands off: no request yet

    agent.request_resume()
    thread.join(30)
    gcs.close()

    kinds = [e["event"] for e in agent.events]
    assert kinds.count("in_control") == 2 and "resume_requested" in kinds
    assert summary["interventions"]["operator_override"] == 1
    assert summary["end_reason"] in ("time_limit", "arrived")


def test_link_loss_stops_commanding(sim: Sim) -> None:
    agent, summary, thread = start_agent(sim, None, seconds=60.0)
    wait_event(agent, "in_control")
    sim.server.stop()
    lost = time.monotonic()
    thread.join(20)

    assert summary["end_reason"] == "link_lost"
    assert agent._shared.sent_wall[-1] - lost < 3.0 / SPEEDUP + 1.0


class LateStreamLink(MavlinkLink):
    """A lossy link whose setpoints are lost for the stream's first ``lost_s`` vehicle
    seconds (a busy companion or radio): PX4 refuses OFFBOARD until it sees them."""

    def __init__(self, *args: Any, lost_s: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lost_s = lost_s
        self.first: float | None = None
        self.lost = 0

    def send_velocity_enu(self, vel_enu: np.ndarray) -> None:
        self.first = time.monotonic() if self.first is None else self.first
        if self.vehicle_seconds_since(self.first) < self.lost_s:
            self.lost += 1
            return
        super().send_velocity_enu(vel_enu)


def test_px4_refusing_offboard_until_it_sees_the_stream_is_retried_not_fatal() -> None:
    sim = Sim("px4")
    link = LateStreamLink(sim.url(), sim.mission, lost_s=2.5)
    options = FlyOptions(
        decision_period_s=sim.mission.episode.decision_period,
        takeoff_altitude=sim.mission.swarm.start_altitude,
        time_limit_s=6.0,
        end="hold",
    )
    agent = Agent(link, sim.mission, options, policy=Leaver(0))
    try:
        summary = agent.run()
    finally:
        link.close()
        sim.server.stop()

    assert link.lost >= 3  # the first setpoints never reached the vehicle
    texts = " ".join(link.telemetry().statustext)
    assert "Offboard is currently not available" in texts  # so the first switch was refused
    assert summary["end_reason"] == "time_limit", summary
    assert summary["interventions"].get("link_error", 0) == 0
    assert [e["mode"] for e in agent.events if e["event"] == "in_control"] == ["OFFBOARD"]


class NaNPolicy:
    def act(
        self, obs: np.ndarray, generator: torch.Generator, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([3]), np.full(1, np.nan), np.full(1, np.nan)


def test_a_policy_giving_nan_makes_the_vehicle_hold(sim: Sim) -> None:
    agent, summary = run_agent(sim, NaNPolicy(), seconds=8.0)

    assert summary["end_reason"] == "time_limit"
    assert summary["interventions"]["policy_error"] >= 5
    decisions = [e for e in agent.events if e["event"] == "decision"]
    assert decisions == []  # no decision was ever flown
    speed = np.linalg.norm(sim.server.world.state.velocities[0][:2])
    assert speed < 0.2


def test_learns_on_board_and_federates_with_a_real_server(tmp_path: Path) -> None:
    mission = load_mission("quick", RULES)
    sim = Sim("px4", mission=mission)
    from companion.core.step import perception_config

    obs_dim = perception_config(mission, 1.0).state_size
    init = tmp_path / "init.safetensors"
    save_file(init, make_policy(mission, 1, obs_dim, seed=0).get_weights(0))
    server = LocalServer(
        tmp_path / "fed",
        mission="quick",
        init_model=init,
        clients=1,
        overrides=["federation.server.mode=async", "federation.server.async_buffer=1"],
    ).start()
    try:
        ckpt = str(tmp_path / "ckpt.safetensors")
        summary = fly(
            sim, tmp_path, "--learn", "--fedserver", server.url, "--client-id", "uav1",
            "--time-limit", "45", "--end", "hold", "--checkpoint", ckpt,
        )  # fmt: skip
        status = FedClient(server.url, "uav1").status()
    finally:
        server.stop()
        sim.server.stop()

    learning = summary["learning"]
    assert learning["updates"] >= 1 and learning["uploads"] >= 1
    assert status["accepted"] >= 1 and status["version"] >= 1
    assert learning["globals_adopted"] >= 1 and learning["global_version"] >= 1
    assert (tmp_path / "ckpt.safetensors").exists()
    # The control loop kept its rate while PPO updates ran beside it.
    assert summary["setpoint_rate_hz"] >= 5.0
    assert summary["max_fence_excursion_m"] == 0.0


def test_virtual_gas_flies_a_vehicle_that_has_no_gas_sensor(tmp_path: Path) -> None:
    mission = load_mission("quick", {**RULES, **FIXED_SOURCE})
    sim = Sim("ardupilot", mission=mission, payload_rate=0)  # no GAS message on the wire
    try:
        summary = fly(
            sim, tmp_path, "--policy", "gradient", "--gas", "virtual",
            "--set", FIXED_SOURCE_SET,
        )  # fmt: skip
    finally:
        sim.server.stop()

    assert summary["reached_source"], summary
    arrived = np.array(summary["arrived_position_enu"])
    virtual_source = np.array(SOURCE_ENU)
    assert np.linalg.norm(arrived - virtual_source) <= mission.episode.success_threshold


# A vehicle that signs refuses an unsigned companion too: -m slow (the wrong key is default).
@pytest.mark.parametrize("key", ["right", "wrong", pytest.param("none", marks=pytest.mark.slow)])
def test_message_signing_lets_only_the_right_key_fly(tmp_path: Path, key: str) -> None:
    secret = bytes(range(32))
    sim = Sim("ardupilot", signing_key=secret)
    args: list[str] = ["--policy", "gradient", "--ready-timeout", "5"]
    if key != "none":
        key_file = tmp_path / "key"
        key_file.write_bytes(secret if key == "right" else bytes(32))
        args += ["--signing-key", str(key_file)]
    try:
        summary = fly(sim, tmp_path, *args)
        refused = sim.server.counters(0).bad_signature
    finally:
        sim.server.stop()

    if key == "right":
        assert summary["reached_source"] and summary["exit_code"] == 0
        assert refused == 0
    else:
        # No key: telemetry is readable but every command is refused. A wrong key: the
        # companion refuses the vehicle's frames too. Either way nothing is flown.
        assert summary["exit_code"] == 1 and summary["end_reason"].startswith("link_error")
        assert summary["setpoint_rate_hz"] == 0.0
        assert refused > 0


def test_low_battery_returns_to_launch(sim: Sim) -> None:
    # The simulated battery drains 1/1200 per armed second, so it reads 99% within the
    # first seconds of the search.
    low = sim.mission.model_copy(
        update={"safety": sim.mission.safety.model_copy(update={"battery_rtl_percent": 99})}
    )
    _, summary = run_agent(sim, None, seconds=120.0, mission=low)

    assert summary["end_reason"] == "low_battery"
    assert summary["interventions"]["low_battery"] == 1
    time.sleep(0.5)
    assert sim.mode() in ("RTL", "AUTO.RTL")


@pytest.mark.parametrize(
    "heading", [(1.0, 1.0, 0.0), pytest.param((-1.0, 1.0, 0.0), marks=pytest.mark.slow)]
)
def test_a_polygon_area_is_fenced_by_its_edges_not_its_box(heading: tuple[float, ...]) -> None:
    from companion.core.actions import DIRECTIONS

    # A house shape: the roof's slanted edges cut the bounding box's top corners.
    house = [[-28.0, -28.0], [28.0, -28.0], [28.0, 8.0], [0.0, 28.0], [-28.0, 8.0]]
    no_arrival = {"episode.arrival_concentration": 1e9}  # fly on past the source
    mission = load_mission(
        "quick", {**RULES, **no_arrival, "area.box": None, "area.polygon": house}
    )
    sim = Sim("ardupilot", mission=mission, speedup=10.0)
    action = int(np.argmax(DIRECTIONS @ np.array(heading)))
    try:
        _, summary = run_agent(sim, Leaver(action), seconds=40.0)
        final = sim.position
    finally:
        sim.server.stop()

    assert summary["interventions"].get("geofence", 0) >= 1, (summary, final)
    assert summary["max_fence_excursion_m"] == 0.0
    assert mission.area.contains(float(final[0]), float(final[1]))
    # It was stopped by the roof, well inside the box corner it was heading for.
    assert final[1] < 28.0 - 2.0 and abs(final[0]) < 28.0 - 2.0


@pytest.mark.slow  # 10 s; by default the cold ArduCopter SITL flights (tests/sitl) wait so
def test_waits_for_a_gps_fix_and_position_estimate_before_taking_control(tmp_path: Path) -> None:
    # Prepare: a vehicle that boots as a SITL does, with no fix for 4 and no position
    # estimate (no position, no home, arming refused) for 10 vehicle seconds (2 s wall).
    mission = load_mission("quick", {**RULES, **FIXED_SOURCE})
    sim = Sim("ardupilot", mission=mission, gps_delay=4.0, ekf_delay=10.0)
    try:
        assert sim.server.now < 10.0  # the companion starts before the estimate is good
        summary = fly(
            sim, tmp_path, "--policy", "gradient", "--ready-timeout", "20",
            "--set", FIXED_SOURCE_SET,
        )  # fmt: skip
    finally:
        sim.server.stop()

    # Assert: it took control once the vehicle was ready, with no intervention, and flew.
    events = [json.loads(line) for line in (tmp_path / "flight.jsonl").read_text().splitlines()]
    ready = next(e for e in events if e["event"] == "ready")
    assert summary["exit_code"] == 0 and summary["reached_source"], summary
    assert summary["interventions"] == {}
    assert ready["wall_s"] >= 1.0  # 10 vehicle s at speedup 5, less the set-up time
