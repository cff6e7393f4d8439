"""The autopilot's own geofence, written by the companion (companion.onboard.autopilot_fence).

The pure part (mission -> polygon, altitudes, parameters; read-back comparison) runs
without sockets. The rest is the real thing: both links (pymavlink and MAVSDK) upload the
fence to sim_vehicle over loopback with the mission protocol, set and read the
parameters, and the simulator's own autopilot (its stored fence and parameters) is the
truth. Then ``companion fly`` as a subprocess is killed with SIGKILL while it flies at the
fence at full speed, and the simulator's world says where the vehicle stopped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_fly import Sim, fly

from companion.core.actions import DIRECTIONS
from companion.core.step import make_policy, perception_config
from companion.core.weights import save_checkpoint
from companion.onboard.autopilot_fence import (
    ACTION_CODES,
    autopilot_fence,
    fence_differences,
    install_autopilot_fence,
)
from companion.onboard.link import LinkError, MavlinkLink, MissionItem
from missions import Mission, load_mission
from sim_vehicle.autopilot import REAL32
from swarm_common.geodesy import GeodeticFrame

FENCE = 1  # MAV_MISSION_TYPE_FENCE
HOUSE = [[-28.0, -28.0], [28.0, -28.0], [28.0, 8.0], [0.0, 28.0], [-28.0, 8.0]]


def enu_of(mission: Mission, vertices: tuple[tuple[float, float], ...]) -> np.ndarray:
    o = mission.area.origin
    lla = [(lat, lon, o.alt) for lat, lon in vertices]
    return GeodeticFrame(o.lat, o.lon, o.alt).to_enu(lla)[:, :2]


# -- the pure part --------------------------------------------------------------------


def test_a_box_area_becomes_its_four_corners_and_the_altitude_band() -> None:
    mission = load_mission("quick")

    fence = autopilot_fence(mission, "ardupilot")

    corners = [[-30.0, -30.0], [30.0, -30.0], [30.0, 30.0], [-30.0, 30.0]]
    assert np.abs(enu_of(mission, fence.vertices) - corners).max() < 0.01
    assert [(it.command, it.param1, it.frame) for it in fence.items] == [(5001, 4.0, 0)] * 4
    assert [(it.x, it.y) for it in fence.items] == [
        (round(lat * 1e7), round(lon * 1e7)) for lat, lon in fence.vertices
    ]
    assert fence.params == (
        ("FENCE_TYPE", 13.0),
        ("FENCE_ALT_MAX", 25.0),
        ("FENCE_ALT_MIN", 5.0),
        ("FENCE_MARGIN", 2.0),
        ("FENCE_ACTION", 1.0),
        ("FENCE_ENABLE", 1.0),  # last: on only once all of it is written
    )


def test_a_polygon_area_keeps_its_vertices_and_px4_gets_a_ceiling_and_hold() -> None:
    mission = load_mission("quick", {"area.box": None, "area.polygon": HOUSE})

    fence = autopilot_fence(mission, "px4")

    assert np.abs(enu_of(mission, fence.vertices) - HOUSE).max() < 0.01
    assert {it.param1 for it in fence.items} == {5.0}
    assert fence.params == (("GF_MAX_VER_DIST", 25.0), ("GF_ACTION", 2.0))
    assert fence.alt_min is None and fence.action == "hold"


def test_a_thin_band_keeps_a_margin_that_passes_ardupilot_s_prearm_check() -> None:
    mission = load_mission("quick", {"area.altitude": {"min": 9.0, "max": 11.0}})

    params = dict(autopilot_fence(mission, "ardupilot").params)

    assert params["FENCE_MARGIN"] == 0.5  # a quarter of the band, as the companion's own
    assert params["FENCE_ALT_MAX"] - params["FENCE_ALT_MIN"] > 2 * params["FENCE_MARGIN"]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
@pytest.mark.parametrize("action", ["rtl", "hold", "land", "report"])
def test_each_breach_action_is_the_flavour_s_own_number(flavour: str, action: str) -> None:
    fence = autopilot_fence(load_mission("quick"), flavour, action)  # type: ignore[arg-type]

    name = "FENCE_ACTION" if flavour == "ardupilot" else "GF_ACTION"
    assert dict(fence.params)[name] == ACTION_CODES[flavour][action]  # type: ignore[index]


def test_an_unknown_action_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="action"):
        autopilot_fence(load_mission("quick"), "ardupilot", "loiter")  # type: ignore[arg-type]


def test_every_difference_in_the_read_back_is_named() -> None:
    fence = autopilot_fence(load_mission("quick"), "ardupilot")
    params = dict(fence.params)
    moved = [*fence.items[:2], MissionItem(5001, 0, 4.0, x=fence.items[2].x + 50, y=0)]

    assert fence_differences(fence, fence.items, params) == []
    found = fence_differences(fence, moved, {**params, "FENCE_ALT_MAX": 100.0})
    del params["FENCE_ENABLE"]
    missing = fence_differences(fence, fence.items, params)

    assert found[0] == "4 fence items written, 3 read back"
    assert found[1].startswith("fence vertex 2: (")
    assert found[2] == "FENCE_ALT_MAX: 25 written, 100 read"
    assert missing == ["FENCE_ENABLE: not read back"]


# -- against sim_vehicle over loopback -----------------------------------------------


def open_link(sim: Sim, backend: str) -> Any:
    if backend == "mavsdk":
        pytest.importorskip("mavsdk.asyncio", reason="needs MAVSDK-Python 4.x")
        from companion.onboard.link_mavsdk import MavsdkLink

        url = (
            f"udpin://127.0.0.1:{sim.ports.udp_client(0)}"
            if sim.flavour == "px4"
            else f"tcpout://127.0.0.1:{sim.ports.tcp(0)}"
        )
        link: Any = MavsdkLink(url, sim.mission)
    else:
        link = MavlinkLink(sim.url(), sim.mission)
    link.wait_autopilot(10.0)
    return link


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_the_fence_is_written_read_back_and_held_by_the_autopilot(
    flavour: str, backend: str
) -> None:
    mission = load_mission("quick", {"area.box": None, "area.polygon": HOUSE})
    sim = Sim(flavour, mission=mission)
    link = open_link(sim, backend)
    try:
        fence = install_autopilot_fence(link, mission)
    finally:
        link.close()
        sim.server.stop()

    autopilot = sim.server.vehicles[0].autopilot
    (zone,) = autopilot.fence.zones
    assert zone.inclusion and zone.vertices_en is not None
    assert np.abs(zone.vertices_en - HOUSE).max() < 0.01
    assert len(autopilot.missions.items[FENCE]) == 5
    for name, value in fence.params:
        assert autopilot.param(name) == value, name
    if flavour == "ardupilot":
        assert autopilot.fence.enabled_fences(autopilot.param) == 1 | 4  # floor: once up


def tamper_with_the_stored_fence(sim: Sim) -> None:
    """The simulated autopilot stores the last vertex 1 m further north than it was sent
    (a broken autopilot, or a link that corrupts what it carries)."""
    store = sim.server.vehicles[0].autopilot.missions
    accept = store.accept_fence

    def accept_and_move(items: Any) -> int:
        result = accept(items)
        items[-1] = dataclasses.replace(items[-1], x=items[-1].x + 90)
        return result

    store.accept_fence = accept_and_move


def test_fly_refuses_when_the_fence_reads_back_different(tmp_path: Path) -> None:
    sim = Sim("ardupilot")
    tamper_with_the_stored_fence(sim)
    try:
        summary = fly(sim, tmp_path, "--policy", "gradient")
        armed = sim.server.vehicles[0].autopilot.armed
    finally:
        sim.server.stop()

    assert summary["exit_code"] == 1 and not armed
    assert summary["end_reason"].startswith("link_error: the autopilot's fence differs")
    assert "fence vertex 3: (" in summary["end_reason"]


def test_a_parameter_the_autopilot_lacks_is_named() -> None:
    sim = Sim("ardupilot")
    del sim.server.vehicles[0].autopilot.params["FENCE_ALT_MIN"]
    link = open_link(sim, "pymavlink")
    try:
        with pytest.raises(LinkError, match="FENCE_ALT_MIN: no PARAM_VALUE"):
            install_autopilot_fence(link, sim.mission)
    finally:
        link.close()
        sim.server.stop()


def test_no_autopilot_fence_leaves_the_autopilot_s_fence_alone(tmp_path: Path) -> None:
    sim = Sim("ardupilot")
    tamper_with_the_stored_fence(sim)
    try:
        summary = fly(
            sim, tmp_path, "--policy", "gradient", "--no-autopilot-fence",
            "--time-limit", "2", "--end", "hold",
        )  # fmt: skip
        autopilot = sim.server.vehicles[0].autopilot
    finally:
        sim.server.stop()

    assert summary["exit_code"] == 0, summary["end_reason"]
    assert autopilot.param("FENCE_ENABLE") == 0 and autopilot.missions.items[FENCE] == []
    log = [json.loads(line) for line in (tmp_path / "flight.jsonl").read_text().splitlines()]
    assert "autopilot_fence" not in [r["event"] for r in log]


# -- kill -9 at the fence -------------------------------------------------------------

FULL_SPEED = 5.0
"""The policy's speed (episode.speed = safety.max_speed)."""
DIAMOND = [[0.0, -28.0], [28.0, 0.0], [0.0, 28.0], [-28.0, 0.0]]
"""The area: sim_vehicle's world keeps a vehicle inside the area's bounding box, so only
slanted edges leave room to see how far past the fence it stops (19.8 m at an edge's
middle here)."""
HALF_DIAGONAL = 28.0
KILL = {
    "episode.speed": FULL_SPEED,
    "episode.arrival_concentration": 1e9,  # fly on past the source
    "world.obstacles.count": 0,  # a straight line to the wall
    "area.box": None,
    "area.polygon": DIAMOND,
}
KILL_SET = [
    "--set", f"episode.speed={FULL_SPEED}", "--set", "episode.arrival_concentration=1e9",
    "--set", "world.obstacles.count=0", "--set", "area.box=null",
    "--set", f"area.polygon={DIAMOND}",
]  # fmt: skip


