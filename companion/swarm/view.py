"""The swarm run's terminal view, for headless use: a progress bar over the episodes, one
line per UAV (state, mode, distance to the source where the simulator knows it, score) and
one for the server (round, version, accepted / duplicates / rejected). On a terminal the
lines are redrawn in place; in a log (stderr no terminal), no bar: one line per episode
with the mean score, each UAV's state and score, and the server's line.
"""

from __future__ import annotations

import sys
import threading
from types import TracebackType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from companion.swarm.status import SwarmStatus

if TYPE_CHECKING:
    from companion.swarm.run import SwarmRun


def uav_line(u: Any) -> str:
    dist = "-" if u.distance_to_source is None else f"{u.distance_to_source:5.1f} m"
    score = "-" if u.score is None else f"{u.score:7.2f}"
    extra = f"  restarts {u.restarts}" if u.restarts else ""
    mode = u.mode or "-"
    return f"uav{u.id:<3} {u.state:<11} {mode:<12} to source {dist:>8}  score {score}{extra}"


def server_line(status: SwarmStatus, learning: bool = True) -> str:
    """The server's line; ``learning``: the run federates (else there is no server)."""
    s = status.server
    if s is None:
        return "server   (waiting for its status)" if learning else "server   (none: not learning)"
    if not s.up:
        return f"server   DOWN (restarts {s.restarts})"
    # An async server has no round open (its status's round is null): only the version.
    round_part = "" if s.round_id is None else f"round {s.round_id} {s.round_status or ''}  "
    return (
        f"server   {round_part}version {s.version}  "
        f"accepted {s.accepted}  duplicates {s.duplicates}  rejected {s.rejected}"
        + (f"  restarts {s.restarts}" if s.restarts else "")
    )


def episode_line(done: int, status: SwarmStatus, learning: bool = True) -> str:
    """A log's line for an episode: the mean score, each UAV's state and score, the server."""
    last = status.curve[-1] if status.curve else None
    mean = "-" if last is None else f"{last.mean_score:.2f}"
    uavs = ", ".join(
        f"uav{u.id} {u.state} {'-' if u.score is None else f'{u.score:.2f}'}" for u in status.uavs
    )
    return (
        f"episode {done}/{status.episodes}: mean score {mean}; {uavs}; "
        f"{server_line(status, learning)}"
    )


class TerminalView:
    """The bar and the status lines, refreshed twice a second from ``run.status()``."""

    def __init__(self, run: SwarmRun, *, enabled: bool, initial: int = 0) -> None:
        self.run = run
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.initial = initial
        self._stop = threading.Event()
        self._bar: tqdm[Any] | None = None
        self._lines: list[tqdm[Any]] = []
        self._thread: threading.Thread | None = None

    def __enter__(self) -> TerminalView:
        if not self.enabled or not self.tty:
            return self  # in a log, episode_done prints its line: no bar to redraw
        self._bar = tqdm(
            total=self.run.opts.episodes,
            initial=self.initial,
            desc="episodes",
            unit="ep",
            file=sys.stderr,
            dynamic_ncols=True,
        )
        self._lines = [
            tqdm(total=0, position=i + 1, bar_format="{desc}", file=sys.stderr, leave=False)
            for i in range(self.run.n + 1)
        ]
        self._thread = threading.Thread(target=self._refresh, name="view", daemon=True)
        self._thread.start()
        return self

    def _refresh(self) -> None:
        while not self._stop.wait(0.5):
            self._draw()

    def _texts(self) -> list[str]:
        status = self.run.status()
        return [uav_line(u) for u in status.uavs] + [server_line(status, self.run.opts.learn)]

    def _draw(self) -> None:
        for line, text in zip(self._lines, self._texts(), strict=False):
            line.set_description_str(text)

    def episode_done(self, done: int) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(done - self._bar.n)
            return
        print(episode_line(done, self.run.status(), self.run.opts.learn), file=sys.stderr)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        # The status lines go first (leave=False clears them), then the bar stays, and the
        # last status is printed once below it: each row where it was, nothing overwritten.
        final = self._texts() if self._lines else []
        for line in reversed(self._lines):
            line.close()
        if self._bar is not None:
            self._bar.close()
        for text in final:
            print(text, file=sys.stderr)
