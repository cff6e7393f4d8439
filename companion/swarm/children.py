"""How the swarm run starts each of its processes, and its own ground link to the
simulator (the resets between episodes).

Every command here is one a user could type: ``fedserver serve``, ``sim-vehicle``,
``companion fly``; the run only picks free loopback ports, writes the tokens and passes the
one resolved mission file to all of them.
"""

from __future__ import annotations

import secrets
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from companion.swarm.procs import Child

if TYPE_CHECKING:
    from companion.swarm.run import SwarmRun
    from sim_vehicle.ports import PortPlan

RESET_PARAM_WORLD = 0
MAP_NEW_SEEDED = 2


def start_server(run: SwarmRun, port: int | None = None) -> Any:
    """``fedserver serve`` on loopback with its state in ``DIR/fed`` (resumed when there),
    a token per UAV, and the initial model on a fresh state folder."""
    from fedserver.local import LocalServer
    from sim_vehicle.ports import free_base

    tokens = _tokens(run)
    state_dir = run.out / "fed"
    fresh = not (state_dir / "ledger.sqlite").exists() and not any(state_dir.glob("*.sqlite*"))
    init = _initial_model(run) if fresh else None
    if port is None:
        port = free_base(1, 1)
    server = LocalServer(
        state_dir,
        mission=str(run.mission_path),
        init_model=init,
        tokens=tokens,
        ports=(port,),
        log_path=run.out / "logs" / "fedserver.log",
    ).start()
    run.server_port = port
    return server


def _tokens(run: SwarmRun) -> Path:
    """``DIR/tokens.yaml`` (client -> token, for the server) and one file per UAV."""
    folder = run.out / "tokens"
    folder.mkdir(exist_ok=True)
    path = run.out / "tokens.yaml"
    if path.exists():
        tokens = yaml.safe_load(path.read_text())
    else:
        tokens = {f"uav{i + 1}": secrets.token_urlsafe(24) for i in range(run.n)}
        path.write_text(yaml.safe_dump(tokens, sort_keys=False))
        path.chmod(0o600)
    for client, token in tokens.items():
        file = folder / f"{client}.token"
        file.write_text(token + "\n")
        file.chmod(0o600)
    return path


def _initial_model(run: SwarmRun) -> Path:
    """``--model``, or a fresh model for the mission (seeded by the run's seed)."""
    if run.opts.model is not None:
        return run.opts.model
    from companion.core.step import make_policy, perception_config
    from companion.core.weights import save_checkpoint

    obs_dim = perception_config(run.mission, arrival_concentration=1.0).state_size
    policy = make_policy(run.mission, 1, obs_dim, seed=run.opts.seed)
    path = run.out / "initial_model.safetensors"
    save_checkpoint(path, policy.get_weights(0), run.mission, obs_dim=obs_dim)
    return path


def start_sim(run: SwarmRun) -> tuple[Child, PortPlan]:
    """One ``sim-vehicle`` with the swarm's vehicles, on free loopback ports."""
    from sim_vehicle.ports import PortPlan, free_base

    tcp = free_base(10, run.n)
    udp = free_base(1, run.n)
    ports = PortPlan(tcp_base=tcp, udp_client_base=None, udp_server_base=udp)
    argv = [
        sys.executable, "-m", "sim_vehicle",
        "--mission", str(run.mission_path),
        "-n", str(run.n),
        "--flavour", run.opts.flavour,
        "--speedup", f"{run.opts.speedup:g}",
        "--seed", str(run.opts.seed),
        "--base-port", str(tcp),
        "--udp-port", "off",
        "--udp-server-port", str(udp),
        "--truth", str(run.out / "truth.jsonl"),
    ]  # fmt: skip
    child = Child("sim-vehicle", argv, run.out / "logs" / "sim-vehicle.log").start()
    _wait_listening(child, [ports.tcp(i) for i in range(run.n)])  # type: ignore[misc]
    return child, ports