def leaver_checkpoint(path: Path, mission: Mission, direction: np.ndarray) -> Path:
    """A model whose greedy action is always the move toward ``direction``."""
    obs_dim = perception_config(mission, 1.0).state_size
    weights = make_policy(mission, 1, obs_dim, seed=0).get_weights(0)
    last = max(int(k.split(".")[1]) for k in weights if k.startswith("actor."))
    weights[f"actor.{last}.weight"][:] = 0.0
    weights[f"actor.{last}.bias"][:] = 0.0
    weights[f"actor.{last}.bias"][int(np.argmax(DIRECTIONS @ direction))] = 10.0
    save_checkpoint(path, weights, mission, obs_dim)
    return path


def companion_command() -> list[str]:
    script = Path(sys.executable).with_name("companion")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from companion.cli import main; sys.exit(main())"]


def kill_at_the_fence(
    sim: Sim, tmp_path: Path, *extra: str, kill_within: float = 13.0
) -> dict[str, Any]:
    """Fly ``companion fly`` (its own process) diagonally at the diamond's farthest edge at
    full speed; SIGKILL it once it is ``kill_within`` metres from that edge at full speed;
    follow the vehicle (the world's truth) until it has stopped moving out. Returns where
    it was killed, how far past the edge it got, and the autopilot's mode and breaches."""
    start = sim.position[:2]
    signs = -np.sign(start)  # away from the start's quadrant, at the farthest edge
    signs[signs == 0] = 1.0
    unit = np.array([*signs, 0.0]) / np.sqrt(2.0)
    # The vehicle keeps start[0] * s0 - start[1] * s1 along the diagonal: room past the
    # edge before the world's bounding box (as in DIAMOND's docstring).
    room = (HALF_DIAGONAL / 2 - abs(signs[0] * start[0] - signs[1] * start[1]) / 2) * np.sqrt(2)
    assert room > 8.0, f"start {start} leaves only {room:.1f} m past the edge: pick another seed"

    def inside_by(pos: np.ndarray) -> float:
        """Metres inside the targeted edge (negative: past it)."""
        return float((HALF_DIAGONAL - signs @ pos[:2]) / np.sqrt(2.0))

    model = leaver_checkpoint(tmp_path / "leaver.safetensors", sim.mission, unit)
    proc = subprocess.Popen(
        [*companion_command(), "fly", "--connect", sim.url(), "--mission", "quick", *KILL_SET,
         "--model", str(model), "--end", "hold", "--time-limit", "120",
         "--log", str(tmp_path / "flight.jsonl"), *extra],
        stdout=subprocess.DEVNULL, stderr=(tmp_path / "stderr.txt").open("wb"),
    )  # fmt: skip
    world, autopilot = sim.server.world, sim.server.vehicles[0].autopilot
    try:
        end = time.monotonic() + 60.0
        while True:
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
            assert time.monotonic() < end, "never flew at the edge at full speed"
            pos = np.array(world.state.positions[0])
            speed = float(np.array(world.state.velocities[0]) @ unit)
            if speed >= 0.9 * FULL_SPEED and inside_by(pos) <= kill_within:
                break
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
        killed: dict[str, Any] = {"inside_m": round(inside_by(pos), 2), "speed": round(speed, 2)}
        killed["mode"] = autopilot.mode.name
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    beyond = -np.inf
    still_since = None
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        beyond = max(beyond, -inside_by(np.array(world.state.positions[0])))
        if float(np.array(world.state.velocities[0]) @ unit) > 0.05:
            still_since = None
        elif still_since is None:
            still_since = time.monotonic()
        elif time.monotonic() - still_since > 2.0 / sim.server.speedup:
            break
        time.sleep(0.002)
    return {
        "killed": killed,
        "beyond_m": round(beyond, 3),
        "mode": autopilot.mode.name,
        "breaches": autopilot.fence.breach_count,
    }


