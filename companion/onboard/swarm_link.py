"""Position sharing between the companions of a swarm, over MAVLink on UDP.

A vehicle's autopilot knows nothing of the other UAVs (a real SITL or flight controller has
no ADSB of its swarm), so the companions tell each other: each sends its own vehicle's
position and the velocity it commands (its intended move) as ``ADSB_VEHICLE`` (the payload
contract, docs/payload.md: ``ICAO_address`` = the system id, geometric altitude, heading and
speeds) to every peer a few times a second, and reads theirs with the same
``PayloadDecoder`` that reads the simulator's neighbours. A peer not heard for ``stale_s``
wall seconds is forgotten. The separation rule then sees what it sees in training: where
the others are and where they are going.

Any MAVLink-capable network carries it: a mesh radio, a ground network, or loopback for
SITLs (``--swarm-listen udpin:0.0.0.0:15501 --swarm-peer udpout:10.0.0.2:15501 ...``).
Sending never raises into the caller; a lost datagram is just a late neighbour.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink import mavutil

from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import PayloadDecoder, encode_neighbours

__all__ = ["SwarmLink"]

log = logging.getLogger("companion.onboard.swarm_link")


class SwarmLink:
    """One companion's share of the swarm's positions: a listening socket and its peers."""

    def __init__(
        self,
        listen: str,
        peers: Sequence[str],
        frame: GeodeticFrame,
        system_id: int,
        *,
        rate_hz: float = 5.0,
        stale_s: float = 3.0,
    ) -> None:
        """``listen``: a pymavlink URL this companion reads (``udpin:HOST:PORT``);
        ``peers``: one URL per other companion (``udpout:HOST:PORT``). It listens at once
        and sends once ``attach`` gives it this vehicle's state."""
        if not 0 < system_id < 256:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        self.frame = frame
        self.system_id = system_id
        self.rate_hz = rate_hz
        self.stale_s = stale_s
        self._state: Callable[[], tuple[np.ndarray, np.ndarray] | None] = lambda: None
        self._rx = mavutil.mavlink_connection(listen, source_system=system_id, source_component=191)
        self._tx = [
            mavutil.mavlink_connection(url, source_system=system_id, source_component=191)
            for url in peers
        ]
        self._decoder = PayloadDecoder(frame)
        self._heard: dict[int, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self._threads = [
            threading.Thread(target=self._receive, name="swarm-rx", daemon=True),
            threading.Thread(target=self._publish, name="swarm-tx", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """(m, 3) ENU positions and (m, 3) velocities of the peers heard within ``stale_s``."""
        now = time.monotonic()
        with self._lock:
            ids = self._decoder.neighbour_ids
            fresh = np.array(
                [now - self._heard.get(int(i), -np.inf) <= self.stale_s for i in ids], dtype=bool
            )
            positions = np.asarray(self._decoder.neighbours)[fresh].reshape(-1, 3)
            velocities = np.asarray(self._decoder.neighbour_velocities)[fresh].reshape(-1, 3)
        return positions, velocities

    def attach(self, state: Callable[[], tuple[np.ndarray, np.ndarray] | None]) -> None:
        """What to send: this vehicle's (3,) ENU position and (3,) ENU velocity (the one it
        commands: its intended move), or None while unknown."""
        self._state = state

    @property
    def peers_heard(self) -> list[int]:
        """System ids of every peer heard since the start."""
        with self._lock:
            return sorted(self._heard)

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(2.0)
        for conn in (self._rx, *self._tx):
            conn.close()

    def _publish(self) -> None:
        while not self._stop.wait(1.0 / self.rate_hz):
            state = self._state()
            if state is None or not (np.isfinite(state[0]).all() and np.isfinite(state[1]).all()):
                continue
            pos, vel = state
            for conn in self._tx:
                try:
                    for msg in encode_neighbours(
                        conn.mav, pos[None, :], np.array([self.system_id]), self.frame, vel[None, :]
                    ):
                        conn.mav.send(msg)
                    self.sent += 1
                except OSError as err:
                    self.send_errors += 1
                    if self.send_errors <= 3:
                        log.warning("swarm send failed: %s", err)

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg: Any = self._rx.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=0.1)
            except (OSError, ValueError):
                continue
            if msg is None or int(msg.ICAO_address) == self.system_id:
                continue
            with self._lock:
                if self._decoder.handle(msg):
                    self._heard[int(msg.ICAO_address)] = time.monotonic()
                    self.received += 1
