"""Run a real ``fedserver serve`` process on loopback: for the offline trainer's
``--federation http``, the benchmarks and the tests.

The process is the same command a ground station runs; this module only starts it, waits
until it listens (its ``--ready-file``), and stops it (``terminate``, or ``kill`` for the
crash tests).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

__all__ = ["LocalServer"]


class LocalServer:
    """A ``python -m fedserver serve`` child process bound to 127.0.0.1."""

    def __init__(
        self,
        state_dir: Path,
        *,
        mission: str = "paper_gas_search",
        init_model: Path | None = None,
        tokens: Path | None = None,
        clients: int | None = None,
        ports: Sequence[int] = (0,),
        overrides: Sequence[str] = (),
        tls: tuple[Path, Path] | None = None,
        log_path: Path | None = None,
        startup_timeout_s: float = 30.0,
        command: Sequence[str] | None = None,
    ) -> None:
        """``command`` runs fedserver (default ``python -m fedserver`` of this interpreter):
        another checkout's, say, to measure it side by side."""
        self.state_dir = state_dir
        self.command = list(command) if command else [sys.executable, "-m", "fedserver"]
        self.args = ["serve", "--mission", mission, "--state-dir", str(state_dir)]
        self.args += ["--host", "127.0.0.1", "--log-level", "warning"]
        for port in ports:
            self.args += ["--port", str(port)]
        if init_model is not None:
            self.args += ["--init-model", str(init_model)]
        if tokens is not None:
            self.args += ["--tokens", str(tokens)]
        if clients is not None:
            self.args += ["--clients", str(clients)]
        if tls is not None:
            self.args += ["--tls-cert", str(tls[0]), "--tls-key", str(tls[1])]
        for pair in overrides:
            self.args += ["--set", pair]
        self.log_path = log_path or state_dir.parent / f"{state_dir.name}.log"
        self.startup_timeout_s = startup_timeout_s
        self.proc: subprocess.Popen[bytes] | None = None
        self.urls: list[str] = []

    def start(self) -> LocalServer:
        """Start the process and wait until it listens; ``RuntimeError`` with its log if not."""
        self.state_dir.parent.mkdir(parents=True, exist_ok=True)
        # The ready file's folder goes once the file is read (they piled up in /tmp).
        with tempfile.TemporaryDirectory(prefix="fedserver-ready-") as folder:
            ready = Path(folder) / "ready.json"
            log = self.log_path.open("ab")
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            self.proc = subprocess.Popen(
                [*self.command, *self.args, "--ready-file", str(ready)],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
            log.close()
            deadline = time.monotonic() + self.startup_timeout_s
            while not ready.exists():
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    tail = self.log_path.read_text(errors="replace")[-2000:]
                    raise RuntimeError(f"fedserver did not start:\n{tail}")
                time.sleep(0.05)
            self.urls = list(json.loads(ready.read_text())["urls"])
        return self

    @property
    def url(self) -> str:
        return self.urls[0]

    @property
    def pid(self) -> int:
        """The server process's id (``start`` first)."""
        if self.proc is None:
            raise RuntimeError("the server was not started")
        return self.proc.pid

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the server to stop (SIGTERM) and wait; SIGKILL if it does not."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def kill(self) -> None:
        """``kill -9``: the crash the ledger must survive."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
