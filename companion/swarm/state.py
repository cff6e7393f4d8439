"""What the swarm run knows, put together from its processes' words: each companion's JSON
lines (its flight log on stdout), the simulator's ground truth (``truth.jsonl``) and the
server's status. One lock guards it; the page, the terminal view and the results read it.
"""

from __future__ import annotations

import csv
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.swarm.status import (
    CurvePoint,
    MapInfo,
    ServerStatus,
    SwarmStatus,
    Tower,
    TrackPoint,
    UavStatus,
)
from missions import Mission

TRACK_POINTS = 400
"""Most points a UAV's track keeps on the page (thinned by half when full)."""

_STATE_OF_EVENT = {
    "control": "waiting",
    "waiting": "waiting",
    "autopilot": "waiting",
    "ready": "waiting",
    "armed_and_taking_off": "searching",
    "in_control": "searching",
    "decision": "searching",
    "arrived": "arrived",
    "landed": "landed",
}
_STATE_OF_INTERVENTION = {
    "operator_override": "overridden",
    "autopilot_failsafe": "overridden",
    "link_lost": "lost",
    "link_error": "lost",
    "collision": "crashed",
}


class _Uav:
    def __init__(self, uav_id: int) -> None:
        self.id = uav_id
        self.state = "starting"
        self.mode: str | None = None
        self.track: list[TrackPoint] = []
        self.score: float | None = None
        self.episodes_done = 0
        self.restarts = 0
        self.model_version: int | None = None
        self.report: dict[str, Any] | None = None
        self.collisions = 0
        self.steps = 0


