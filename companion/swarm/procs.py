"""The swarm's processes: each companion, the simulator and the federation server is its own
child process, as on separate computers; this module starts, watches, talks to and stops
them.

A ``Child`` owns one process: its stderr (and stdout, unless it speaks JSON lines there)
goes to a log file in the run folder; with ``lines``, each JSON line it prints on stdout is
handed to a callback from a reader thread, and ``send`` writes one JSON line to its stdin.
A child that dies is seen by ``poll`` and can be ``start``-ed again with the same command.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

log = logging.getLogger("companion.swarm")

LineHandler = Callable[[str, dict[str, Any]], None]


class Child:
    """One child process of the swarm, restartable."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        log_path: Path,
        *,
        lines: LineHandler | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        self.lines = lines
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc: subprocess.Popen[str] | None = None
        self.starts = 0
        self._send_lock = threading.Lock()
        self._reader: threading.Thread | None = None

    @property
    def restarts(self) -> int:
        return max(0, self.starts - 1)

    def start(self) -> Child:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("a") as logf:
            logf.write(f"--- start {self.starts + 1}: {' '.join(self.argv)}\n")
            logf.flush()
            self.proc = subprocess.Popen(
                self.argv,
                stdin=subprocess.PIPE if self.lines is not None else subprocess.DEVNULL,
                stdout=subprocess.PIPE if self.lines is not None else logf,
                stderr=logf,
                text=True,
                bufsize=1,
                env=self.env,
                start_new_session=True,  # a terminal's Ctrl-C reaches the orchestrator only
            )
        self.starts += 1
        if self.lines is not None:
            assert self.proc.stdout is not None
            self._reader = threading.Thread(
                target=self._read, args=(self.proc.stdout,), name=f"{self.name}-out", daemon=True
            )
            self._reader.start()
        return self

    def _read(self, stream: IO[str]) -> None:
        assert self.lines is not None
        with self.log_path.open("a") as logf:
            for line in stream:
                text = line.strip()
                if not text:
                    continue
                try:
                    record = json.loads(text)
                except json.JSONDecodeError:
                    logf.write(text + "\n")
                    continue
                if not isinstance(record, dict):
                    continue
                if record.get("event") not in ("decision",):  # the log keeps the rest
                    logf.write(text + "\n")
                    logf.flush()
                try:
                    self.lines(self.name, record)
                except Exception:  # a bad line never kills the reader
                    log.exception("%s: line not taken: %s", self.name, text[:200])

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def send(self, record: dict[str, Any]) -> bool:
        """One JSON line to the child's stdin; False when it cannot take it (gone)."""
        proc = self.proc
        if proc is None or proc.stdin is None or proc.poll() is not None:
            return False
        with self._send_lock:
            try:
                proc.stdin.write(json.dumps(record) + "\n")
                proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                return False
        return True

    def signal(self, sig: int) -> None:
        if self.alive():
            assert self.proc is not None
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, sig)

    def wait(self, timeout: float) -> bool:
        """True when the process has ended within ``timeout`` wall seconds."""
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return False
        if self._reader is not None:
            self._reader.join(2.0)
        return True

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout``."""
        if not self.alive():
            self.wait(0.1)
            return
        self.signal(signal.SIGTERM)
        if not self.wait(timeout):
            self.signal(signal.SIGKILL)
            self.wait(5.0)
        if self.proc is not None and self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
