"""The search states flown live: wind from the autopilot, readings shared between companions.

Two `companion fly` processes, each on its own PX4-flavoured vehicle of one sim_vehicle
server in a wind plume, fly a trained checkpoint. The default run flies wind_plume's default
recipe (tests/data/wind_guided.safetensors: `companion train --mission wind_plume --seed 0`,
the guided state on the swarm's shared belief); the slow ones fly the search state
(tests/data/wind_search.safetensors: `companion train --mission wind_plume --state search
--set learning.reward=progress --set learning.train_arrival=onboard --episodes 1000`), the
belief states on the intermittent plume and the baselines. The wind reaches each companion
as WIND_COV, the readings travel between them as GAS_HIT and GAS_READ over their swarm link
on loopback. Vehicle 1 starts in the plume downwind of the leak; vehicle 2 starts upwind of
it and off to the side, where there is no gas to follow.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from missions import load_mission
from sim_vehicle.mavlink import RESET_VEHICLE, SIM_CMD_RESET, MavlinkServer, PortPlan, free_base

CHECKPOINT = Path(__file__).parent.parent / "data" / "wind_search.safetensors"
BELIEF_CHECKPOINT = Path(__file__).parent.parent / "data" / "intermittent_belief.safetensors"
"""The belief state: ``companion train --mission intermittent_plume --state belief --set
world.map_change_period=1`` (seed 0), before the mission took up both and the swarm's arrival
test; 37% success on unseen maps, the best of the belief-state runs (docs/results.md)."""
GUIDED_CHECKPOINT = Path(__file__).parent.parent / "data" / "intermittent_guided.safetensors"
"""The guided state on the swarm's shared belief: ``companion train --mission
intermittent_plume --seed 0`` (the warm start on 120 infotaxis episodes, 300 episodes of
PPO, the best of 7 validations, arrival by the likelihood test on the swarm's readings;
89.3% success on unseen maps, docs/results.md)."""
WIND_GUIDED_CHECKPOINT = Path(__file__).parent.parent / "data" / "wind_guided.safetensors"
"""wind_plume's default recipe since 2026-12-22: ``companion train --mission wind_plume
--seed 0`` (the guided state on the swarm's shared belief, the intermittent plume's
recipe, the swarm's arrival test off; 99.3% success on unseen maps, docs/results.md)."""
SPEEDUP = 5.0
MISSION = "wind_plume"
STARTS = ((-5.0, 3.0), (-42.0, 22.0))
"""(east, north): 15 m downwind of the leak at (-20, 0), in the plume; 30 m upwind and aside."""


def place(url: str, system: int, east_north: tuple[float, float]) -> None:
    """Move vehicle ``system`` to a start on the ground (SIM_CMD_RESET, vehicle scope)."""
    gcs: Any = mavutil.mavlink_connection(url, source_system=250)
    try:
        gcs.wait_heartbeat(timeout=10)
        gcs.mav.command_long_send(
            system, 1, SIM_CMD_RESET, 0, RESET_VEHICLE, 0, 0, 0, east_north[0], east_north[1], 0
        )
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
        assert ack is not None and ack.result == 0, f"placing vehicle {system}: {ack}"
    finally:
        gcs.close()


def closest_approach(log: Path, source: np.ndarray) -> float:
    """The closest the UAV came to ``source`` at a decision or where it declared arrival
    (the readings of the arrival are not a decision's), from its flight log."""
    events = [json.loads(line) for line in log.read_text().splitlines()]
    positions = [e["pos"] for e in events if e.get("event") == "decision" and e["pos"]]
    positions += [e["position"] for e in events if e.get("event") == "arrived"]
    return float(np.linalg.norm(np.array(positions) - source, axis=1).min())


@contextmanager
def running_sim(mission_name: str, n: int, seed: int) -> Iterator[tuple[Any, PortPlan, int]]:
    """A sim_vehicle server of n PX4-flavoured vehicles; its ports and a free swarm base."""
    base = free_base(1, 4 * n)
    ports = PortPlan(
        tcp_base=base, udp_client_base=base + n, udp_server_base=base + 2 * n, tcp_stride=1
    )
    mission = load_mission(mission_name)
    sim = MavlinkServer(
        mission, n_vehicles=n, flavour="px4", speedup=SPEEDUP, ports=ports, seed=seed
    )
    sim.start()
    try:
        yield sim, ports, base + 3 * n
    finally:
        sim.stop()


def fly_one(
    ports: PortPlan, mission: str, flying: list[str], time_limit: int, tmp_path: Path
) -> tuple[subprocess.CompletedProcess[str], dict[str, Any]]:
    """One `companion fly` on vehicle 1 (``flying``: --model or --policy and its value),
    holding at the end; its completed process and summary."""
    summary_path = tmp_path / "summary.json"
    cmd = [
        sys.executable, "-m", "companion.cli", "fly",
        "--connect", f"udpin:127.0.0.1:{ports.udp_client(0)}",
        "--mission", mission, *flying, "--end", "hold",
        "--time-limit", str(time_limit), "--summary", str(summary_path),
        "--log", str(tmp_path / "flight.jsonl"),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done, json.loads(summary_path.read_text())


def fly_pair(
    ports: PortPlan,
    swarm_base: int,
    checkpoint: Path,
    extra: list[str],
    time_limit: int,
    tmp_path: Path,
) -> list[dict[str, Any]]:
    """Two `companion fly` on vehicles 1 and 2 of ``MISSION``, peers over their swarm link,
    holding at the end; their summaries, once both exited cleanly."""
    procs = []
    for i in range(2):
        cmd = [
            sys.executable, "-m", "companion.cli", "fly",
            "--connect", f"udpin:127.0.0.1:{ports.udp_client(i)}",
            "--mission", MISSION, "--model", str(checkpoint), "--end", "hold", *extra,
            "--time-limit", str(time_limit), "--summary", str(tmp_path / f"summary{i}.json"),
            "--log", str(tmp_path / f"flight{i}.jsonl"),
            "--swarm-listen", f"udpin:127.0.0.1:{swarm_base + i}",
            "--swarm-peer", f"udpout:127.0.0.1:{swarm_base + 1 - i}",
        ]  # fmt: skip
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    deadline = time.monotonic() + time_limit + 30
    outputs = [p.communicate(timeout=max(1.0, deadline - time.monotonic()))[0] for p in procs]
    for proc, out in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, out.decode(errors="replace")[-2000:]
    return [json.loads((tmp_path / f"summary{i}.json").read_text()) for i in range(2)]


@pytest.fixture
def server() -> Iterator[tuple[Any, PortPlan, int]]:
    with running_sim(MISSION, 2, seed=1) as (sim, ports, swarm_base):
        for i, start in enumerate(STARTS):
            place(f"tcp:127.0.0.1:{ports.tcp(i)}", i + 1, start)
        yield sim, ports, swarm_base


@pytest.mark.slow  # 11-14 s; the default run flies wind_plume's default recipe live
def test_a_companion_with_no_gas_to_follow_is_pulled_to_the_source_by_its_peers_detection(
    server: Any, tmp_path: Path
) -> None:
    sim, ports, swarm_base = server
    # The checkpoint's swarm test (wind_plume has it off now).
    extra = ["--set", "episode.peer_arrival_fraction=0.9"]
    summaries = fly_pair(ports, swarm_base, CHECKPOINT, extra, 120, tmp_path)
    source = np.asarray(sim.world.swarm.map.sources[0])

    mission = load_mission(MISSION)
    wind, threshold = np.asarray(mission.world.plume.wind), mission.episode.success_threshold
    for i, s in enumerate(summaries):
        search = s["search"]
        # The wind read over MAVLink (WIND_COV) is the world's, within the estimate noise.
        assert search["wind_enu"] is not None
        assert np.linalg.norm(np.asarray(search["wind_enu"][:2]) - wind) < 1.5
        # Both get to the source and declare arrival there. The first to arrive holds in
        # the small ball where the concentration test fires and the separation rule can
        # keep the second out of it: then the swarm's test (wind_plume's
        # episode.peer_arrival_fraction) declares it beside the first, from the first's
        # GAS_HIT at the arrival level.
        assert closest_approach(tmp_path / f"flight{i}.jsonl", source) <= threshold, s
        assert s["reached_source"] and s["arrived_by"] in ("reading", "peer"), s
        assert np.linalg.norm(np.asarray(s["arrived_position_enu"]) - source) <= threshold, s
    downwind, upwind = (s["search"] for s in summaries)
    # The downwind UAV smelled gas at once; the upwind one heard of it first and used it.
    assert downwind["first_detection_s"] is not None and downwind["first_detection_s"] < 5.0
    assert upwind["first_peer_detection_s"] is not None
    assert upwind["peer_detections_used"] > 0
    if upwind["first_detection_s"] is not None:
        assert upwind["first_peer_detection_s"] <= upwind["first_detection_s"]


def test_two_companions_fly_the_wind_plumes_default_recipe_to_the_source(
    server: Any, tmp_path: Path
) -> None:
    # wind_plume's defaults flown live: the guided state on the swarm's shared belief. The
    # downwind UAV starts in the plume, the upwind one where there is no gas: its copy of
    # the belief is made of the other's readings (GAS_READ), its wind is the autopilot's.
    sim, ports, swarm_base = server
    summaries = fly_pair(ports, swarm_base, WIND_GUIDED_CHECKPOINT, [], 90, tmp_path)
    source = np.asarray(sim.world.swarm.map.sources[0])
    mission = load_mission(MISSION)
    wind, threshold = np.asarray(mission.world.plume.wind), mission.episode.success_threshold
    for i, s in enumerate(summaries):
        # The wind read over MAVLink (WIND_COV) is the world's, within the estimate noise.
        assert s["search"]["wind_enu"] is not None, s
        assert np.linalg.norm(np.asarray(s["search"]["wind_enu"][:2]) - wind) < 1.5, s
        assert closest_approach(tmp_path / f"flight{i}.jsonl", source) <= threshold, s
        if s["reached_source"]:
            assert np.linalg.norm(np.asarray(s["arrived_position_enu"]) - source) <= threshold
    upwind = summaries[1]["search"]
    assert upwind["peer_readings_used"] > 0, upwind
    assert upwind["belief"]["entropy"] < 0.6, upwind


@pytest.mark.slow  # 6.5 s; the default run flies the guided state live in wind
def test_cast_and_surge_flies_live_from_the_autopilots_wind(server: Any, tmp_path: Path) -> None:
    sim, ports, _ = server
    _, summary = fly_one(ports, MISSION, ["--policy", "cast-surge"], 90, tmp_path)

    source = np.asarray(sim.world.swarm.map.sources[0])
    threshold = load_mission(MISSION).episode.success_threshold
    assert closest_approach(tmp_path / "flight.jsonl", source) <= threshold, summary
    if summary["reached_source"]:  # the concentration test fired: it holds there
        assert np.linalg.norm(np.asarray(summary["arrived_position_enu"]) - source) <= threshold


@pytest.fixture
def intermittent_server() -> Iterator[tuple[Any, PortPlan, int]]:
    with running_sim("intermittent_plume", 1, seed=4) as (sim, ports, swarm_base):
        source = np.asarray(sim.world.swarm.map.sources[0])
        place(f"tcp:127.0.0.1:{ports.tcp(0)}", 1, (float(source[0]) + 8.0, float(source[1])))
        yield sim, ports, swarm_base


@pytest.mark.slow  # 12-15 s each; the default run flies the guided state live in wind
@pytest.mark.parametrize("state", ["belief", "guided"])
def test_the_belief_states_fly_live_and_the_belief_closes_in_on_the_leak(
    state: str, intermittent_server: Any, tmp_path: Path
) -> None:
    # One companion 8 m downwind of the leak in the intermittent plume: its belief is kept on
    # board from its own hits and misses and the autopilot's wind. On the guided state the
    # companion also keeps its own infotaxis, and the policy reads the move it would make.
    sim, ports, _ = intermittent_server
    checkpoint = GUIDED_CHECKPOINT if state == "guided" else BELIEF_CHECKPOINT
    time_limit = 60 if state == "guided" else 40
    _, summary = fly_one(
        ports, "intermittent_plume", ["--model", str(checkpoint)], time_limit, tmp_path
    )

    search = summary["search"]
    assert search["detected"] and search["wind_enu"] is not None, search
    belief = search["belief"]
    source = np.asarray(sim.world.swarm.map.sources[0])
    # Nothing was known at the start (entropy 1 over 625 cells of a 100 m area); the hits
    # narrowed it down to a few 4 m cells, around the leak. (Live timing changes the track
    # from run to run: the mean was 10.75 m off in one CI run, within 10 m in others.)
    assert belief["entropy"] < 0.6, belief
    threshold = load_mission("intermittent_plume").episode.success_threshold
    if state == "belief":
        assert np.linalg.norm(np.asarray(belief["mean_en"]) - source[:2]) < 12.0, (belief, source)
    else:
        move = np.asarray(belief["infotaxis_move"])
        assert move.shape == (3,) and np.linalg.norm(move) in (0.0, pytest.approx(1.0)), belief
        assert closest_approach(tmp_path / "flight.jsonl", source) <= threshold, summary
    if summary["reached_source"]:
        assert np.linalg.norm(np.asarray(summary["arrived_position_enu"]) - source) <= threshold


@pytest.mark.slow  # 20 s; the default run flies the guided state live in wind
def test_two_companions_keep_copies_of_one_shared_belief_from_each_others_readings(
    tmp_path: Path,
) -> None:
    # Two companions in the intermittent plume on the guided state's shared belief
    # (intermittent_plume's learning.guided_belief): UAV 1 starts 8 m downwind of the leak,
    # UAV 2 25 m off across the wind, where it reads almost nothing. Each sends every
    # reading it takes over the swarm link (GAS_READ) and takes in the other's.
    with running_sim("intermittent_plume", 2, seed=4) as (sim, ports, swarm_base):
        source = np.asarray(sim.world.swarm.map.sources[0])
        starts = [(8.0, 0.0), (0.0, 25.0)]
        for i, (east, north) in enumerate(starts):
            start = (float(source[0]) + east, float(source[1]) + north)
            place(f"tcp:127.0.0.1:{ports.tcp(i)}", i + 1, start)
        procs = []
        for i in range(2):
            cmd = [
                sys.executable, "-m", "companion.cli", "fly",
                "--connect", f"udpin:127.0.0.1:{ports.udp_client(i)}",
                "--mission", "intermittent_plume", "--model", str(GUIDED_CHECKPOINT),
                "--end", "hold", "--time-limit", "45",
                "--summary", str(tmp_path / f"summary{i}.json"),
                "--log", str(tmp_path / f"flight{i}.jsonl"),
                "--swarm-listen", f"udpin:127.0.0.1:{swarm_base + i}",
                "--swarm-peer", f"udpout:127.0.0.1:{swarm_base + 1 - i}",
            ]  # fmt: skip
            procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        outputs = [p.communicate(timeout=150)[0].decode(errors="replace") for p in procs]

    for proc, out in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, out[-2000:]
    summaries = [json.loads((tmp_path / f"summary{i}.json").read_text()) for i in range(2)]
    decisions = [
        sum(
            1
            for line in (tmp_path / f"flight{i}.jsonl").read_text().splitlines()
            if json.loads(line).get("event") == "decision"
        )
        for i in range(2)
    ]
    near, far = (s["search"] for s in summaries)
    # Each took in most of the other's readings (one per decision; the rest came after it
    # stopped, or before it started).
    for mine, theirs in ((near, decisions[1]), (far, decisions[0])):
        assert mine["peer_readings_used"] >= 0.5 * min(decisions), (mine, decisions)
        assert mine["peer_readings_used"] <= theirs + 1, (mine, decisions)
    assert all(s["swarm"]["readings_received"] > 0 for s in summaries), summaries
    # The far UAV's belief was made mostly of the near one's hits: both copies narrowed it
    # down to the same few cells around the leak.
    beliefs = [near["belief"], far["belief"]]
    assert all(b["entropy"] < 0.6 for b in beliefs), beliefs
    means = np.array([b["mean_en"] for b in beliefs])
    assert np.linalg.norm(means[0] - means[1]) < 4.0, beliefs
    assert all(np.linalg.norm(m - source[:2]) < 12.0 for m in means), (beliefs, source)
    # The last metres: the likelihood test's posterior (on both UAVs' readings) steered a
    # move on board (episode.likelihood_approach), and whoever arrived is within th_succ.
    events = [
        json.loads(line)
        for i in range(2)
        for line in (tmp_path / f"flight{i}.jsonl").read_text().splitlines()
    ]
    assert any(e.get("event") == "decision" and e.get("approach") for e in events)
    threshold = load_mission("intermittent_plume").episode.success_threshold
    for s in summaries:
        if s["reached_source"]:
            assert np.linalg.norm(np.asarray(s["arrived_position_enu"]) - source) <= threshold
