"""The ground-station page's web server: uvicorn in a background thread of the swarm run,
on loopback (127.0.0.1) by default."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

from companion.swarm.status import SwarmStatus


class PageServer:
    """``companion.swarm.page.create_page_app`` served from a thread; ``url`` once started."""

    def __init__(
        self, status: Callable[[], SwarmStatus], *, host: str = "127.0.0.1", port: int = 0
    ) -> None:
        self.status = status
        self.host = host
        self.port = port
        self._server: object | None = None
        self._thread: threading.Thread | None = None

    def start(self, timeout: float = 10.0) -> PageServer:
        import uvicorn

        from companion.swarm.page import create_page_app

        sock = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, self.port))
        sock.listen(64)
        self.port = int(sock.getsockname()[1])
        config = uvicorn.Config(
            create_page_app(self.status), log_level="warning", timeout_graceful_shutdown=1
        )
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [sock]}, name="page", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        return self

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def stop(self) -> None:
        server = self._server
        if server is not None:
            server.should_exit = True  # type: ignore[attr-defined]
        if self._thread is not None:
            self._thread.join(5.0)
