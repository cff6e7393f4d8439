"""``companion swarm``: the whole system as one run.

On the bundled simulator (the default) the run starts, each as its own process:

- a ``fedserver serve`` with its state in ``DIR/fed``, a token per UAV, the mission's
  federation settings and, on a fresh folder, the initial model;
- one ``sim-vehicle`` with N vehicles, which writes each map's ground truth to
  ``DIR/truth.jsonl`` (the companions never read it);
- N ``companion fly --control stdio`` processes, each talking MAVLink to its vehicle and
  HTTP to the server, as on separate companion computers. Each keeps its learner, its
  federation client and its checkpoint across episodes.

Episode k: every companion is told to fly (one JSON line on its stdin); each flies one
sortie and reports it (``episode_done``); then the world is reset over MAVLink
(``SIM_CMD_RESET``, the map chosen by the mission's schedule from the run's seed, so a
resumed run flies the same maps) and episode k + 1 starts. With ``--vehicle URL`` the
companions fly the given autopilots instead, and the next sortie starts when the operator
presses Enter.

Faults are part of the design: a companion that dies is restarted (it resumes from its
checkpoint; its row of the episode is kept with ``restarted`` = 1); a server that dies is
restarted on the same port and state folder (the ledger loses nothing; the companions'
clients retry); Ctrl-C tells every companion to stop (the vehicle lands), then stops every
process, and a later run with the same ``--out`` resumes after the last whole episode.

Results in DIR: ``episodes.csv`` (per episode and UAV, the columns of ``companion
train``'s), ``summary.json``, ``logs/`` (every process), ``tracks/`` (each episode's
tracks), the server's models in ``fed/``, and at the end ``map.png`` and ``scores.png``.
"""

from __future__ import annotations

import csv
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.offline.train import CSV_FIELDS as TRAIN_FIELDS
from companion.swarm.procs import Child
from companion.swarm.state import SwarmState
from companion.swarm.status import SwarmStatus
from missions import NO_SAFETY, Mission, load_mission

log = logging.getLogger("companion.swarm")

CSV_FIELDS = (*TRAIN_FIELDS, "restarted")
"""``companion train``'s columns (``companion.offline.train.CSV_FIELDS``), and ``restarted``:
the UAV's companion died during the episode and was restarted."""


@dataclass
class SwarmOptions:
    """What ``companion swarm`` was asked for."""

    out: Path
    mission: str = "quick"
    n: int | None = None
    episodes: int = 100
    learn: bool = True
    model: Path | None = None
    speedup: float = 10.0
    flavour: str = "px4"
    vehicles: list[str] = field(default_factory=list)
    """Real or SITL autopilots (pymavlink URLs); empty: the bundled simulator."""
    link: str = "pymavlink"
    gas: str = "mavlink"
    """The companions' gas source: ``mavlink`` (the payload) or ``virtual``."""
    seed: int = 0
    overrides: dict[str, Any] = field(default_factory=dict)
    no_safety: bool = False
    page: bool = True
    page_port: int = 0
    progress: bool = True
    episode_timeout_s: float | None = None
    """Wall seconds an episode may take (default: from the mission and the speedup)."""


@dataclass
class SwarmResult:
    episodes_done: int
    csv_path: Path
    summary_path: Path
    interrupted: bool


