"""The unchanged companion flies the real ArduCopter SITL from a cold start.

Each SITL listens with nobody connected; the companion (the real ``companion fly`` command,
as its own process) is its first client, so it meets the whole boot: positions at lat = lon
= 0, no home for ~20 vehicle s, arming refused (``Arm: Need Position Estimate``) until
~42 vehicle s. Truth comes from the SITL itself: its dataflash log (POS for the track, GUIP
for every GUIDED setpoint it accepted, MODE for mode changes), never from the companion.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitlhelpers import (
    CHECKPOINT,
    COMPANION,
    MISSION,
    ORIGIN,
    RULES,
    SOURCE_ENU,
    SOURCE_SET,
    ArduSitl,
    mode_changes,
    track_enu,
)

from missions import load_mission

SPEEDUP = 5.0


def fly_cli(
    url: str, out: Path, *extra: str, link: str = "pymavlink", timeout: float = 150.0
) -> tuple[int, dict[str, Any], str]:
    """``companion fly`` on ``url`` as its own process: (exit code, summary, stderr)."""
    summary = out / "summary.json"
    cmd = [
        COMPANION, "fly", "--connect", url, "--link", link, "--mission", "quick",
        "--model", str(CHECKPOINT), "--gas", "virtual", "--set", SOURCE_SET, *RULES,
        "--summary", str(summary), "--log", str(out / "flight.jsonl"), *extra,
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    data = json.loads(summary.read_text()) if summary.exists() else {}
    return proc.returncode, data, proc.stderr


def setpoint_gaps(sitl: ArduSitl, after_s: float, before_s: float) -> np.ndarray:
    """Vehicle seconds between the GUIP records the SITL logged in [after_s, before_s]."""
    times = np.array([g.time_s for g in sitl.guided_setpoints()])
    times = times[(times >= after_s) & (times <= before_s)]
    return np.diff(times)


def assert_reached_and_landed(sitl: ArduSitl) -> np.ndarray:
    """The SITL's own track came within the success threshold of the source and ended on
    the ground; returns the track."""
    track = track_enu(sitl, ORIGIN)
    assert track.shape[0] > 50
    source = np.array(SOURCE_ENU)
    # The source height counts from the origin's altitude; POS heights are above home,
    # and home is the origin here (the SITL's --home is the mission origin).
    closest = float(np.min(np.linalg.norm(track[:, 1:4] - source, axis=1)))
    assert closest <= MISSION.episode.success_threshold, closest
    assert track[-1, 3] < 0.5, f"not on the ground: {track[-1, 3]:.2f} m above home"
    return track


@pytest.mark.parametrize(
    "link",
    [
        "pymavlink",
        # 20 s; by default MAVSDK flies sim_vehicle (tests/companion/test_fly_mavsdk.py) and
        # the SITL is flown through pymavlink here.
        pytest.param("mavsdk", marks=pytest.mark.slow),
    ],
)
def test_a_cold_sitl_is_flown_to_the_source_and_landed(
    link: str, sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    sitl = sitls(speedup=SPEEDUP)
    url = sitl.url() if link == "pymavlink" else sitl.mavsdk_url()

    code, summary, stderr = fly_cli(url, tmp_path, link=link)
    sitl.stop()

    assert code == 0, stderr[-2000:]
    assert summary["end_reason"] == "arrived" and summary["landed"]
    # The boot was waited out, and the user was told why.
    assert "waiting for the autopilot" in stderr
    assert "Need Position Estimate" in stderr or "pre-arm" in stderr
    assert "Traceback" not in stderr
    assert_reached_and_landed(sitl)
    # The SITL's record of the setpoints it took: the stream never paused near its 3 s
    # GUID_TIMEOUT. pymavlink sends at the companion's 10 Hz; MAVSDK re-sends at 20 Hz.
    guided = [m for m in mode_changes(sitl) if m[1] == 4]
    landing = [m for m in mode_changes(sitl) if m[1] == 9]
    assert guided and landing
    gaps = setpoint_gaps(sitl, guided[-1][0] + 6.0, landing[-1][0] - 0.5)
    assert gaps.size >= 10
    assert float(np.median(gaps)) <= 0.11
    assert float(gaps.max()) < 1.0, gaps.max()


def test_errors_of_the_command_line_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    """A URL of the other backend is bad input (exit 2); nobody listening is a vehicle that
    could not be flown (exit 1); never a traceback. The bad URLs in-process, the vehicles
    that are not there through the installed command."""
    from companion.cli import main

    usage = [
        (["--link", "mavsdk", "--connect", "tcp:127.0.0.1:5760"], "not a MAVSDK URL"),
        (["--connect", "tcpout://127.0.0.1:5760"], "not a pymavlink URL"),
    ]
    for args, want_text in usage:
        assert main(["fly", "--mission", "quick", "--policy", "gradient", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("companion: error: "), err
        assert want_text in err, err
    cases = [
        (["--connect", "tcp:127.0.0.1:9"], "--connect tcp:127.0.0.1:9"),
        (["--connect", "udpin:127.0.0.1:14999", "--ready-timeout", "1"], "HEARTBEAT"),
    ]
    for args, want_text in cases:
        cmd = [COMPANION, "fly", "--mission", "quick", "--policy", "gradient", *args]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1, (args, proc.stderr)
        assert "Traceback" not in proc.stderr, proc.stderr
        assert want_text in proc.stderr, proc.stderr
        assert len([ln for ln in lines if "error" in ln]) == 1, proc.stderr


@pytest.mark.slow
def test_an_operator_override_on_the_sitl_stops_the_commanding_for_good(
    sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    """A GCS on SERIAL1 holds RC centred and switches to LOITER while the companion flies a
    long search: the companion stops, and the SITL takes no GUIDED setpoint after that."""
    from pymavlink import mavutil

    sitl = sitls(speedup=SPEEDUP)
    proc = subprocess.Popen(
        [
            COMPANION, "fly", "--connect", sitl.url(), "--mission", "quick", "--policy",
            "gradient", "--gas", "virtual", "--set", SOURCE_SET, "--set",
            "episode.arrival_concentration=1e9", "--time-limit", "40", "--end", "hold",
            "--summary", str(tmp_path / "summary.json"), "--log", str(tmp_path / "flight.jsonl"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    # SERIAL1 listens once the companion (SERIAL0's first client, a few seconds of imports)
    # has connected: connecting at once raced it.
    sitl.wait_listening(1)
    gcs = mavutil.mavlink_connection(sitl.url(1), source_system=255, autoreconnect=False)
    try:
        gcs.wait_heartbeat(timeout=30)
        log = tmp_path / "flight.jsonl"
        end = time.monotonic() + 90
        while '"in_control"' not in (log.read_text() if log.exists() else ""):
            assert time.monotonic() < end and proc.poll() is None, "the companion never flew"
            time.sleep(0.2)
        time.sleep(1.0)
        for _ in range(10):  # RC centred, as a pilot's idle sticks, then LOITER
            gcs.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
            time.sleep(0.05)
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0)
        while proc.poll() is None and time.monotonic() < end:
            gcs.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
            time.sleep(0.1)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        gcs.close()
    sitl.stop()

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["end_reason"] == "operator_override", summary
    assert proc.returncode == 1
    loiter = [t for t, mode in mode_changes(sitl) if mode == 5]
    assert loiter, mode_changes(sitl)
    after = [g for g in sitl.guided_setpoints() if g.time_s > loiter[0] + 0.2]
    assert after == []
    assert all(mode != 4 for t, mode in mode_changes(sitl) if t > loiter[0])


class Leaver:
    """A policy that always flies one of the 27 moves: it tries to leave the area."""

    def __init__(self, action: int) -> None:
        self.action = action

    def act(
        self, obs: np.ndarray, generator: Any, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array([self.action]), np.zeros(1), np.zeros(1)


def fence_excursion(track: np.ndarray) -> float:
    """Metres the (t, e, n, up) track went outside the mission's box and altitude band
    (the band counted only while flying above its floor, not on take-off and landing)."""
    (e0, e1), (n0, n1) = MISSION.area.bounds
    e, n, up = track[:, 1], track[:, 2], track[:, 3]
    out = np.maximum.reduce([e0 - e, e - e1, n0 - n, n - n1, up - MISSION.area.altitude.max])
    return float(max(0.0, out.max()))


@pytest.mark.slow
@pytest.mark.parametrize("direction", [(1.0, 0.0, 1.0), (-1.0, -1.0, 0.0)])
def test_a_policy_that_tries_to_leave_never_leaves_the_fence_on_the_sitl(
    direction: tuple[float, float, float], sitls: Callable[..., ArduSitl]
) -> None:
    """The companion's own geofence (no autopilot fence) against the real vehicle's
    dynamics: flying at a wall at full speed, it stops inside."""
    from companion.core.actions import DIRECTIONS
    from companion.onboard.agent import Agent, FlyOptions
    from companion.onboard.link import MavlinkLink
    from companion.onboard.virtual_gas import VirtualGas

    sitl = sitls(speedup=SPEEDUP)
    mission = load_mission("quick", {"world.sources": [{"position": [12.0, -8.0], "height": 12.0}]})
    link = MavlinkLink(sitl.url(), mission)
    options = FlyOptions(
        decision_period_s=mission.episode.decision_period,
        takeoff_altitude=mission.swarm.start_altitude,
        time_limit_s=40.0,
        end="land",
    )
    action = int(np.argmax(DIRECTIONS @ np.array(direction)))
    virtual = VirtualGas(mission, np.random.default_rng(0))
    agent = Agent(link, mission, options, policy=Leaver(action), virtual_gas=virtual)
    try:
        summary = agent.run()
    finally:
        link.close()
    sitl.stop()

    assert summary["end_reason"] == "time_limit", summary
    assert summary["interventions"].get("geofence", 0) >= 1
    track = track_enu(sitl, ORIGIN)
    (e0, e1), (n0, n1) = mission.area.bounds
    # It got to the wall (the fence margin is 2 m): the test flew what it claims.
    reach = max(track[:, 1].max() - e1, e0 - track[:, 1].min(), track[:, 2].max() - n1,
                n0 - track[:, 2].min())  # fmt: skip
    assert reach > -mission.safety.geofence_margin - 1.5, reach
    assert fence_excursion(track) == 0.0


@pytest.mark.slow
def test_learns_on_board_and_federates_while_flying_the_sitl(
    sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    from companion.core.step import make_policy, perception_config
    from fedserver.client import FedClient
    from fedserver.codec import save_file
    from fedserver.local import LocalServer

    mission = load_mission("quick")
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
    sitl = sitls(speedup=SPEEDUP)
    try:
        summary_path = tmp_path / "summary.json"
        cmd = [
            COMPANION, "fly", "--connect", sitl.url(), "--mission", "quick", "--learn",
            "--fedserver", server.url, "--client-id", "uav1", "--gas", "virtual",
            "--set", SOURCE_SET, *RULES, "--set", "episode.arrival_concentration=1e9",
            "--time-limit", "45", "--end", "land",
            "--checkpoint", str(tmp_path / "ckpt.safetensors"), "--summary", str(summary_path),
        ]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)
        status = FedClient(server.url, "uav1").status()
    finally:
        server.stop()
        sitl.stop()

    assert proc.returncode == 0, proc.stderr[-2000:]
    learning = json.loads(summary_path.read_text())["learning"]
    assert learning["updates"] >= 1 and learning["uploads"] >= 1
    assert status["accepted"] >= 1 and status["version"] >= 1
    assert learning["globals_adopted"] >= 1
    assert (tmp_path / "ckpt.safetensors").exists()
    assert fence_excursion(track_enu(sitl, ORIGIN)) == 0.0
    # Learning ran beside the stream: the SITL saw no setpoint gap near GUID_TIMEOUT.
    guided = [t for t, mode in mode_changes(sitl) if mode == 4]
    landing = [t for t, mode in mode_changes(sitl) if mode == 9]
    gaps = setpoint_gaps(sitl, guided[-1] + 6.0, landing[-1] - 0.5)
    assert gaps.size > 100 and float(gaps.max()) < 1.0, gaps.max()
