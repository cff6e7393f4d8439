"""``sim-vehicle`` and ``python -m sim_vehicle``: the port plan, a real client, one-line errors."""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from missions import load_mission
from sim_vehicle.cli import _parser, main
from sim_vehicle.mavlink import MavlinkServer


def free_tcp_port() -> int:
    for _ in range(200):
        port = random.randrange(20000, 60000)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free port")


def test_module_prints_the_port_plan_and_serves_a_real_client() -> None:
    port = free_tcp_port()
    args = ["--mission", "quick", "-n", "1", "--base-port", str(port), "--udp-port", "off"]
    args += ["--udp-server-port", "off", "--speedup", "5", "--duration", "1.5"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_vehicle", *args], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()
        plan = proc.stdout.readline()
        episodes = proc.stdout.readline()
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        heartbeat = conn.wait_heartbeat(timeout=5)
        conn.close()
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()

    assert "1 ardupilot vehicle(s) of mission 'quick'" in banner
    assert f"vehicle 0 (sysid 1):  tcp server 127.0.0.1:{port}" in plan
    assert episodes.startswith("episodes: COMMAND_LONG 31010 (SIM_CMD_RESET)")
    assert heartbeat is not None and heartbeat.autopilot == 3


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--mission", "no_such_mission"], "no_such_mission"),
        (["--mission", "quick", "-n", "0"], "n_vehicles"),
        (["--mission", "quick", "-n", "2", "--udp-port", "14641"], "udp_client_base"),
        (["--mission", "quick", "--speedup", "0"], "speedup"),
        (["--mission", "quick", "--payload-rate", "-1"], "payload_rate"),
        (["--mission", "quick", "--home-delay", "-1"], "home_delay"),
        (["--mission", "quick", "--rc-throttle", "3000"], "rc_throttle"),
    ],
)
def test_errors_are_one_line_and_exit_2(
    argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(argv)

    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("sim-vehicle: error: ") and err.count("\n") == 1
    assert expected in err


def test_the_sitl_profile_is_a_start_up_the_delays_override() -> None:
    args = _parser().parse_args(["--mission", "quick", "--profile", "arducopter-sitl",
                                 "--ekf-delay", "30"])  # fmt: skip
    server = MavlinkServer(
        load_mission("quick"), profile=args.profile, ekf_delay=args.ekf_delay, n_vehicles=1
    )
    config = server.autopilot(0).config

    assert (config.gps_delay, config.home_delay, config.ekf_delay) == (10.0, 20.0, 30.0)
    assert (config.prearm_delay, config.telemetry_delay, config.rc_throttle) == (23.5, 2.5, 1000)