def stopping_bound(autopilot: Any, world_accel: float, physics_rate: float = 50.0) -> float:
    """How far past the fence the simulated autopilot may stop from full speed v: caught at
    the first check past the edge (v / physics rate), its deceleration ramped at its jerk
    limit j (ArduCopter: PSC_JERK_XY; a / j seconds, at most v a / j metres), then braking
    at its acceleration a (ArduCopter: WPNAV_ACCEL within the world's limit; PX4 here: the
    world's limit): v^2 / 2a; plus 0.1 m for the world truth's polling."""
    v, a, jerk = FULL_SPEED, world_accel, float("inf")
    if autopilot.flavour == "ardupilot":
        a = min(a, autopilot.param("WPNAV_ACCEL") / 100.0)
        if "PSC_JERK_XY" in autopilot.params:
            jerk = autopilot.param("PSC_JERK_XY")
    return v / physics_rate + v * a / jerk + v**2 / (2 * a) + 0.1


@pytest.mark.parametrize(
    ("flavour", "action_mode"),
    [pytest.param("ardupilot", "RTL", marks=pytest.mark.slow), ("px4", "AUTO.LOITER")],
)
def test_a_killed_companion_s_vehicle_stops_at_the_autopilot_s_fence(
    flavour: str, action_mode: str, tmp_path: Path
) -> None:
    mission = load_mission("quick", KILL)
    sim = Sim(flavour, mission=mission, seed=1)
    if flavour == "px4":
        # As long as ArduPilot's GUID_TIMEOUT: the last setpoint is flown for 3 s (PX4's
        # default 1 s holds the vehicle before the edge, and its fence has nothing to do).
        sim.server.vehicles[0].autopilot.params["COM_OF_LOSS_T"] = (3.0, REAL32)
    try:
        out = kill_at_the_fence(sim, tmp_path)
    finally:
        sim.server.stop()

    bound = stopping_bound(sim.server.vehicles[0].autopilot, mission.safety.max_accel)
    # Killed at full speed within 13 m of the edge: 3 s of its last setpoint (15 m) carry
    # it past the edge, where the fence catches it at full speed.
    assert out["killed"]["speed"] >= 0.9 * FULL_SPEED
    assert out["breaches"] >= 1 and out["mode"] == action_mode, out
    assert 0.0 < out["beyond_m"] <= bound, out
    print(f"\n{flavour}: {out}, bound {bound:.2f} m")


@pytest.mark.slow
def test_without_the_autopilot_fence_the_killed_companion_s_vehicle_goes_further(
    tmp_path: Path,
) -> None:
    mission = load_mission("quick", KILL)
    sim = Sim("ardupilot", mission=mission, seed=1)
    try:
        out = kill_at_the_fence(sim, tmp_path, "--no-autopilot-fence")
    finally:
        sim.server.stop()

    assert out["breaches"] == 0 and out["mode"] == "GUIDED"
    bound = stopping_bound(sim.server.vehicles[0].autopilot, mission.safety.max_accel)
    assert out["beyond_m"] > bound, out
    print(f"\nno autopilot fence: {out}")
