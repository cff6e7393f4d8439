"""Position and detection sharing between the companions of a swarm, over MAVLink on UDP.

A vehicle's autopilot knows nothing of the other UAVs (a real SITL or flight controller has
no ADSB of its swarm), so the companions tell each other: each sends its own vehicle's
position and the velocity it commands (its intended move) as ``ADSB_VEHICLE`` (the payload
contract, docs/payload.md: ``ICAO_address`` = the system id, geometric altitude, heading and
speeds) to every peer a few times a second, and reads theirs with the same
``PayloadDecoder`` that reads the simulator's neighbours. A peer not heard for ``stale_s``
wall seconds is forgotten. The separation rule then sees what it sees in training: where
the others are and where they are going.

With ``share_detections`` each companion also sends its UAV's latest gas detection as
``DEBUG_FLOAT_ARRAY`` "GAS_HIT" (docs/payload.md: where in the mission's ENU frame, the
mean reading, and its age when sent), with the positions at the same rate; ``detections``
gives the peers' latest ones, aged to now, less those older than ``detection_stale_s``.
Garbage and malformed messages are counted (``errors``), never raised.

With ``share_readings`` (the guided state's shared belief, ``learning.guided_belief:
shared``, or the likelihood arrival test on the swarm's readings,
``episode.arrival_likelihood_readings: swarm``) each companion also sends every reading
its UAV takes, hit or miss, as ``DEBUG_FLOAT_ARRAY`` "GAS_READ": its latest
``READINGS_PER_MESSAGE`` readings in every message, numbered within the search (an epoch
drawn for each search, a seq from 0), so a reading goes out several times and one lost
datagram loses none. ``new_readings`` gives each
peer reading once: copies are dropped by (system id, epoch, seq).

Any MAVLink-capable network carries it: a mesh radio, a ground network, or loopback for
SITLs (``--swarm-listen udpin:0.0.0.0:15501 --swarm-peer udpout:10.0.0.2:15501 ...``).
Sending never raises into the caller; a lost datagram is just a late neighbour.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from pymavlink import mavutil

from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import (
    DETECTION_NAME,
    READINGS_NAME,
    READINGS_PER_MESSAGE,
    PayloadDecoder,
    PayloadError,
    Reading,
    encode_detection,
    encode_neighbours,
    encode_readings,
)

__all__ = ["DetectionSource", "PeerDetection", "PeerReading", "ReadingSource", "SwarmLink"]

log = logging.getLogger("companion.onboard.swarm_link")

DetectionSource = Callable[[], tuple[np.ndarray, float, float] | None]
"""This UAV's latest detection: ((3,) ENU position, level, time.monotonic() of it), or None."""


ReadingSource = Callable[[], tuple[int, list[tuple[int, np.ndarray, float, float]]] | None]
"""This UAV's search epoch and latest readings, each (seq, (3,) ENU position, mean level,
time.monotonic() of it), oldest first; or None while there are none."""

_SEEN_KEPT = 4096
"""Sequence numbers remembered per peer's search, to drop copies of its readings."""


class PeerReading(NamedTuple):
    """A peer's reading (hit or miss), aged to the moment it was handed over."""

    system_id: int
    position_enu: np.ndarray
    """(3,) mission ENU metres."""
    level: float
    """The mean reading."""
    age_s: float
    """Seconds since the reading."""


class PeerDetection(NamedTuple):
    """A peer's latest gas detection, aged to the moment it was asked for."""

    system_id: int
    position_enu: np.ndarray
    """(3,) mission ENU metres."""
    level: float
    """The detection's mean reading."""
    age_s: float
    """Seconds since the detection: the age it was sent with plus the time since it came."""