class SwarmRun:
    """One ``companion swarm`` run; ``run()`` flies it to the end (or to Ctrl-C)."""

    def __init__(self, opts: SwarmOptions) -> None:
        self.opts = opts
        self.out = opts.out
        self.out.mkdir(parents=True, exist_ok=True)
        self.mission = self._resolve_mission()
        self.n = self.mission.swarm.n_uavs if not opts.vehicles else len(opts.vehicles)
        self.state = SwarmState(self.mission, self.n, opts.episodes)
        self.stop_requested = threading.Event()
        self.companions: list[Child] = []
        self.sim: Child | None = None
        self.server: Any = None  # fedserver.local.LocalServer
        self.server_restarts = 0
        self.server_port: int | None = None
        self.swarm_port_base = 0
        self._gcs: Any = None
        self._page: Any = None
        self._t0 = time.monotonic()

    # -- the mission, written once for every process -----------------------------------

    def _resolve_mission(self) -> Mission:
        overrides = dict(self.opts.overrides)
        if self.opts.no_safety:
            overrides = {**NO_SAFETY, **overrides}
        if self.opts.n is not None:
            overrides["swarm.n_uavs"] = self.opts.n
        if self.opts.vehicles:
            overrides["swarm.n_uavs"] = len(self.opts.vehicles)
        mission = load_mission(self.opts.mission, overrides)
        if self.opts.model is not None:  # the checkpoint's state kind and network shape
            from companion.core.step import load_policy

            _, mission = load_policy(self.opts.model, mission)
        path = self.out / "mission.yaml"
        text = yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False)
        if path.exists() and path.read_text() != text:
            raise ValueError(
                f"{self.out}: holds a run of another mission or setting (mission.yaml "
                "differs); use a new --out"
            )
        path.write_text(text)
        return mission

    @property
    def mission_path(self) -> Path:
        return self.out / "mission.yaml"

    # -- the run -------------------------------------------------------------------------

    def run(self) -> SwarmResult:
        done = self.state.resume(self.out / "episodes.csv")
        previous = signal.getsignal(signal.SIGINT)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, lambda *_: self.stop_requested.set())
            signal.signal(signal.SIGTERM, lambda *_: self.stop_requested.set())
        try:
            self._start_all()
            from companion.swarm.view import TerminalView

            with TerminalView(self, enabled=self.opts.progress, initial=done) as view:
                for episode in range(done, self.opts.episodes):
                    if self.stop_requested.is_set():
                        break
                    self._fly_episode(episode)
                    if self.stop_requested.is_set():
                        break
                    done = episode + 1
                    view.episode_done(done)
        finally:
            self._stop_all()
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, previous)
            self.state.running = False
        summary = self._write_summary(done)
        self._write_plots()
        return SwarmResult(done, self.out / "episodes.csv", summary, self.stop_requested.is_set())

    # -- processes -----------------------------------------------------------------------

    def _start_all(self) -> None:
        from companion.swarm import children

        self.state.running = True
        (self.out / "logs").mkdir(exist_ok=True)
        if self.opts.learn:
            self.server = children.start_server(self)
        if not self.opts.vehicles:
            self.sim, self.sim_ports = children.start_sim(self)
            self._gcs = children.GroundLink(self.sim_ports.udp_server(0), self.mission)
            urls = [f"tcp:127.0.0.1:{self.sim_ports.tcp(i)}" for i in range(self.n)]
        else:
            from sim_vehicle.ports import free_base

            urls = list(self.opts.vehicles)
            self.swarm_port_base = free_base(1, self.n)
        self.companions = [children.companion(self, i, url) for i, url in enumerate(urls)]
        for child in self.companions:
            child.start()
        if self.opts.page:
            from companion.swarm.serve import PageServer

            self._page = PageServer(self.status, port=self.opts.page_port).start()
            print(f"ground station: {self._page.url}", file=sys.stderr, flush=True)
        if self.server is not None:
            threading.Thread(target=self._watch_server, name="fed-watch", daemon=True).start()

    def _stop_all(self) -> None:
        self.state.running = False  # the server's watcher restarts nothing from here on
        for child in self.companions:
            child.send({"stop": True})
        deadline = time.monotonic() + 30.0
        for child in self.companions:
            if not child.wait(max(0.1, deadline - time.monotonic())):
                child.stop(5.0)
        if self._gcs is not None:
            self._gcs.close()
        if self.sim is not None:
            self.sim.stop(5.0)
        if self.server is not None:
            if self.server.proc.poll() is None:  # its last counts, for the summary
                self.state.poll_server(self.server.url, self._token(1), self.server_restarts)
            self.server.stop()
        if self._page is not None:
            self._page.stop()

    def _watch_server(self) -> None:
        """Poll the server's status for the page; restart it when it has died."""
        from companion.swarm import children

        while self.state.running:
            if self.server is not None and self.server.proc.poll() is not None:
                log.warning("fedserver died (exit %s): restarting", self.server.proc.returncode)
                self.server_restarts += 1
                self.state.server_down(self.server.url, self.server_restarts)
                try:
                    self.server = children.start_server(self, port=self.server_port)
                except RuntimeError as err:
                    log.error("fedserver did not restart: %s", err)
                    time.sleep(1.0)
                    continue
            if self.server is not None:
                self.state.poll_server(self.server.url, self._token(1), self.server_restarts)
            time.sleep(0.5)

    def _token(self, uav: int) -> str:
        return (self.out / "tokens" / f"uav{uav}.token").read_text().strip()

    # -- one episode ---------------------------------------------------------------------

    def _fly_episode(self, episode: int) -> None:
        if self._gcs is not None:
            truth = self._reset_world(episode)
            self.state.new_episode(episode, truth)
        else:
            self.state.new_episode(episode, None)
            if (episode > 0 or self.state.resumed) and not self._operator_ready(episode):
                self.stop_requested.set()
                return
        for child in self.companions:
            self._ensure_alive(child)
            child.send({"episode": episode})
        deadline = time.monotonic() + self._episode_timeout()
        while not self.state.episode_complete():
            if self.stop_requested.is_set():
                return
            for i, child in enumerate(self.companions):
                if not child.alive() and not self.state.reported(i):
                    self.state.died(i, child.restarts + 1)
                    self._ensure_alive(child)
            if time.monotonic() > deadline:
                log.warning("episode %d: timed out; the missing UAVs count as failed", episode)
                self.state.time_out()
                break
            time.sleep(0.05)
        rows = self.state.finish_episode()
        self._append_rows(rows)
        self.state.save_tracks(self.out / "tracks" / f"episode_{episode:04d}.json")

    def _operator_ready(self, episode: int) -> bool:
        """With real vehicles the operator starts each later sortie; False: no operator
        (stdin closed), which ends the run as Ctrl-C would."""
        try:
            input(f"episode {episode + 1}: press Enter when every vehicle is ready ")
        except EOFError:
            return False
        return True

    def _ensure_alive(self, child: Child) -> None:
        if not child.alive():
            if child.proc is not None:
                log.warning("%s died (exit %s): restarting", child.name, child.proc.returncode)
            child.start()

    def _episode_timeout(self) -> float:
        if self.opts.episode_timeout_s is not None:
            return self.opts.episode_timeout_s
        ep = self.mission.episode
        vehicle_s = ep.max_steps * ep.decision_period + 120.0  # + ready, takeoff, hold
        return vehicle_s / max(self.opts.speedup, 1e-3) + 60.0

    def _reset_world(self, episode: int) -> dict[str, Any] | None:
        """Reset the simulated world for ``episode`` (the map by the mission's schedule,
        seeded by the run's seed) and return the new map's ground truth."""
        period = self.mission.world.map_change_period
        map_index = episode // period
        seed = self.opts.seed * 1_000_003 + map_index
        before = self.state.truth_count(self.out / "truth.jsonl")
        self._gcs.reset_world(map_seed=seed)
        return self.state.wait_truth(self.out / "truth.jsonl", before, timeout=10.0)

    # -- results -------------------------------------------------------------------------

    def _append_rows(self, rows: list[dict[str, Any]]) -> None:
        path = self.out / "episodes.csv"
        new = not path.exists()
        with path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
            if new:
                writer.writeheader()
            writer.writerows(rows)

    def _write_summary(self, done: int) -> Path:
        rows = self.state.rows
        last = [r for r in rows if int(r["episode"]) >= done - 20]
        summary = {
            "mission": self.mission.name,
            "uavs": self.n,
            "episodes_asked": self.opts.episodes,
            "episodes_done": done,
            "interrupted": self.stop_requested.is_set(),
            "learn": self.opts.learn,
            "speedup": self.opts.speedup,
            "wall_s": round(time.monotonic() - self._t0, 1),
            "episodes_per_wall_minute": round(
                60.0 * self.state.episodes_this_run / max(time.monotonic() - self._t0, 1e-9), 2
            ),
            "score_avg_last20": _mean([float(r["score"]) for r in last]),
            "success_rate_last20": _mean([float(r["success"]) for r in last]),
            "companion_restarts": sum(c.restarts for c in self.companions),
            "server_restarts": self.server_restarts,
            "server": self.state.server.model_dump() if self.state.server else None,
        }
        path = self.out / "summary.json"
        path.write_text(json.dumps(summary, indent=2))
        return path

    def _write_plots(self) -> None:
        if not self.state.rows:
            return
        try:
            from companion.offline.plots import plot_scores
            from companion.swarm.plots import plot_swarm_map

            plot_scores([("live swarm", self.out / "episodes.csv")], self.out / "scores.png")
            plot_swarm_map(self.mission, self.state, self.out / "map.png")
        except Exception as err:  # the run's results stand without their pictures
            log.warning("plots not drawn: %s", err)

    def status(self) -> SwarmStatus:
        return self.state.status(time.monotonic() - self._t0)


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def run_swarm(opts: SwarmOptions, on_start: Callable[[SwarmRun], None] | None = None) -> int:
    run = SwarmRun(opts)
    if on_start is not None:
        on_start(run)
    result = run.run()
    print(
        f"swarm: {result.episodes_done} of {opts.episodes} episodes in {run.out}"
        f"{' (interrupted; run again to resume)' if result.interrupted else ''}",
        flush=True,
    )
    return 130 if result.interrupted else 0
