"""MAVProxy, the real ground-station console, flies a simulated ArduCopter headless.

MAVProxy is driven the way ../shared/MAVLINK_NOTES.md says works: commands piped into its
stdin with pauses (``--cmd`` would run before the first heartbeat). It connects to the
vehicle's TCP server as it would to an ArduCopter SITL, downloads the parameters, and the
test checks in the simulator's own state that each command took effect.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from missions import load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")

pytestmark = pytest.mark.skipif(
    not Path(MAVPROXY).exists(), reason="MAVProxy is installed by scripts/bootstrap.sh"
)


def wait_for(what: str, predicate, timeout: float = 15.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.05)


def test_mavproxy_sets_guided_arms_takes_off_and_lands(tmp_path: Path) -> None:
    base = free_base(1, 1)
    server = MavlinkServer(
        load_mission("quick"),
        n_vehicles=1,
        flavour="ardupilot",
        speedup=2.0,
        ports=PortPlan(tcp_base=base, udp_client_base=None, udp_server_base=None),
    )
    server.start()
    proxy = subprocess.Popen(
        [MAVPROXY, f"--master=tcp:127.0.0.1:{base}", "--nowait",
         "--default-modules=mode,arm,cmdlong,param", f"--state-basedir={tmp_path}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, cwd=tmp_path,
    )  # fmt: skip
    autopilot = server.vehicles[0].autopilot

    def say(command: str) -> None:
        assert proxy.stdin is not None
        proxy.stdin.write(command + "\n")
        proxy.stdin.flush()

    try:
        wait_for("MAVProxy connects", lambda: server.counters(0).frames > 0)
        time.sleep(1.0)  # let it finish its start-up requests
        say("mode GUIDED")
        wait_for("GUIDED", lambda: autopilot.mode.name == "GUIDED")
        say("arm throttle")
        wait_for("armed", lambda: autopilot.armed)
        ground = float(server.world.state.positions[0][2])
        say("takeoff 5")
        wait_for("climbed 4.5 m", lambda: server.world.state.positions[0][2] - ground > 4.5)
        say("mode LAND")
        wait_for("LAND", lambda: autopilot.mode.name == "LAND")
        wait_for("down again", lambda: server.world.state.positions[0][2] - ground < 0.5, 30.0)
    finally:
        proxy.terminate()
        out = proxy.communicate(timeout=10)[0]
        server.stop()

    assert "Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED" in out
    assert "Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED" in out
    assert "Received" in out and "parameters" in out  # its parameter download worked
