"""``sim-vehicle``: serve a mission's simulated UAVs over MAVLink, as SITL instances would.

    sim-vehicle --mission quick -n 3 --flavour ardupilot --speedup 5

prints the port plan, then runs until interrupted (or for ``--duration`` wall seconds).
Errors are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from missions import MissionError, load_mission
from sim_vehicle.autopilot_config import PROFILES
from sim_vehicle.mavlink import SIM_CMD_RESET, MavlinkServer, PortPlan


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    try:
        mission = load_mission(args.mission)
        ports = PortPlan(
            tcp_base=args.base_port,
            udp_client_base=args.udp_port,
            udp_server_base=args.udp_server_port,
        )
        server = MavlinkServer(
            mission,
            n_vehicles=args.n,
            flavour=args.flavour,
            speedup=args.speedup,
            physics_rate=args.physics_rate,
            ports=ports,
            seed=args.seed,
            payload_rate=args.payload_rate,
            signing_key=_read_key(args.signing_key) if args.signing_key else None,
            profile=args.profile,
            gps_delay=args.gps_delay,
            ekf_delay=args.ekf_delay,
            home_delay=args.home_delay,
            prearm_delay=args.prearm_delay,
            telemetry_delay=args.telemetry_delay,
            rc_throttle=args.rc_throttle,
            truth_file=args.truth,
        )
        asyncio.run(_serve(server, args.duration))
    except (MissionError, ValueError, OSError) as exc:
        message = " ".join(str(exc).split())
        print(f"sim-vehicle: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


async def _serve(server: MavlinkServer, duration: float | None) -> None:
    n = len(server.vehicles)

    def ready() -> None:
        print(
            f"sim-vehicle: {n} {server.flavour} vehicle(s) of mission {server.mission.name!r}, "
            f"physics {1 / server.dt:g} Hz x speedup {server.speedup:g}, "
            f"payload {server.payload_rate:g} Hz",
            flush=True,
        )
        print(server.ports.describe(n), flush=True)
        print(
            f"episodes: COMMAND_LONG {SIM_CMD_RESET} (SIM_CMD_RESET) to any vehicle resets "
            "the world or the vehicle (docs/sim_vehicle.md, Episodes)",
            flush=True,
        )

    serving = asyncio.create_task(server.serve(ready))
    if duration is None:
        await serving
        return
    with contextlib.suppress(asyncio.TimeoutError):
        await asyncio.wait_for(asyncio.shield(serving), duration)
    server.stop()
    await serving


def _port(text: str) -> int | None:
    """A port number, or ``off`` for no such endpoint."""
    if text.lower() == "off":
        return None
    value = int(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port 1..65535 or off, got {text}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-vehicle", description=__doc__.split("\n")[0])
    p.add_argument("--mission", required=True, help="bundled mission name or YAML path")
    p.add_argument("-n", type=int, default=None, help="vehicles (default: the mission's swarm)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="ardupilot")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicle time / wall time")
    p.add_argument("--physics-rate", type=float, default=50.0, help="physics steps per second")
    _add_endpoint_args(p)
    p.add_argument(
        "--payload-rate",
        type=float,
        default=5.0,
        help="payload messages (gas, nearest object, neighbours) per second, 0 for none",
    )
    _add_startup_args(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the world (map, homes)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="log bad input and events")
    return p


def _add_endpoint_args(p: argparse.ArgumentParser) -> None:
    """The endpoints' ports and MAVLink 2 signing."""
    p.add_argument(
        "--base-port", type=_port, default=5760, help="TCP server of vehicle i: P + 10 i (or off)"
    )
    p.add_argument(
        "--udp-port", type=_port, default=14540, help="vehicle i sends UDP to P + i (or off)"
    )
    p.add_argument(
        "--udp-server-port",
        type=_port,
        default=14640,
        help="vehicle i answers UDP on P + i (or off)",
    )
    p.add_argument(
        "--truth",
        type=Path,
        default=None,
        metavar="FILE",
        help="append each map's ground truth (source, towers, terrain, homes) as JSON lines",
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        help="file with a 32-byte MAVLink 2 signing key: sign every frame, refuse unsigned ones",
    )


def _add_startup_args(p: argparse.ArgumentParser) -> None:
    """The start-up profile, the delays that override it and the RC's throttle."""
    p.add_argument(
        "--profile",
        choices=tuple(PROFILES),
        default="instant",
        help="start-up: instant (ready at once, the default) or arducopter-sitl (boots as "
        "the ArduCopter SITL was measured, its RC throttle at 1000); the delays override it",
    )
    p.add_argument(
        "--gps-delay",
        type=float,
        default=None,
        help="vehicle seconds to a GPS fix (ArduCopter SITL: 10; default 0)",
    )
    p.add_argument(
        "--ekf-delay",
        type=float,
        default=None,
        help="vehicle seconds to a good position estimate: no local position, no arming in "
        "GUIDED before (ArduCopter SITL: 41.5; default 0)",
    )
    p.add_argument(
        "--home-delay",
        type=float,
        default=None,
        help="vehicle seconds to home and the EKF origin (ArduCopter SITL: 20; default: "
        "with the position estimate)",
    )
    p.add_argument(
        "--prearm-delay",
        type=float,
        default=None,
        help="vehicle seconds until the sensor pre-arm checks pass (ArduCopter SITL: 23.5; "
        "default: with home)",
    )
    p.add_argument(
        "--telemetry-delay",
        type=float,
        default=None,
        help="vehicle seconds until requested streams flow (ArduCopter SITL: 2.5; default 0)",
    )
    p.add_argument(
        "--rc-throttle",
        type=int,
        default=None,
        help="the RC's throttle stick in µs when no RC override holds it (default 1500: "
        "LOITER hovers; ArduCopter SITL: 1000, LOITER descends)",
    )


def _read_key(path: Path) -> bytes:
    key = path.read_bytes().strip()
    if len(key) != 32:
        raise ValueError(f"{path}: a MAVLink 2 signing key is 32 bytes, got {len(key)}")
    return key