class SwarmState:
    """The run's state under one lock (see the module docstring)."""

    def __init__(self, mission: Mission, n: int, episodes: int) -> None:
        self.mission = mission
        self.n = n
        self.episodes = episodes
        self._lock = threading.Lock()
        self.uavs = [_Uav(i + 1) for i in range(n)]
        self.episode = 0
        self.truth: dict[str, Any] | None = None
        self.rows: list[dict[str, Any]] = []
        self.server: ServerStatus | None = None
        self.running = False
        self.resumed = False
        self.episodes_this_run = 0

    # -- resuming ------------------------------------------------------------------------

    def resume(self, csv_path: Path) -> int:
        """Episodes complete in an earlier run's ``episodes.csv`` (every UAV's row there);
        the rows of a partial episode are dropped from the file."""
        if not csv_path.exists():
            return 0
        with csv_path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        counts: dict[int, int] = {}
        for row in rows:
            counts[int(row["episode"])] = counts.get(int(row["episode"]), 0) + 1
        done = 0
        while counts.get(done, 0) >= self.n:
            done += 1
        keep = [r for r in rows if int(r["episode"]) < done]
        if len(keep) != len(rows):
            with csv_path.open("w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(keep)
        self.rows = keep
        for uav in self.uavs:
            uav.episodes_done = done
        self.resumed = done > 0
        self.episode = done
        return done

    # -- truth ---------------------------------------------------------------------------

    @staticmethod
    def truth_count(path: Path) -> int:
        return len(path.read_text().splitlines()) if path.exists() else 0

    def wait_truth(self, path: Path, before: int, timeout: float) -> dict[str, Any] | None:
        """The first ground-truth line after the first ``before`` (the reset's map)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if path.exists():
                lines = path.read_text().splitlines()
                if len(lines) > before:
                    return dict(json.loads(lines[before]))
            time.sleep(0.02)
        return None

    # -- episodes ------------------------------------------------------------------------

    def new_episode(self, episode: int, truth: dict[str, Any] | None) -> None:
        with self._lock:
            self.episode = episode
            if truth is not None:
                self.truth = truth
            for uav in self.uavs:
                uav.report = None
                uav.track = []
                uav.score = None
                uav.collisions = 0
                uav.steps = 0
                if uav.state not in ("restarting", "starting"):
                    uav.state = "waiting"

    def reported(self, i: int) -> bool:
        with self._lock:
            return self.uavs[i].report is not None

    def episode_complete(self) -> bool:
        with self._lock:
            return all(u.report is not None for u in self.uavs)

    def died(self, i: int, restarts: int) -> None:
        """UAV ``i``'s companion died mid-episode: its row keeps what it had, restarted."""
        with self._lock:
            uav = self.uavs[i]
            uav.state = "restarting"
            uav.restarts = restarts
            uav.report = {"restarted": 1, "score": uav.score or 0.0, "reached": False}

    def time_out(self) -> None:
        with self._lock:
            for uav in self.uavs:
                if uav.report is None:
                    uav.report = {"score": uav.score or 0.0, "reached": False, "timed_out": 1}

    def finish_episode(self) -> list[dict[str, Any]]:
        """The episode's rows (``run.CSV_FIELDS``), with success judged on the truth."""
        with self._lock:
            rows = [self._row(uav) for uav in self.uavs]
            self.rows.extend(rows)
            for uav in self.uavs:
                uav.episodes_done = self.episode + 1
            self.episodes_this_run += 1
        return rows

    def _row(self, uav: _Uav) -> dict[str, Any]:  # under the lock
        rep = uav.report or {}
        final = rep.get("final_position_enu") or [np.nan, np.nan, np.nan]
        source = self._source()
        dist = float(np.linalg.norm(np.asarray(final) - source)) if source is not None else np.nan
        collisions = int(rep.get("collisions", uav.collisions))
        success = bool(dist <= self.mission.episode.success_threshold) and collisions == 0
        score = float(rep.get("score", 0.0))
        mine = [float(r["score"]) for r in self.rows if int(r["agent"]) == uav.id - 1][-99:]
        return {
            "episode": self.episode,
            "agent": uav.id - 1,
            "score": round(score, 4),
            "score_avg100": round(float(np.mean([*mine, score])), 4),
            "reached": int(bool(rep.get("reached", False))),
            "steps_to_source": -1 if rep.get("steps_to_source") is None else rep["steps_to_source"],
            "success": int(success),
            "collisions": collisions,
            "bytes_sent": rep.get("bytes_sent", 0),
            "bytes_received": rep.get("bytes_received", 0),
            "env_steps": rep.get("env_steps", uav.steps),
            "final_east": final[0],
            "final_north": final[1],
            "final_up": final[2],
            "source_east": "" if source is None else round(float(source[0]), 3),
            "source_north": "" if source is None else round(float(source[1]), 3),
            "source_up": "" if source is None else round(float(source[2]), 3),
            "restarted": int(rep.get("restarted", 0)),
        }

    def _source(self) -> np.ndarray | None:  # under the lock
        if self.truth is None or not self.truth.get("sources"):
            return None
        return np.asarray(self.truth["sources"][0], dtype=float)

    def save_tracks(self, path: Path) -> None:
        with self._lock:
            data = {
                "episode": self.episode,
                "truth": self.truth,
                "tracks": {u.id: [p.model_dump() for p in u.track] for u in self.uavs},
            }
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data))

    # -- what the companions say ---------------------------------------------------------

    def take_line(self, i: int, record: dict[str, Any]) -> None:
        """One JSON line of companion ``i`` (0-based)."""
        kind = str(record.get("event", ""))
        with self._lock:
            uav = self.uavs[i]
            if kind == "episode_done":
                if int(record.get("episode", -1)) == self.episode and uav.report is None:
                    uav.report = dict(record)
                return
            if kind == "decision":
                self._take_decision(uav, record)
            elif kind == "intervention":
                state = _STATE_OF_INTERVENTION.get(str(record.get("reason")))
                if state is not None:
                    uav.state = state
            elif kind == "end_action":
                uav.state = "holding" if record.get("action") == "hold" else "landed"
            elif kind == "model":
                uav.model_version = record.get("version")
            elif kind in _STATE_OF_EVENT:
                uav.state = _STATE_OF_EVENT[kind]

    def _take_decision(self, uav: _Uav, record: dict[str, Any]) -> None:  # under the lock
        uav.state = "searching"
        pos = record.get("pos")
        if pos is not None:
            gas = record.get("gas")
            uav.track.append(
                TrackPoint(
                    east=pos[0], north=pos[1], up=pos[2], gas=None if gas is None else float(gas)
                )
            )
            if len(uav.track) > TRACK_POINTS:
                uav.track = uav.track[::2]
        if record.get("score") is not None:
            uav.score = float(record["score"])
        uav.mode = record.get("mode", uav.mode)
        uav.steps += 1

    # -- the server ----------------------------------------------------------------------

    def poll_server(self, url: str, token: str, restarts: int) -> None:
        from fedserver.client import FedClient, RetryPolicy

        once = RetryPolicy(attempts=1, timeout_s=2.0)
        try:
            with FedClient(url, "uav1", token, retry=once) as client:
                st = client.status()
        except Exception:  # down, restarting, refusing: all "not up" to the page
            self.server_down(url, restarts)
            return
        rnd = st.get("round") or {}
        status = ServerStatus(
            url=url,
            up=True,
            mode=st.get("mode"),
            version=st.get("version"),
            round_id=rnd.get("round_id"),
            round_status=rnd.get("status"),
            uploaded=list(rnd.get("uploaded") or []),
            accepted=int(st.get("accepted", 0)),
            duplicates=int(st.get("duplicates", 0)),
            rejected=int(st.get("rejected", 0)),
            restarts=restarts,
        )
        with self._lock:
            self.server = status

    def server_down(self, url: str, restarts: int) -> None:
        with self._lock:
            old = self.server
            self.server = (
                ServerStatus(url=url, up=False, restarts=restarts)
                if old is None
                else old.model_copy(update={"up": False, "restarts": restarts})
            )

    # -- the status document -------------------------------------------------------------

    def status(self, elapsed_s: float) -> SwarmStatus:
        with self._lock:
            source = self._source()
            uavs = [
                UavStatus(
                    id=u.id,
                    state=u.state,  # type: ignore[arg-type]
                    mode=u.mode,
                    position=u.track[-1] if u.track else None,
                    track=list(u.track),
                    score=u.score,
                    distance_to_source=None
                    if source is None or not u.track
                    else round(
                        float(
                            np.linalg.norm(
                                np.array([u.track[-1].east, u.track[-1].north, u.track[-1].up])
                                - source
                            )
                        ),
                        2,
                    ),
                    episodes_done=u.episodes_done,
                    restarts=u.restarts,
                    model_version=u.model_version,
                )
                for u in self.uavs
            ]
            return SwarmStatus(
                mission=self.mission.name,
                episode=self.episode,
                episodes=self.episodes,
                running=self.running,
                elapsed_s=round(elapsed_s, 2),
                uavs=uavs,
                server=self.server,
                map=self._map_info(source),
                curve=self._curve(),
            )

    def _map_info(self, source: np.ndarray | None) -> MapInfo:  # under the lock
        area = self.mission.area
        (e0, e1), (n0, n1) = area.bounds
        towers = []
        if self.truth is not None and self.truth.get("towers"):
            radius = float(self.truth["towers"]["radius"])
            towers = [
                Tower(east=c[0], north=c[1], radius=radius) for c in self.truth["towers"]["centres"]
            ]
        polygon = getattr(area, "polygon", None)
        return MapInfo(
            east=(e0, e1),
            north=(n0, n1),
            polygon=None if not polygon else [(float(p[0]), float(p[1])) for p in polygon],
            fence_margin=self.mission.safety.geofence_margin,
            altitude=(area.altitude.min, area.altitude.max),
            towers=towers,
            source=None
            if source is None
            else TrackPoint(east=source[0], north=source[1], up=source[2]),
            success_threshold=self.mission.episode.success_threshold,
        )

    def _curve(self) -> list[CurvePoint]:  # under the lock
        by_episode: dict[int, list[dict[str, Any]]] = {}
        for row in self.rows:
            by_episode.setdefault(int(row["episode"]), []).append(row)
        return [
            CurvePoint(
                episode=k,
                mean_score=round(float(np.mean([float(r["score"]) for r in rows])), 3),
                success_rate=round(float(np.mean([int(r["success"]) for r in rows])), 3),
            )
            for k, rows in sorted(by_episode.items())
        ]
