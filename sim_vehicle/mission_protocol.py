"""The vehicle side of the MAVLink mission protocol, for missions, fences and rally points.

Upload: MISSION_COUNT -> the vehicle asks for each item in turn (MISSION_REQUEST from
ArduPilot, as the SITL here does even to a client answering with MISSION_ITEM_INT;
MISSION_REQUEST_INT from PX4) -> MISSION_ITEM_INT (or MISSION_ITEM) -> after the last one
a MISSION_ACK with the result. Download: MISSION_REQUEST_LIST -> MISSION_COUNT ->
MISSION_REQUEST_INT / MISSION_REQUEST per item -> MISSION_ITEM_INT / MISSION_ITEM -> the
client's MISSION_ACK. MISSION_CLEAR_ALL empties a type (``MAV_MISSION_TYPE_ALL`` all).

A fence (``MAV_MISSION_TYPE_FENCE``) is handed to ``accept_fence`` before it is stored: a
fence it refuses is answered with its MAV_MISSION_RESULT and the old one stays, as on
ArduPilot. Missions and rally points are stored and read back, never flown.

Retries: a repeated MISSION_COUNT restarts the upload; an item sent again (its request
was lost and asked again) is answered by asking for the next one. The vehicle itself
never re-asks on a timeout: on loopback nothing is lost, and a client that times out
sends its last message again. Replies go back on the link the request came from.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarm_common.mission import MissionItem, mission_item

__all__ = ["MAX_ITEMS", "MISSION_MESSAGES", "MissionItem", "MissionStore"]

MAV = mavlink
Message = Any
"""A pymavlink message object."""

MISSION_MESSAGES = (
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_CLEAR_ALL",
)
"""The messages ``MissionStore.handle`` takes."""

MAX_ITEMS = 700
"""Items per mission type; a larger MISSION_COUNT is answered MAV_MISSION_NO_SPACE."""

_TYPES = (MAV.MAV_MISSION_TYPE_MISSION, MAV.MAV_MISSION_TYPE_FENCE, MAV.MAV_MISSION_TYPE_RALLY)


@dataclass
class _Upload:
    """An upload in progress."""

    mission_type: int
    count: int
    peer: tuple[int, int]
    """(system, component) of the uploading client."""
    items: list[MissionItem] = field(default_factory=list)


class MissionStore:
    """Stored items per mission type and the protocol that fills and reads them."""

    def __init__(
        self,
        mav: mavlink.MAVLink,
        flavour: Literal["px4", "ardupilot"],
        accept_fence: Callable[[Sequence[MissionItem]], int],
    ) -> None:
        self.mav = mav
        self.flavour = flavour
        self.accept_fence = accept_fence
        self.items: dict[int, list[MissionItem]] = {t: [] for t in _TYPES}
        self._upload: _Upload | None = None

    def handle(self, msg: Message) -> list[Message]:
        """The replies to one MISSION_* message (for the link it came from)."""
        kind = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = int(getattr(msg, "mission_type", 0))
        if kind == "MISSION_CLEAR_ALL":
            return [self._clear(peer, mission_type)]
        if kind == "MISSION_ACK":
            return []  # the end of a download: nothing to answer
        if mission_type not in _TYPES:
            return [self._ack(peer, MAV.MAV_MISSION_UNSUPPORTED, mission_type)]
        if kind == "MISSION_COUNT":
            return self._on_count(peer, int(msg.count), mission_type)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(peer, msg, mission_type)
        if kind == "MISSION_REQUEST_LIST":
            count = len(self.items[mission_type])
            return [self.mav.mission_count_encode(*peer, count, mission_type)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return [self._item(peer, int(msg.seq), mission_type, kind == "MISSION_REQUEST_INT")]
        return []

    # -- upload -----------------------------------------------------------------------

    def _on_count(self, peer: tuple[int, int], count: int, mission_type: int) -> list[Message]:
        if count > MAX_ITEMS:
            return [self._ack(peer, MAV.MAV_MISSION_NO_SPACE, mission_type)]
        if count == 0:
            self._upload = None
            return [self._ack(peer, self._store(mission_type, []), mission_type)]
        self._upload = _Upload(mission_type, count, peer)
        return [self._request(peer, 0, mission_type)]

    def _on_item(self, peer: tuple[int, int], msg: Message, mission_type: int) -> list[Message]:
        up = self._upload
        if up is None or up.peer != peer or up.mission_type != mission_type:
            return [self._ack(peer, MAV.MAV_MISSION_ERROR, mission_type)]
        seq = int(msg.seq)
        expected = len(up.items)
        if seq < expected:  # sent again: our request for the next one was lost
            return [self._request(peer, expected, mission_type)]
        if seq > expected:
            self._upload = None
            return [self._ack(peer, MAV.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        up.items.append(mission_item(msg))
        if len(up.items) < up.count:
            return [self._request(peer, len(up.items), mission_type)]
        self._upload = None
        return [self._ack(peer, self._store(mission_type, up.items), mission_type)]

    def _store(self, mission_type: int, items: list[MissionItem]) -> int:
        if mission_type == MAV.MAV_MISSION_TYPE_FENCE:
            result = int(self.accept_fence(items))
            if result != MAV.MAV_MISSION_ACCEPTED:
                return result
        self.items[mission_type] = list(items)
        return int(MAV.MAV_MISSION_ACCEPTED)

    def _clear(self, peer: tuple[int, int], mission_type: int) -> Message:
        types = _TYPES if mission_type == MAV.MAV_MISSION_TYPE_ALL else (mission_type,)
        if any(t not in _TYPES for t in types):
            return self._ack(peer, MAV.MAV_MISSION_UNSUPPORTED, mission_type)
        for t in types:
            self._store(t, [])
        return self._ack(peer, MAV.MAV_MISSION_ACCEPTED, mission_type)

    # -- download ---------------------------------------------------------------------

    def _item(self, peer: tuple[int, int], seq: int, mission_type: int, as_int: bool) -> Message:
        stored = self.items[mission_type]
        if not 0 <= seq < len(stored):
            return self._ack(peer, MAV.MAV_MISSION_INVALID_SEQUENCE, mission_type)
        it = stored[seq]
        head = (*peer, seq, it.frame, it.command, 0, 0, it.param1, it.param2, it.param3, it.param4)
        if as_int:
            return self.mav.mission_item_int_encode(*head, it.x, it.y, it.z, mission_type)
        return self.mav.mission_item_encode(*head, it.x * 1e-7, it.y * 1e-7, it.z, mission_type)

    # -- messages ---------------------------------------------------------------------

    def _request(self, peer: tuple[int, int], seq: int, mission_type: int) -> Message:
        if self.flavour == "ardupilot":
            return self.mav.mission_request_encode(*peer, seq, mission_type)
        return self.mav.mission_request_int_encode(*peer, seq, mission_type)

    def _ack(self, peer: tuple[int, int], result: int, mission_type: int) -> Message:
        return self.mav.mission_ack_encode(*peer, result, mission_type)