def _wait_listening(child: Child, ports: list[int], timeout: float = 30.0) -> None:
    """Until every TCP port listens (read from /proc, never connecting: the companion is
    each vehicle's first client)."""
    deadline = time.monotonic() + timeout
    want = {f"{p:04X}" for p in ports}
    while time.monotonic() < deadline:
        if not child.alive():
            tail = child.log_path.read_text(errors="replace")[-1500:]
            raise RuntimeError(f"sim-vehicle did not start (log: {child.log_path}):\n{tail}")
        listening = set()
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            try:
                lines = Path(table).read_text().splitlines()[1:]
            except OSError:
                continue
            for line in lines:
                cols = line.split()
                if len(cols) > 3 and cols[3] == "0A":  # LISTEN
                    listening.add(cols[1].rsplit(":", 1)[1])
        if want <= listening:
            return
        time.sleep(0.05)
    raise RuntimeError(f"sim-vehicle: ports {ports} not listening within {timeout:g} s")


def companion(run: SwarmRun, i: int, url: str) -> Child:
    """``companion fly --control stdio`` for UAV ``i`` (0-based) at ``url``."""
    uav = i + 1
    argv = [
        sys.executable, "-m", "companion.cli", "fly",
        "--connect", url,
        "--link", run.opts.link,
        "--mission", str(run.mission_path),
        "--end", "hold" if not run.opts.vehicles else "land",
        "--control", "stdio",
    ]  # fmt: skip
    argv += ["--gas", run.opts.gas]
    if run.opts.vehicles and run.n > 1:
        # Real autopilots know nothing of each other: the companions share their positions
        # (ADSB_VEHICLE over UDP, companion.onboard.swarm_link) for the separation rule.
        base = run.swarm_port_base
        argv += ["--swarm-listen", f"udpin:127.0.0.1:{base + i}"]
        for j in range(run.n):
            if j != i:
                argv += ["--swarm-peer", f"udpout:127.0.0.1:{base + j}"]
    if run.opts.learn:
        argv += ["--learn", "--checkpoint", str(run.out / "checkpoints" / f"uav{uav}.safetensors")]
        argv += ["--fedserver", run.server.url, "--client-id", f"uav{uav}"]
        argv += ["--token-file", str(run.out / "tokens" / f"uav{uav}.token")]
    elif run.opts.model is not None:
        argv += ["--model", str(run.opts.model)]
    else:
        argv += ["--policy", "gradient"]
    (run.out / "checkpoints").mkdir(exist_ok=True)

    def take(name: str, record: dict[str, Any]) -> None:
        run.state.take_line(i, record)

    return Child(f"uav{uav}", argv, run.out / "logs" / f"uav{uav}.log", lines=take)


class GroundLink:
    """The run's own MAVLink link to the simulator: a ground station on vehicle 1's UDP
    server port, for the world resets between episodes."""

    def __init__(self, udp_port: int | None, mission: Any) -> None:
        from pymavlink import mavutil

        if udp_port is None:
            raise ValueError("the simulator has no UDP server port for the ground link")
        self._mav = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{udp_port}", source_system=250, source_component=190
        )
        self._mav.mav.heartbeat_send(6, 8, 0, 0, 0)  # GCS, invalid autopilot: "I am here"

    def reset_world(self, map_seed: int, timeout: float = 10.0) -> None:
        """SIM_CMD_RESET of the whole world with a new map of ``map_seed`` (the same seed
        gives the same map), waiting for its ACK."""
        from sim_vehicle.mavlink import SIM_CMD_RESET

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._mav.mav.heartbeat_send(6, 8, 0, 0, 0)
            self._mav.mav.command_long_send(
                1, 1, SIM_CMD_RESET, 0, RESET_PARAM_WORLD, MAP_NEW_SEEDED, map_seed, 0, 0, 0, 0
            )
            ack = self._mav.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            if ack is not None and ack.command == SIM_CMD_RESET:
                if ack.result != 0:
                    raise RuntimeError(f"SIM_CMD_RESET refused: MAV_RESULT {ack.result}")
                return
        raise RuntimeError("SIM_CMD_RESET: no COMMAND_ACK from the simulator")

    def close(self) -> None:
        self._mav.close()
