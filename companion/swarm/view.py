"""The swarm run's terminal view, for headless use: a progress bar over the episodes, one
line per UAV (state, mode, distance to the source where the simulator knows it, score) and
one for the server (round, version, accepted / duplicates / rejected). On a terminal the
lines are redrawn in place; in a log, one summary line per episode.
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


def server_line(status: SwarmStatus) -> str:
    s = status.server
    if s is None:
        return "server   (none: not learning)"
    if not s.up:
        return f"server   DOWN (restarts {s.restarts})"
    return (
        f"server   round {s.round_id} {s.round_status or ''}  version {s.version}  "
        f"accepted {s.accepted}  duplicates {s.duplicates}  rejected {s.rejected}"
        + (f"  restarts {s.restarts}" if s.restarts else "")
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
        if not self.enabled:
            return self
        self._bar = tqdm(
            total=self.run.opts.episodes,
            initial=self.initial,
            desc="episodes",
            unit="ep",
            file=sys.stderr,
            dynamic_ncols=True,
        )
        if self.tty:
            self._lines = [
                tqdm(total=0, position=i + 1, bar_format="{desc}", file=sys.stderr)
                for i in range(self.run.n + 1)
            ]
            self._thread = threading.Thread(target=self._refresh, name="view", daemon=True)
            self._thread.start()
        return self

    def _refresh(self) -> None:
        while not self._stop.wait(0.5):
            self._draw()

    def _draw(self) -> None:
        status = self.run.status()
        texts = [uav_line(u) for u in status.uavs] + [server_line(status)]
        for line, text in zip(self._lines, texts, strict=False):
            line.set_description_str(text)

    def episode_done(self, done: int) -> None:
        if self._bar is None:
            return
        self._bar.update(done - self._bar.n)
        if not self.tty:
            status = self.run.status()
            last = status.curve[-1] if status.curve else None
            mean = "-" if last is None else f"{last.mean_score:.2f}"
            self._bar.write(
                f"episode {done}/{status.episodes}: mean score {mean}; {server_line(status)}",
                file=sys.stderr,
            )

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._lines:
            self._draw()
        for line in self._lines:
            line.close()
        if self._bar is not None:
            self._bar.close()
