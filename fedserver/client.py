"""The client side of federation, for companions and the offline trainer.

``FedClient`` makes blocking calls with timeouts and retries (exponential backoff with full
jitter on connection errors, timeouts, 429 and 5xx, never sooner than a 429's
``Retry-After``; any other 4xx answer is final). An upload is
encoded once and sent over every server URL at once (multipath, Section 5.6), each copy
with the same idempotency key, so the server applies it once however many copies and
retries arrive, before or after a server restart.

``BackgroundClient`` wraps one for a control loop that must never wait on the network:
``submit`` hands over weights and returns at once (a newer submission replaces one not yet
sent), ``latest`` returns a new global model if one has arrived, and a worker thread does
the talking.

Both count the body bytes they send and receive.

Exceptions::

    FedClientError        base
    ├── Rejected          the server refused (4xx): status, code, detail; not retried
    └── Unreachable       every attempt on every path failed (network, timeout, 5xx)
"""

from __future__ import annotations

import json
import logging
import ssl
import threading
import time
import uuid
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import httpx
import numpy as np

from fedserver.codec import checksum
from fedserver.weights import NamedArrays
from fedserver.wire import MEDIA_TYPES, WireFormat, decode_wire, encode_wire

__all__ = [
    "BackgroundClient",
    "FedClient",
    "FedClientError",
    "GlobalModel",
    "Rejected",
    "RetryPolicy",
    "Unreachable",
    "UploadReceipt",
]

log = logging.getLogger("fedserver.client")

_MAX_MODEL_BYTES = 256 * 1024 * 1024

FAST_POLL_S = 0.1
"""How often ``BackgroundClient.wait_for_model`` asks for the global model, seconds."""


class FedClientError(Exception):
    """Base of the client's errors."""


class Rejected(FedClientError):
    """The server answered 4xx: the request is wrong and retrying will not help."""

    def __init__(self, url: str, status: int, code: str, detail: str) -> None:
        super().__init__(f"{url}: {status} {code}: {detail}")
        self.url = url
        self.status = status
        self.code = code
        self.detail = detail


class Unreachable(FedClientError):
    """No path answered usefully after every retry."""


@dataclass(frozen=True)
class RetryPolicy:
    """How hard a call tries before giving up."""

    attempts: int = 5
    """Tries per path, the first included."""
    backoff_s: float = 0.2
    """Sleep before the second try; doubles every try, up to ``max_backoff_s``."""
    max_backoff_s: float = 5.0
    timeout_s: float = 10.0
    """Per request: connect, read and write each."""


@dataclass(frozen=True)
class GlobalModel:
    """A published global model as fetched."""

    version: int
    arrays: NamedArrays
    checksum: str
    """SHA-256 of the body as received (the ETag)."""
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class UploadReceipt:
    """The server's answer to an upload."""

    status: Literal["accepted", "duplicate"]
    round_id: int | None
    version: int
    """The global version after the upload."""
    staleness: int
    key: str
    """The idempotency key the copies carried."""
    paths_ok: int
    """How many paths delivered a copy (accepted or duplicate)."""


