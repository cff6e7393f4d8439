"""The autopilot's own fence on the real ArduCopter SITL (companion.onboard.autopilot_fence).

The companion writes the mission's area and altitude band into ArduPilot's fence before it
arms; a second client on SERIAL1 reads it back on its own (mission protocol, parameters),
so the truth is the autopilot's, not the companion's. Then ``companion fly`` (the real
command, its own process) flies a policy at the east wall at full speed from a cold start,
and is killed with SIGKILL at full speed 13 m before the wall: ArduCopter flies its last
setpoint for GUID_TIMEOUT (3 s, 15 m). The vehicle's own GLOBAL_POSITION_INT on SERIAL1
says where it stops.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from pymavlink import mavutil
from sitlhelpers import COMPANION, ORIGIN, SOURCE_SET, ArduSitl

from companion.onboard.autopilot_fence import autopilot_fence, install_autopilot_fence
from companion.onboard.link import MavlinkLink, MissionItem
from missions import Mission, load_mission

SPEEDUP = 5.0
MAV = mavutil.mavlink
FULL_SPEED = 5.0
KILL_WITHIN = 13.0
"""Metres before the wall at which the companion is killed (at full speed)."""


class Observer:
    """A second client on the SITL's SERIAL1: its own reads of the fence and parameters,
    and the vehicle's track (GLOBAL_POSITION_INT in the mission's ENU), mode and texts."""

    def __init__(self, sitl: ArduSitl) -> None:
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(
            sitl.url(1), source_system=250, source_component=190, dialect="ardupilotmega"
        )
        if self.conn.wait_heartbeat(timeout=20) is None:
            raise AssertionError("no HEARTBEAT on SERIAL1")
        self.track: list[tuple[float, float, float, float, float]] = []
        """(vehicle s, east, north, height above home, east velocity)."""
        self.modes: list[tuple[float, int]] = []
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def read_fence(self) -> list[MissionItem]:
        """The fence, downloaded with the mission protocol (MISSION_REQUEST_LIST ...)."""
        c = self.conn
        c.mav.mission_request_list_send(1, 1, MAV.MAV_MISSION_TYPE_FENCE)
        count = c.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
        assert count is not None and count.mission_type == MAV.MAV_MISSION_TYPE_FENCE
        items = []
        for seq in range(count.count):
            c.mav.mission_request_int_send(1, 1, seq, MAV.MAV_MISSION_TYPE_FENCE)
            it = c.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5)
            assert it is not None and it.seq == seq
            items.append(MissionItem(it.command, it.frame, it.param1, x=it.x, y=it.y))
        c.mav.mission_ack_send(1, 1, MAV.MAV_MISSION_ACCEPTED, MAV.MAV_MISSION_TYPE_FENCE)
        return items

    def read_param(self, name: str) -> float:
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        end = time.monotonic() + 5
        while time.monotonic() < end:
            msg = self.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
            if msg is not None and msg.param_id == name:
                return float(msg.param_value)
        raise AssertionError(f"no PARAM_VALUE for {name}")

    def follow(self) -> None:
        """Stream positions (10 vehicle Hz) and record them on a thread."""
        self.conn.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_POSITION, 10, 1)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "GLOBAL_POSITION_INT" and (msg.lat, msg.lon) != (0, 0):
                e, n, _ = pymap3d.geodetic2enu(msg.lat * 1e-7, msg.lon * 1e-7, ORIGIN[2], *ORIGIN)
                t = msg.time_boot_ms / 1000.0
                self.track.append((t, float(e), float(n), msg.relative_alt / 1000, msg.vy / 100))
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                if not self.modes or self.modes[-1][1] != msg.custom_mode:
                    t = self.track[-1][0] if self.track else 0.0
                    self.modes.append((t, int(msg.custom_mode)))
            elif kind == "STATUSTEXT":
                self.texts.append(str(msg.text))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        self.conn.close()


def test_the_fence_is_written_and_read_back_on_a_real_arducopter(
    sitls: Callable[..., ArduSitl],
) -> None:
    sitl = sitls(speedup=SPEEDUP)
    mission = load_mission("quick")
    link = MavlinkLink(sitl.url(), mission)  # the first client: the SITL starts
    try:
        link.wait_autopilot(20.0)
        fence = install_autopilot_fence(link, mission)
        observer = Observer(sitl)
        try:
            items = observer.read_fence()
            params = {name: observer.read_param(name) for name, _ in fence.params}
        finally:
            observer.close()
    finally:
        link.close()

    assert [(it.command, it.param1, it.x, it.y) for it in items] == [
        (it.command, it.param1, it.x, it.y) for it in fence.items
    ]
    assert params == dict(fence.params)
    assert fence == autopilot_fence(mission, "ardupilot")


def leaver_model(tmp_path: Path, mission: Mission) -> Path:
    """A checkpoint whose greedy action is always "east" (as tests/companion's)."""
    from companion.core.actions import DIRECTIONS
    from companion.core.step import make_policy, perception_config
    from companion.core.weights import save_checkpoint

    obs_dim = perception_config(mission, 1.0).state_size
    weights = make_policy(mission, 1, obs_dim, seed=0).get_weights(0)
    last = max(int(k.split(".")[1]) for k in weights if k.startswith("actor."))
    weights[f"actor.{last}.weight"][:] = 0.0
    weights[f"actor.{last}.bias"][:] = 0.0
    weights[f"actor.{last}.bias"][int(np.argmax(DIRECTIONS @ np.array([1.0, 0, 0])))] = 10.0
    path = tmp_path / "east.safetensors"
    save_checkpoint(path, weights, mission, obs_dim)
    return path


def stopping_bound(speed: float, sitl_params: dict[str, float]) -> float:
    """How far past the fence ArduCopter may stop from ``speed`` v: its fence check (the
    copter scheduler's, 10 Hz or faster: v / 10), the deceleration's ramp at PSC_JERK_XY j
    (a / j seconds, at most v a / j metres), then braking at WPNAV_ACCEL a (v^2 / 2a)."""
    a, jerk = sitl_params["WPNAV_ACCEL"] / 100.0, sitl_params["PSC_JERK_XY"]
    return speed / 10.0 + speed * a / jerk + speed**2 / (2 * a)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("fence", "avoid"),
    [("on", 3), ("on", 0), ("off", 3)],
    ids=["fence_and_avoidance", "fence_breach_action", "no_autopilot_fence"],
)
def test_a_killed_companion_s_vehicle_stops_at_the_real_autopilot_s_fence(
    fence: str, avoid: int, sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    """``fence_and_avoidance``: ArduCopter's defaults (AVOID_ENABLE 3 uses the fence): its
    avoidance slows the GUIDED velocity to stop FENCE_MARGIN inside. ``fence_breach_action``:
    avoidance off, the breach action alone (RTL). ``no_autopilot_fence``: the baseline."""
    mission = load_mission(
        "quick", {"episode.speed": FULL_SPEED, "episode.arrival_concentration": 1e9}
    )
    sitl = sitls(speedup=SPEEDUP, params={"AVOID_ENABLE": avoid})
    proc = subprocess.Popen(
        [COMPANION, "fly", "--connect", sitl.url(), "--mission", "quick",
         "--model", str(leaver_model(tmp_path, mission)), "--gas", "virtual",
         "--set", SOURCE_SET, "--set", f"episode.speed={FULL_SPEED}",
         "--set", "episode.arrival_concentration=1e9", "--end", "hold",
         "--time-limit", "120", "--log", str(tmp_path / "flight.jsonl"),
         *([] if fence == "on" else ["--no-autopilot-fence"])],
        stdout=subprocess.DEVNULL, stderr=(tmp_path / "stderr.txt").open("wb"),
    )  # fmt: skip
    observer: Observer | None = None
    try:
        # The SITL starts its clock when the companion connects; SERIAL1 answers after.
        end = time.monotonic() + 20
        while observer is None:
            try:
                observer = Observer(sitl)
            except (OSError, AssertionError):
                assert time.monotonic() < end, "SERIAL1 never answered"
                time.sleep(0.5)
        params = {n: observer.read_param(n) for n in ("WPNAV_ACCEL", "PSC_JERK_XY")}
        observer.follow()
        wall = mission.area.bounds[0][1]
        end = time.monotonic() + 150
        while True:
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
            assert time.monotonic() < end, "never flew at the wall at full speed"
            if observer.track:
                t, east, _, _, ve = observer.track[-1]
                if ve >= 0.9 * FULL_SPEED and wall - east <= KILL_WITHIN:
                    break
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        killed_at = t
        # Follow it for 12 vehicle seconds: the 3 s of GUID_TIMEOUT and the braking.
        while observer.track[-1][0] < killed_at + 12.0:
            assert time.monotonic() < end + 30
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        if observer is not None:
            observer.close()

    track = np.array(observer.track)
    after = track[track[:, 0] >= killed_at]
    beyond = float(after[:, 1].max() - wall)
    bound = stopping_bound(float(after[:, 4].max()), params)  # at its fastest after the kill
    modes_after = [mode for t, mode in observer.modes if t >= killed_at]
    print(f"\n{fence}/AVOID_ENABLE {avoid}: killed at {east:.2f} m east ({ve:.2f} m/s), "
          f"stopped {beyond:+.2f} m past the wall (bound {bound:.2f} m), modes {modes_after}, "
          f"texts {[x for x in observer.texts if 'ence' in x]}")  # fmt: skip
    if fence == "off":
        # The baseline: 15 m of its last setpoint carry it past the wall, then it brakes.
        assert beyond > 0.0 and modes_after in ([], [4])
        return
    assert beyond <= bound
    if avoid:
        assert beyond < 0.0  # the autopilot's avoidance stopped it inside the area
    else:
        assert modes_after[:1] == [6]  # RTL
        assert "Polygon fence breached" in observer.texts