class SwarmLink:
    """One companion's share of the swarm's positions and gas detections: a listening
    socket and its peers."""

    def __init__(
        self,
        listen: str,
        peers: Sequence[str],
        frame: GeodeticFrame,
        system_id: int,
        *,
        rate_hz: float = 5.0,
        stale_s: float = 3.0,
        detection_stale_s: float = 60.0,
    ) -> None:
        """``listen``: a pymavlink URL this companion reads (``udpin:HOST:PORT``);
        ``peers``: one URL per other companion (``udpout:HOST:PORT``). It listens at once
        and sends once ``attach`` gives it this vehicle's state (and ``share_detections``
        its detections). ``detection_stale_s``: older detections are not given."""
        if not 0 < system_id < 256:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        if not detection_stale_s > 0:
            raise ValueError(f"detection_stale_s must be > 0, got {detection_stale_s}")
        self.frame = frame
        self.system_id = system_id
        self.rate_hz = rate_hz
        self.stale_s = stale_s
        self.detection_stale_s = detection_stale_s
        self._state: Callable[[], tuple[np.ndarray, np.ndarray] | None] = lambda: None
        self._detection: DetectionSource = lambda: None
        self._readings: ReadingSource = lambda: None
        self._seen: dict[int, tuple[int, deque[int], set[int]]] = {}
        """Per peer: the epoch of its search and the seqs already taken (oldest first)."""
        self._pending: deque[Reading] = deque(maxlen=_SEEN_KEPT)
        self.readings_received = 0
        """Peer readings taken (each once)."""
        # MAVLink 2 from the first byte (GAS_HIT is a DEBUG_FLOAT_ARRAY, a MAVLink 2 message),
        # as companion.onboard.link's connection.
        os.environ["MAVLINK20"] = "1"
        ids = {"source_system": system_id, "source_component": 191, "dialect": "ardupilotmega"}
        self._rx = mavutil.mavlink_connection(listen, **ids)
        # Garbage becomes BAD_DATA (counted) instead of an exception out of recv_match.
        self._rx.mav.robust_parsing = True
        self._tx = [mavutil.mavlink_connection(url, **ids) for url in peers]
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

    def detections(self, now: float | None = None) -> list[PeerDetection]:
        """The peers' latest detections, aged to ``now`` (time.monotonic(); default: now),
        by system id; those older than ``detection_stale_s`` are left out."""
        now = time.monotonic() if now is None else now
        with self._lock:
            heard = list(self._decoder.detections.values())
        out = []
        for d in sorted(heard, key=lambda d: d.system_id):
            age = d.age_at(now)
            if age <= self.detection_stale_s:
                out.append(PeerDetection(d.system_id, d.position_enu.copy(), d.level, age))
        return out

    def share_detections(self, source: DetectionSource) -> None:
        """What to share: ``source()`` gives this UAV's latest detection, ((3,) ENU position,
        level, time.monotonic() when it was made), or None while there is none; it is sent
        with the positions, at ``rate_hz``, with its age then."""
        self._detection = source

    def share_readings(self, source: ReadingSource) -> None:
        """What to share for a shared belief: ``source()`` gives this UAV's search epoch and
        latest readings (:data:`ReadingSource`); they are sent with the positions, at
        ``rate_hz``, up to ``READINGS_PER_MESSAGE`` of them, with their ages then."""
        self._readings = source

    def new_readings(self, now: float | None = None) -> list[PeerReading]:
        """The peers' readings heard since the last call, each once, aged to ``now``
        (time.monotonic(); default: now)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            pending = list(self._pending)
            self._pending.clear()
        return [
            PeerReading(r.system_id, r.position_enu.copy(), r.level, r.age_at(now)) for r in pending
        ]

    @property
    def errors(self) -> Counter[str]:
        """Messages received and refused, by reason (``PayloadDecoder.errors``: garbage is
        ``bad_data``, a malformed GAS_HIT ``detection_*``)."""
        with self._lock:
            return Counter(self._decoder.errors)

    def attach(self, state: Callable[[], tuple[np.ndarray, np.ndarray] | None]) -> None:
        """What to send: this vehicle's (3,) ENU position and (3,) ENU velocity (the one it
        commands: its intended move), or None while unknown."""
        self._state = state

    @property
    def peers_heard(self) -> list[int]:
        """System ids of every peer heard since the start."""
        with self._lock:
            return sorted(self._heard)

    def summary(self) -> dict[str, int]:
        """The flight summary's ``swarm`` part."""
        return {
            "peers_heard": len(self.peers_heard),
            "positions_received": self.received,
            "positions_sent": self.sent,
            "readings_received": self.readings_received,
        }

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(2.0)
        for conn in (self._rx, *self._tx):
            conn.close()

    def _publish(self) -> None:
        while not self._stop.wait(1.0 / self.rate_hz):
            messages = self._outgoing()
            for conn in self._tx:
                try:
                    for msg in messages(conn.mav):
                        conn.mav.send(msg)
                    self.sent += 1
                except OSError as err:
                    self.send_errors += 1
                    if self.send_errors <= 3:
                        log.warning("swarm send failed: %s", err)

    def _outgoing(self) -> Callable[[Any], list[Any]]:
        """What to send this round, for a peer connection's encoder: this vehicle's
        ADSB_VEHICLE (when its state is known) and its latest GAS_HIT (when there is one)."""
        state = self._state()
        if state is not None and not (np.isfinite(state[0]).all() and np.isfinite(state[1]).all()):
            state = None
        hit = self._detection()
        readings = self._readings()
        now = time.monotonic()

        def encode(mav: Any) -> list[Any]:
            out: list[Any] = []
            if state is not None:
                pos, vel = state
                ids = np.array([self.system_id])
                out += encode_neighbours(mav, pos[None, :], ids, self.frame, vel[None, :])
            if hit is not None:
                position, level, when = hit
                try:
                    age = max(0.0, now - float(when))
                    out.append(encode_detection(mav, position, level, age, round(now * 1e6)))
                except (PayloadError, TypeError, ValueError) as err:
                    self.send_errors += 1
                    if self.send_errors <= 3:
                        log.warning("detection not sent: %s", err)
            if readings is not None and readings[1]:
                epoch, recent = readings
                try:
                    rows = [
                        (seq, pos, level, max(0.0, now - float(when)))
                        for seq, pos, level, when in recent[-READINGS_PER_MESSAGE:]
                    ]
                    out.append(encode_readings(mav, epoch, rows, round(now * 1e6)))
                except (PayloadError, TypeError, ValueError) as err:
                    self.send_errors += 1
                    if self.send_errors <= 3:
                        log.warning("readings not sent: %s", err)
            return out

        return encode

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                msg: Any = self._rx.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                continue
            if msg is None or not self._wanted(msg):
                continue
            with self._lock:
                if self._decoder.handle(msg):
                    self.received += 1
                    if msg.get_type() == "ADSB_VEHICLE":
                        self._heard[int(msg.ICAO_address)] = time.monotonic()
                for reading in self._decoder.take_readings():
                    self._take(reading)

    def _take(self, reading: Reading) -> None:
        """Queue a peer's reading unless it is a copy of one already taken (under the lock)."""
        epoch, order, seen = self._seen.get(reading.system_id, (-1, deque(), set()))
        if reading.epoch != epoch:  # the peer's new search: its old numbers are done
            epoch, order, seen = reading.epoch, deque(), set()
            self._seen[reading.system_id] = (epoch, order, seen)
        if reading.seq in seen:
            return
        seen.add(reading.seq)
        order.append(reading.seq)
        if len(order) > _SEEN_KEPT:
            seen.discard(order.popleft())
        self._pending.append(reading)
        self.readings_received += 1

    def _wanted(self, msg: Any) -> bool:
        """A peer's position or detection, or garbage (for the count); not our own."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return True
        if kind == "ADSB_VEHICLE":
            return int(msg.ICAO_address) != self.system_id
        if kind == "DEBUG_FLOAT_ARRAY" and msg.name in (DETECTION_NAME, READINGS_NAME):
            return msg.get_srcSystem() != self.system_id
        return False
