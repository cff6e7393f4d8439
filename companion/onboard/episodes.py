"""Many episodes in one ``companion fly`` (``--control stdio``): how ``companion swarm``
drives a companion, one sortie at a time, while its learner, federation client and link
stay up between them.

The protocol is JSON lines. On stdin: ``{"episode": K}`` flies episode K (a fresh
``Agent`` on the same link and learner), ``{"stop": true}`` (or the end of stdin) ends the
search at once with a landing and then the program. On stdout: ``{"event": "control",
"ready": true}`` when the companion takes commands, every event of the flight log as it
happens (``decision`` carries the position, the mean gas reading, the score so far and
the mode), and after each episode (and its federation round, when one is due:
``OnboardLearner.end_episode``) ``{"event": "episode_done", "episode": K, ...}`` with
its score, arrival, steps, collisions, final position, the bytes the federation client moved
and the uploads the server acknowledged, then ``{"event": "model", "version": V}``.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
from collections.abc import Callable
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companion.onboard.agent import Agent
    from companion.onboard.learner import OnboardLearner
    from companion.onboard.link import VehicleLink
    from fedserver.client import BackgroundClient


class _Commands:
    """stdin read on a thread: commands queued; a stop reaches the running agent at once."""

    def __init__(self, stream: IO[str]) -> None:
        self.queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self.agent: Agent | None = None
        self.stopped = threading.Event()
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(stream,), name="control", daemon=True).start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            try:
                command = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(command, dict):
                continue
            if command.get("stop"):
                break
            self.queue.put(command)
        self.stopped.set()
        with self._lock:
            if self.agent is not None:
                self.agent.request_stop()
        self.queue.put(None)

    def running(self, agent: Agent | None) -> None:
        with self._lock:
            self.agent = agent
        if agent is not None and self.stopped.is_set():
            agent.request_stop()


def fly_episodes(
    link: VehicleLink,
    make_agent: Callable[[IO[str]], Agent],
    learner: OnboardLearner | None,
    background: BackgroundClient | None,
    *,
    stdin: IO[str] | None = None,
    stdout: IO[str] | None = None,
) -> dict[str, Any]:
    """Fly the episodes stdin asks for; the last one's summary, with ``end_reason``
    ``episodes_done`` when the companion was told to stop (or stdin ended)."""
    out = stdout if stdout is not None else sys.stdout
    write_lock = threading.Lock()

    def emit(record: dict[str, Any]) -> None:
        with write_lock:
            out.write(json.dumps(record) + "\n")
            out.flush()

    commands = _Commands(stdin if stdin is not None else sys.stdin)
    emit({"event": "control", "ready": True})
    flown = 0
    last: dict[str, Any] = {}
    while True:
        command = commands.queue.get()
        if command is None:
            break
        episode = int(command.get("episode", flown))
        if flown:  # the vehicle was moved (a reset, a new sortie): its new home first
            link.forget_home()
        agent = make_agent(out)
        commands.running(agent)
        summary = agent.run()
        commands.running(None)
        if learner is not None and not commands.stopped.is_set():
            learner.end_episode(episode)  # the round, when one is due
        flown += 1
        last = summary
        client = None if background is None else background.client
        emit(
            {
                "event": "episode_done",
                "episode": episode,
                **summary["episode"],
                "end_reason": summary["end_reason"],
                "final_position_enu": summary["final_position_enu"],
                "bytes_sent": 0 if client is None else client.bytes_sent,
                "bytes_received": 0 if client is None else client.bytes_received,
                "uploads_acked": _acked(background),
            }
        )
        emit({"event": "model", "version": None if learner is None else learner.global_version})
    if flown:
        _land_if_flying(link, emit)
    return {**last, "end_reason": "episodes_done", "episodes_flown": flown}


def _land_if_flying(link: VehicleLink, emit: Callable[[dict[str, Any]], None]) -> None:
    """Told to stop between episodes, with the vehicle still holding where the last one
    ended: land it before the program ends."""
    from companion.onboard.link import MAV, LinkError

    tel = link.telemetry()
    if not tel.armed or tel.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND:
        return
    try:
        link.land()
        emit({"event": "end_action", "action": "land"})
        tel = link.wait_until(
            "landing", lambda t: t.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND, 120.0
        )
        emit({"event": "landed", "position": None if tel.pos_enu is None else tel.pos_enu.tolist()})
    except LinkError as err:
        emit({"event": "intervention", "reason": "end_action_failed", "detail": str(err)})


def _acked(background: BackgroundClient | None) -> int:
    """Uploads the server has acknowledged as accepted to this process so far."""
    if background is None:
        return 0
    return sum(1 for r in list(background.receipts) if r.status == "accepted")