class FedClient:
    """Blocking calls to a federation server reachable over one or more URLs (paths)."""

    def __init__(
        self,
        urls: str | Sequence[str],
        client_id: str,
        token: str | None = None,
        *,
        wire: WireFormat = "f32",
        retry: RetryPolicy | None = None,
        verify: bool | str = True,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.urls = [urls] if isinstance(urls, str) else list(urls)
        if not self.urls:
            raise ValueError("FedClient needs at least one server URL")
        if wire not in MEDIA_TYPES:
            raise ValueError(f"unknown wire format {wire!r}; expected one of {list(MEDIA_TYPES)}")
        self.client_id = client_id
        self.wire: WireFormat = wire
        self.retry = retry or RetryPolicy()
        self._rng = rng if rng is not None else np.random.default_rng()
        self._rng_lock = threading.Lock()
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        # A path names a CA bundle (a pinned self-signed certificate, say).
        tls: bool | ssl.SSLContext = (
            ssl.create_default_context(cafile=verify) if isinstance(verify, str) else verify
        )
        self._http = [
            httpx.Client(
                base_url=url.rstrip("/"),
                headers=headers,
                timeout=self.retry.timeout_s,
                verify=tls,
            )
            for url in self.urls
        ]
        self._pool = ThreadPoolExecutor(max_workers=len(self.urls), thread_name_prefix="fedpath")
        self._count_lock = threading.Lock()
        self.bytes_sent = 0
        """Request body bytes sent, every copy and retry counted."""
        self.bytes_received = 0
        """Response body bytes received."""

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        for http in self._http:
            http.close()

    def __enter__(self) -> FedClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- calls ------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        return self._json("GET", "/v1/health")

    def status(self) -> dict[str, Any]:
        """The server's status: version, mode, the open round (selected, uploaded, deadline)."""
        return self._json("GET", "/v1/status")

    def round(self, round_id: int) -> dict[str, Any]:
        return self._json("GET", f"/v1/rounds/{round_id}")

    def fetch_model(
        self, *, version: int | None = None, known: GlobalModel | None = None
    ) -> GlobalModel | None:
        """The current (or a given) global model; None when it is ``known`` already (304)."""
        params: dict[str, Any] = {"format": self.wire}
        if version is not None:
            params["version"] = version
        headers = {"If-None-Match": f'"{known.checksum}"'} if known is not None else {}
        resp = self._first_answer("GET", "/v1/model", params=params, headers=headers)
        if resp.status_code == 304:
            return None
        body = resp.content
        digest = checksum(body)
        declared = resp.headers.get("x-checksum-sha256")
        if declared is not None and declared != digest:
            raise FedClientError(f"model body checksum {digest} differs from {declared}")
        arrays = decode_wire(body, self.wire, max_bytes=_MAX_MODEL_BYTES)
        return GlobalModel(
            version=int(resp.headers["x-model-version"]),
            arrays=arrays,
            checksum=digest,
            metadata=_metadata(body) if self.wire == "f32" else {},
        )

    def upload(
        self,
        arrays: NamedArrays,
        *,
        base_version: int,
        experience: float,
        round_id: int | None = None,
        key: str | None = None,
    ) -> UploadReceipt:
        """Send an update over every path at once; the server counts it once.

        Raises ``Rejected`` when every path that answered refused it, ``Unreachable`` when
        no path answered at all.
        """
        key = key or f"{self.client_id}-{uuid.uuid4().hex}"
        body = encode_wire(arrays, self.wire)
        headers = {
            "Content-Type": MEDIA_TYPES[self.wire],
            "X-Client-Id": self.client_id,
            "X-Base-Version": str(base_version),
            "X-Experience": repr(float(experience)),
            "Idempotency-Key": key,
            "X-Checksum-Sha256": checksum(body),
        }
        if round_id is not None:
            headers["X-Round"] = str(round_id)
        futures = [
            self._pool.submit(
                self._request, i, "POST", "/v1/updates", content=body, headers=headers
            )
            for i in range(len(self._http))
        ]
        answers: list[httpx.Response] = []
        failures: list[Exception] = []
        for fut in futures:
            try:
                answers.append(fut.result())
            except FedClientError as err:
                failures.append(err)
        ok = [r for r in answers if r.status_code in (200, 202)]
        if not ok:
            refused = [r for r in answers if 400 <= r.status_code < 500]
            if refused:
                raise _rejected(refused[0])
            raise Unreachable(f"upload {key}: {'; '.join(str(f) for f in failures)}")
        # An accepted copy wins over duplicates of it that arrived first on other paths.
        best = max(ok, key=lambda r: r.status_code == 202)
        data = best.json()
        return UploadReceipt(
            status="accepted" if any(r.status_code == 202 for r in ok) else "duplicate",
            round_id=data.get("round_id"),
            version=int(data["version"]),
            staleness=int(data["staleness"]),
            key=key,
            paths_ok=len(ok),
        )

    # -- plumbing ---------------------------------------------------------------------

    def _json(self, method: str, path: str) -> dict[str, Any]:
        resp = self._first_answer(method, path)
        data: dict[str, Any] = resp.json()
        return data

    def _first_answer(self, method: str, path: str, **kw: Any) -> httpx.Response:
        """Try the paths in order; the first that answers (not 5xx) gives the result."""
        errors: list[str] = []
        for i in range(len(self._http)):
            try:
                resp = self._request(i, method, path, **kw)
            except FedClientError as err:
                errors.append(str(err))
                continue
            if resp.status_code >= 400:
                raise _rejected(resp)
            return resp
        raise Unreachable("; ".join(errors))

    def _request(self, path_index: int, method: str, path: str, **kw: Any) -> httpx.Response:
        """One path, with retries; returns any answer below 500 except 429."""
        http = self._http[path_index]
        policy = self.retry
        last = "no attempt"
        asked = 0.0  # the server's Retry-After, capped by max_backoff_s
        for attempt in range(policy.attempts):
            if attempt:
                cap = min(policy.max_backoff_s, policy.backoff_s * 2 ** (attempt - 1))
                with self._rng_lock:
                    pause = float(self._rng.uniform(0.0, cap))
                time.sleep(max(pause, asked))
                asked = 0.0
            content = kw.get("content")
            try:
                resp = http.request(method, path, **kw)
            except httpx.TransportError as err:
                last = f"{type(err).__name__}: {err}"
                if content is not None:
                    self._count(sent=len(content))
                continue
            self._count(sent=len(content) if content is not None else 0, received=len(resp.content))
            if resp.status_code == 429 or resp.status_code >= 500:
                last = f"HTTP {resp.status_code}"
                asked = min(policy.max_backoff_s, _retry_after(resp))
                continue
            return resp
        raise Unreachable(f"{http.base_url}{path}: {last} after {policy.attempts} attempts")

    def _count(self, sent: int = 0, received: int = 0) -> None:
        with self._count_lock:
            self.bytes_sent += sent
            self.bytes_received += received


def _retry_after(resp: httpx.Response) -> float:
    """Seconds the answer's ``Retry-After`` asks to wait (0 when absent or a date)."""
    try:
        return max(0.0, float(resp.headers.get("retry-after", "0")))
    except ValueError:
        return 0.0


def _rejected(resp: httpx.Response) -> Rejected:
    try:
        data = resp.json()
        code, detail = str(data.get("error", "")), str(data.get("detail", ""))
    except (json.JSONDecodeError, ValueError):
        code, detail = "", resp.text[:200]
    return Rejected(str(resp.request.url), resp.status_code, code, detail)


def _metadata(body: bytes) -> dict[str, str]:
    """The safetensors ``__metadata__`` header of an f32 body (empty if unreadable)."""
    try:
        n = int.from_bytes(body[:8], "little")
        meta = json.loads(body[8 : 8 + n]).get("__metadata__") or {}
    except (ValueError, AttributeError):
        return {}
    return {str(k): str(v) for k, v in meta.items()}


class BackgroundClient:
    """A ``FedClient`` on a worker thread: nothing here blocks the caller.

    The worker sends the latest submitted update (an older one not yet sent is dropped: a
    newer local model supersedes it) and polls for a new global model every ``poll_s``.
    """

    def __init__(self, client: FedClient, *, poll_s: float = 1.0) -> None:
        self.client = client
        self.poll_s = poll_s
        self._cond = threading.Condition()
        self._pending: tuple[NamedArrays, int, float, int | None] | None = None
        self._newest: GlobalModel | None = None
        self._delivered: GlobalModel | None = None
        self._stop = False
        self._fast_until = 0.0  # polls every FAST_POLL_S until then (``wait_for_model``)
        self.receipts: list[UploadReceipt] = []
        self.errors: list[str] = []
        self.dropped = 0
        """Submissions replaced by a newer one before they were sent."""
        self.skipped = 0
        """Submissions not sent: a synchronous round that did not select this client."""
        self._thread = threading.Thread(target=self._run, name="fedclient", daemon=True)
        self._thread.start()

    def submit(
        self,
        arrays: NamedArrays,
        *,
        base_version: int,
        experience: float,
        round_id: int | None = None,
    ) -> None:
        """Queue an update (a copy of the arrays) and return at once.

        Without ``round_id``, a synchronous server's open round is used if it selected this
        client; otherwise the update is skipped (``skipped``). An async server takes it as is.
        """
        snapshot = {k: np.array(v, copy=True) for k, v in arrays.items()}
        with self._cond:
            if self._pending is not None:
                self.dropped += 1
            self._pending = (snapshot, base_version, experience, round_id)
            self._cond.notify()

    def latest(self) -> GlobalModel | None:
        """A global model newer than the last one returned, or None."""
        with self._cond:
            model = self._newest
            if model is None or (
                self._delivered is not None and model.version <= self._delivered.version
            ):
                return None
            self._delivered = model
            return model

    def wait_for_model(self, newer_than: int, timeout: float) -> GlobalModel | None:
        """Block up to ``timeout`` s for a global model newer than version ``newer_than``
        (polling every ``FAST_POLL_S`` meanwhile, after any queued upload is sent); it, or
        None. ``latest`` will not return it again."""
        deadline = time.monotonic() + timeout
        with self._cond:
            self._fast_until = deadline
            self._cond.notify()
            while self._newest is None or self._newest.version <= newer_than:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop:
                    self._fast_until = 0.0
                    return None
                self._cond.wait(left)
            self._fast_until = 0.0
            self._delivered = self._newest
            return self._newest

    def _send(
        self, arrays: NamedArrays, base: int, experience: float, round_id: int | None
    ) -> None:
        try:
            if round_id is None:
                round_id = self._current_round()
                if round_id == -1:
                    self.skipped += 1
                    return
            receipt = self.client.upload(
                arrays, base_version=base, experience=experience, round_id=round_id
            )
            self.receipts.append(receipt)
        except FedClientError as err:
            self.errors.append(str(err))
            log.warning("upload failed: %s", err)

    def _current_round(self) -> int | None:
        """For a submission without a round: the open sync round if it selected this client
        (-1 if it did not), None for an async server."""
        status = self.client.status()
        rnd = status.get("round")
        if status.get("mode") != "sync" or rnd is None:
            return None
        return int(rnd["round_id"]) if self.client.client_id in rnd["selected"] else -1

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout)
        self.client.close()

    def _run(self) -> None:
        next_poll = 0.0
        while True:
            with self._cond:
                wait = max(0.0, next_poll - time.monotonic())
                if self._pending is None and not self._stop:
                    self._cond.wait(wait)
                if self._stop:
                    return
                job, self._pending = self._pending, None
            if job is not None:
                self._send(*job)
            now = time.monotonic()
            fast = now < self._fast_until
            if fast or now >= next_poll:
                next_poll = now + (FAST_POLL_S if fast else self.poll_s)
                try:
                    fetched = self.client.fetch_model(known=self._newest)
                except FedClientError as err:
                    self.errors.append(str(err))
                    continue
                if fetched is not None:
                    with self._cond:
                        if self._newest is None or fetched.version > self._newest.version:
                            self._newest = fetched
                            self._cond.notify_all()
