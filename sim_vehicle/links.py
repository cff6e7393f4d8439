"""A vehicle's links to its clients: their parsers, queued frames, datagrams and accounting.

A ``Link`` is one way to reach a client (a TCP connection or a UDP peer) on one of the
vehicle's MAVLink channels, with its own pymavlink parser (``new_parser``, which checks
MAVLink 2 signatures when given a key); ``datagrams`` packs frames for UDP.
``LinkCounters`` is a vehicle's input accounting over its links.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.streams import CHANNELS

__all__ = [
    "MAX_DATAGRAM",
    "TCP_CHANNEL",
    "UDP_CLIENT_CHANNEL",
    "UDP_SERVER_CHANNEL",
    "Link",
    "LinkCounters",
    "datagrams",
    "new_parser",
    "signing_timestamp",
]

TCP_CHANNEL, UDP_CLIENT_CHANNEL, UDP_SERVER_CHANNEL = CHANNELS
"""Each endpoint is one MAVLink channel of the vehicle, with its own stream rates."""
MAX_DATAGRAM = 1400
"""Bytes of frames one UDP datagram carries at most (below a 1500-byte MTU)."""


@dataclass
class LinkCounters:
    """Per-vehicle input accounting (summed over its links)."""

    frames: int = 0
    """Good MAVLink 2 frames handed to the autopilot."""
    bad_data: int = 0
    """Garbage, truncated or corrupt input (pymavlink BAD_DATA or parser errors)."""
    mavlink1: int = 0
    """MAVLink 1 frames (dropped: the simulator speaks MAVLink 2 only)."""
    bad_signature: int = 0
    """With signing on: unsigned or wrongly signed frames (dropped)."""
    handler_errors: int = 0
    """Messages whose handling raised (logged, dropped)."""
    dropped_out: int = 0
    """Frames not sent because a TCP client stopped reading."""
    clients: int = 0
    """TCP clients connected now."""


class Link:
    """One way to reach a client: a TCP connection or a UDP peer, with its own parser.

    Frames queue up and leave in one write per physics tick (``flush``), as a real
    autopilot's serial or UDP buffer sends them: one syscall per link and tick instead of
    one per frame, which is what made many vehicles fall behind real time.
    """

    def __init__(
        self,
        write: Callable[[list[bytes]], None],
        name: str,
        signing_key: bytes | None = None,
        channel: int = TCP_CHANNEL,
    ) -> None:
        self.channel = channel
        """The vehicle's MAVLink channel this link is on (its endpoint's): stream rates
        are kept per channel."""
        self._write = write
        self._pending: list[bytes] = []
        self.name = name
        self.signing_key = signing_key
        self.parser = new_parser(signing_key)
        self.has_layout = False
        """Whether this link has been sent the payload's sensor layout."""
        self.heard = False
        """Whether a good frame came in on this link: ArduPilot sends STATUSTEXT only to a
        channel that has heard from its client (a silent client gets none)."""

    def send_bytes(self, data: bytes) -> None:
        """Queue one frame; it leaves with the next ``flush``."""
        self._pending.append(data)

    def flush(self) -> None:
        """Hand every queued frame to the socket, in order."""
        if self._pending:
            frames, self._pending = self._pending, []
            self._write(frames)


def datagrams(frames: list[bytes]) -> list[bytes]:
    """Whole frames packed into datagrams of at most MAX_DATAGRAM bytes (a larger frame
    alone); MAVLink over UDP allows several frames per datagram and PX4 and ArduPilot
    both send them so."""
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for frame in frames:
        if chunk and size + len(frame) > MAX_DATAGRAM:
            out.append(b"".join(chunk))
            chunk, size = [], 0
        chunk.append(frame)
        size += len(frame)
    if chunk:
        out.append(b"".join(chunk))
    return out


def new_parser(signing_key: bytes | None = None) -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
    parser.robust_parsing = True
    if signing_key is not None:
        # pymavlink then checks every frame's signature (and its timestamp against replay);
        # with no allow_unsigned_callback an unsigned frame is refused too.
        parser.signing.secret_key = signing_key
    return parser


def signing_timestamp() -> int:
    """MAVLink 2 signing time: 10 µs units since 2015-01-01 00:00 UTC."""
    return int((time.time() - 1420070400) * 100_000)
