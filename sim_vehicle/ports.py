"""Where each simulated vehicle listens and sends: the port plan, and free ports for tests.

``PortPlan`` gives vehicle i its TCP server (ArduPilot SITL style, 5760 + 10 i), its UDP
endpoint to a listening client (PX4 SITL style, 14540 + i) and its UDP server
(14640 + i); ``free_base`` finds a base whose ports are all free, for tests and benchmarks.
"""

from __future__ import annotations

import random
import socket
from dataclasses import dataclass

__all__ = ["PortPlan", "free_base"]


def free_base(stride: int, count: int, host: str = "127.0.0.1") -> int:
    """A random base port whose ``count`` ports (base + stride * i) are free for TCP and UDP
    on ``host``: for tests and benchmarks that start servers beside other runs."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - stride * count)
        if all(_port_free(host, base + stride * i) for i in range(count)):
            return base
    raise RuntimeError(f"no {count} free ports {stride} apart on {host}")


def _port_free(host: str, port: int) -> bool:
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind((host, port))
            except OSError:
                return False
    return True


@dataclass(frozen=True)
class PortPlan:
    """Where vehicle i (0-based) listens and sends; ``None`` turns an endpoint off."""

    tcp_base: int | None = 5760
    """TCP server of vehicle i at tcp_base + tcp_stride * i (ArduPilot SITL: 5760 + 10 i)."""
    tcp_stride: int = 10
    udp_client_base: int | None = 14540
    """Vehicle i sends to host:udp_client_base + i (PX4 SITL: 14540 + i; client udpin)."""
    udp_server_base: int | None = 14640
    """Vehicle i listens on udp_server_base + i and answers whoever sends to it (udpout)."""
    host: str = "127.0.0.1"

    def tcp(self, i: int) -> int | None:
        return None if self.tcp_base is None else self.tcp_base + self.tcp_stride * i

    def udp_client(self, i: int) -> int | None:
        return None if self.udp_client_base is None else self.udp_client_base + i

    def udp_server(self, i: int) -> int | None:
        return None if self.udp_server_base is None else self.udp_server_base + i

    def check(self, n: int) -> None:
        """Raise ValueError, naming the field, if n vehicles' ports clash or do not exist."""
        seen: dict[tuple[str, int], str] = {}
        for i in range(n):
            for name, proto, port in (
                ("tcp_base", "tcp", self.tcp(i)),
                ("udp_client_base", "udp", self.udp_client(i)),
                ("udp_server_base", "udp", self.udp_server(i)),
            ):
                if port is None:
                    continue
                if not 1 <= port <= 65535:
                    raise ValueError(f"{name}: vehicle {i} would get port {port}, not 1..65535")
                if (proto, port) in seen:
                    raise ValueError(
                        f"{name}: vehicle {i} would get {proto} port {port}, already the "
                        f"{seen[proto, port]}; choose other base ports"
                    )
                seen[proto, port] = f"{name} port of vehicle {i}"

    def describe(self, n: int) -> str:
        """The plan as printed on start: one line per vehicle."""
        lines = []
        for i in range(n):
            parts = [f"vehicle {i} (sysid {i + 1}):"]
            if (tcp := self.tcp(i)) is not None:
                parts.append(f"tcp server {self.host}:{tcp}")
            if (out := self.udp_client(i)) is not None:
                parts.append(f"udp to {self.host}:{out} (client udpin)")
            if (srv := self.udp_server(i)) is not None:
                parts.append(f"udp server {self.host}:{srv} (client udpout)")
            lines.append("  ".join(parts))
        return "\n".join(lines)
