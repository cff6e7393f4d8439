"""Helpers for the live-service tests (imported by conftest.py and the tests)."""

from __future__ import annotations

import hashlib
import socket
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fedserver.local import LocalServer
from fedserver.weights import NamedArrays


def small_model(seed: int = 0) -> NamedArrays:
    rng = np.random.default_rng(seed)
    return {
        "actor.weight": rng.normal(size=(6, 4)).astype(np.float32),
        "actor.bias": rng.normal(size=4).astype(np.float32),
        "critic.weight": rng.normal(size=(6, 1)).astype(np.float32),
    }


def nudged(model: NamedArrays, amount: float) -> NamedArrays:
    """A plausible local update: the model moved a little (well inside the norm bound)."""
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


def token(i: int) -> str:
    return f"secret-token-of-uav-{i}"


ServerFactory = Callable[..., LocalServer]


def memory_kib(pid: int, field: str) -> int:
    """``VmRSS`` (resident now) or ``VmHWM`` (peak resident) of a process, KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise KeyError(field)


def reset_peak_memory(pid: int) -> bool:
    """Reset the process's ``VmHWM`` to its current RSS (Linux ``clear_refs`` 5)."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def upload_headers(
    body: bytes,
    *,
    client: str = "uav1",
    tok: str | None = None,
    base: int = 0,
    round_id: int | None = 0,
    key: str = "k1",
    experience: str = "1.0",
    media: str = "application/x-safetensors",
) -> dict[str, str]:
    """The headers of one ``POST /v1/updates`` of ``body``, every field overridable."""
    headers = {
        "Content-Type": media,
        "X-Client-Id": client,
        "X-Base-Version": str(base),
        "X-Experience": experience,
        "Idempotency-Key": key,
        "X-Checksum-Sha256": hashlib.sha256(body).hexdigest(),
    }
    if round_id is not None:
        headers["X-Round"] = str(round_id)
    if tok is not None:
        headers["Authorization"] = f"Bearer {tok}"
    return headers


def partial_upload(url: str, headers: dict[str, str], declared: int, sent: bytes) -> socket.socket:
    """Open a raw connection and send an upload's headers and only ``sent`` of its
    ``declared`` body bytes; the caller holds, closes or reads the socket."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    lines = ["POST /v1/updates HTTP/1.1", f"Host: {host}:{port}"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    lines += [f"Content-Length: {declared}", "", ""]
    sock.sendall("\r\n".join(lines).encode() + sent)
    return sock


def read_answer(sock: socket.socket, timeout: float) -> bytes:
    """Everything the server sends until it closes the connection (or ``timeout``)."""
    sock.settimeout(timeout)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except TimeoutError:
        pass
    return data
