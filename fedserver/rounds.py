"""The round coordinator: which uploads count, when a round closes, what gets published.

No sockets here; the HTTP app (``fedserver.app``) calls it, and it persists through a
``Store``, so every transition survives ``kill -9``. Time is passed in (wall-clock epoch
seconds), so deadlines survive a restart and tests can drive the clock.

Synchronous mode (the paper, Section 4.2): round r selects ``participants(ratio, n)`` of
the registered UAVs by a draw seeded from ``(selection_seed, r)``; it closes when every
selected UAV has uploaded, or at its deadline: with at least ``quorum`` uploads it
aggregates them with the mission's strategy and publishes version v+1; with fewer it
closes as ``failed`` and the global model stays. Then round r+1 opens.

Asynchronous (buffered) mode: any registered UAV uploads whenever it has an update; every
``async_buffer`` accepted updates the server aggregates their deltas from their own base
models, each weighted by its experience times ``(1 + s)^-staleness_exponent`` where s is how
many versions its base lags the model it is applied to, and publishes the next version.

Every upload is checked before it counts (``validate``): an experience weight that is
finite, positive and at most ``max_experience``, tensor names, shapes and dtypes as the
global model, finite values, a known base version, and
``||update - base|| <= max_update_ratio * ||base||``. The same update sent twice, or over
two paths, is applied once: by its idempotency key, and in a sync round by its client.

A sync round's accepted uploads are copied into one ``UpdateStack`` (a row per selected
client, in registration order) as they arrive, so closing the round is one pass of the
strategy over one matrix. Counters (accepted, duplicates, refusals by reason) are kept in
the ledger and survive restarts.
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from fedserver.channel import participants
from fedserver.codec import checksum, encode
from fedserver.errors import (
    ConflictingUpload,
    NotSelected,
    OutOfRange,
    StaleUpdate,
    TooStale,
    UnknownBaseVersion,
    UpdateOutOfBounds,
    refusal_code,
)
from fedserver.store import RoundRecord, Store, UploadRecord
from fedserver.strategy import Update, UpdateStack, aggregate
from fedserver.weights import Layout, NamedArrays, check_compatible
from missions.schema import Federation

__all__ = ["Coordinator", "Decision", "Upload", "select_clients"]

log = logging.getLogger("fedserver")

_CACHED_MODELS = 8


@dataclass(frozen=True)
class Upload:
    """One update as a client sent it, decoded to arrays."""

    client: str
    arrays: NamedArrays
    base_version: int
    experience: float
    """Experience weight (environment steps trained on since the base), finite, > 0 and at
    most ``max_experience``."""
    key: str
    """Idempotency key: the same for every copy and retry of this update."""
    checksum: str
    """SHA-256 of the body as sent."""
    round_id: int | None = None
    """The synchronous round it is for; ignored in async mode."""


@dataclass(frozen=True)
class Decision:
    """What became of an upload that was not rejected."""

    status: Literal["accepted", "duplicate"]
    round_id: int | None
    version: int
    """The global version after the upload (higher when it closed a round)."""
    staleness: int
    """Versions the upload's base lags the current model."""


def select_clients(clients: Sequence[str], ratio: float, seed: int, round_id: int) -> list[str]:
    """The clients round ``round_id`` selects, in registration order; reproducible."""
    k = participants(ratio, len(clients))
    rng = np.random.default_rng([seed, round_id])
    chosen = np.sort(rng.choice(len(clients), size=k, replace=False))
    return [clients[int(i)] for i in chosen]


def _l2(arrays: NamedArrays) -> float:
    return math.sqrt(sum(float(np.square(a, dtype=np.float64).sum()) for a in arrays.values()))


def _l2_distance(a: NamedArrays, b: NamedArrays) -> float:
    """||a - b|| over all tensors, one tensor's float64 difference in memory at a time."""
    total = 0.0
    for name, ref in b.items():
        diff = a[name].astype(np.float64) - ref
        total += float(np.square(diff, dtype=np.float64).sum())
    return math.sqrt(total)


class Coordinator:
    """Rounds, uploads and models of one federation, backed by a ``Store``. Thread-safe."""

    def __init__(
        self,
        cfg: Federation,
        clients: Sequence[str],
        store: Store,
        *,
        now: float,
        initial_model: NamedArrays | None = None,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if not clients:
            raise ValueError("the federation needs at least one registered client")
        if len(set(clients)) != len(clients):
            raise ValueError("client ids must be unique")
        self.cfg = cfg
        self.settings = cfg.server
        self.clients = list(clients)
        self._index = {c: i for i, c in enumerate(self.clients)}
        self.store = store
        self._lock = threading.RLock()
        self._cache: OrderedDict[int, NamedArrays] = OrderedDict()
        self._norms: dict[int, float] = {}
        self._counts = store.counters()
        models = store.models()
        if not models:
            if initial_model is None:
                raise ValueError(
                    f"{store.state_dir}: no published model yet; give an initial model"
                )
            meta = dict(metadata or {})
            self._publish_initial(initial_model, meta, now)
            models = store.models()
        elif initial_model is not None:
            log.info(
                "state folder already holds version %d; initial model ignored", models[-1].version
            )
        self.metadata: dict[str, str] = dict(json.loads(store.get_meta("metadata") or "{}"))
        self.version = models[-1].version
        # A pruned version (keep_models) keeps its ledger row but is no longer served.
        self.model_checksums = {
            m.version: m.checksum for m in models if self.store.model_path(m.version).exists()
        }
        self.global_model = self.model(self.version)
        self.layout = Layout.of(self.global_model)
        """Names, shapes and dtypes every upload must have (every version has the same)."""
        self._keys: dict[str, UploadRecord] = {u.idem_key: u for u in store.uploads()}
        self._round: RoundRecord | None = None
        self._stack: UpdateStack | None = None
        self._round_uploads: list[UploadRecord] = []
        self._pending: list[UploadRecord] = []
        if self.settings.mode == "sync":
            self._restore_round(now)
        else:
            self._pending = store.uploads(pending=True)
            self._maybe_aggregate_async(now)

    # -- counters ---------------------------------------------------------------------

    @property
    def accepted(self) -> int:
        """Uploads accepted, over the state folder's life."""
        with self._lock:
            return self._counts.get("accepted", 0)

    @property
    def duplicates(self) -> int:
        """Copies and retries answered as duplicates."""
        with self._lock:
            return self._counts.get("duplicates", 0)

    @property
    def refusals(self) -> dict[str, int]:
        """Refused requests by reason (an ``errors.REFUSALS`` code, or
        ``client_disconnected``)."""
        with self._lock:
            return {
                k.removeprefix("refused."): v
                for k, v in sorted(self._counts.items())
                if k.startswith("refused.")
            }

    @property
    def rejected(self) -> int:
        """Refused requests in all."""
        return sum(self.refusals.values())

    def count_refusal(self, code: str) -> None:
        """Count one refused request (persisted)."""
        self._bump(f"refused.{code}")

    def _bump(self, name: str) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + 1
            self.store.bump(name)

    # -- models -----------------------------------------------------------------------

    def model(self, version: int) -> NamedArrays:
        """A published model (``UnknownBaseVersion`` if there is none with that number)."""
        with self._lock:
            if version in self._cache:
                self._cache.move_to_end(version)
                return self._cache[version]
            if version not in self.model_checksums:
                raise UnknownBaseVersion(f"version {version} was never published")
            arrays = self.store.load_model(version)
            self._cache[version] = arrays
            while len(self._cache) > _CACHED_MODELS:
                self._cache.popitem(last=False)
            return arrays

    def _publish_initial(self, arrays: NamedArrays, meta: dict[str, str], now: float) -> None:
        self.store.write_model_file(0, arrays, {**meta, "version": "0"})
        digest = checksum(self.store.model_path(0).read_bytes())
        with self.store.transaction() as db:
            self.store.set_meta(db, "metadata", json.dumps(meta, sort_keys=True))
            self.store.record_model(db, 0, digest, now, "initial")

    def _write_model(self, version: int, arrays: NamedArrays) -> str:
        self.store.write_model_file(version, arrays, {**self.metadata, "version": str(version)})
        return checksum(self.store.model_path(version).read_bytes())

    def _adopt(self, version: int, arrays: NamedArrays, digest: str) -> None:
        self.version = version
        self.global_model = arrays
        self.model_checksums[version] = digest
        self._cache[version] = arrays
        while len(self._cache) > _CACHED_MODELS:
            self._cache.popitem(last=False)
        keep = self.settings.keep_models
        if keep is not None:
            for old in [v for v in self.model_checksums if v <= version - keep]:
                del self.model_checksums[old]
                self._cache.pop(old, None)
                self.store.discard_model_file(old)

    # -- checks -----------------------------------------------------------------------

    def validate(self, upload: Upload) -> int:
        """Check an upload as the module docstring says; return its staleness.

        Raises ``OutOfRange`` (experience weight), ``UnknownBaseVersion``, ``StaleUpdate``
        (too stale), ``IncompatibleUpdate`` or ``UpdateOutOfBounds``.
        """
        who = f"client {upload.client}"
        most = self.settings.max_experience
        if not (math.isfinite(upload.experience) and 0 < upload.experience <= most):
            raise OutOfRange(
                f"{who}: experience weight {upload.experience!r} must be finite, > 0 and "
                f"at most {most:g} (federation.server.max_experience)"
            )
        with self._lock:
            current = self.version
            known = upload.base_version in self.model_checksums
        if not known:
            raise UnknownBaseVersion(
                f"{who}: base version {upload.base_version} was never published "
                f"(the current version is {current})"
            )
        staleness = current - upload.base_version
        limit = self.settings.max_staleness
        if limit is not None and staleness > limit:
            raise TooStale(
                f"{who}: base version {upload.base_version} is {staleness} versions behind "
                f"{current}; at most {limit} are accepted"
            )
        base = self.model(upload.base_version)
        try:
            check_compatible(base, upload.arrays)
        except ValueError as err:
            raise type(err)(f"{who}: {err}") from err
        delta = _l2_distance(upload.arrays, base)
        bound = self.settings.max_update_ratio * max(self._norm(upload.base_version, base), 1e-12)
        if delta > bound:
            raise UpdateOutOfBounds(
                f"{who}: update norm {delta:.4g} exceeds {self.settings.max_update_ratio:g} x "
                f"the base model's norm ({bound:.4g})"
            )
        return staleness

    def _norm(self, version: int, model: NamedArrays) -> float:
        with self._lock:
            norm = self._norms.get(version)
        if norm is None:
            norm = _l2(model)
            with self._lock:
                self._norms[version] = norm
        return norm

    # -- uploads ----------------------------------------------------------------------

    def offer(self, upload: Upload, now: float) -> Decision:
        """Validate, deduplicate and accept one upload; close the round if it completes it.

        Raises the ``validate`` errors, ``ConflictingUpload`` for a key another client
        used, ``StaleUpdate`` for a closed or future round and ``NotSelected``; each refusal
        is counted by its reason.
        """
        try:
            with self._lock:
                seen = self._duplicate_of(upload)
                if seen is not None:
                    return seen
                if self.settings.mode == "sync":
                    self._check_round(upload)
            staleness = self.validate(upload)
            with self._lock:
                # The round may have moved on while the arrays were checked.
                seen = self._duplicate_of(upload)
                if seen is not None:
                    return seen
                if self.settings.mode == "sync":
                    self._check_round(upload)
                    if upload.client in self._inbox_clients():
                        self._bump("duplicates")
                        return Decision("duplicate", upload.round_id, self.version, staleness)
                rec = UploadRecord(
                    seq=self.store.next_upload_seq(),
                    client=upload.client,
                    round_id=upload.round_id if self.settings.mode == "sync" else None,
                    idem_key=upload.key,
                    base_version=upload.base_version,
                    experience=float(upload.experience),
                    checksum=upload.checksum,
                    received=now,
                    used_in=None,
                )
                self.store.add_upload(rec, upload.arrays)  # counts it, in the same commit
                self._keys[rec.idem_key] = rec
                self._counts["accepted"] = self._counts.get("accepted", 0) + 1
                round_id = rec.round_id
                if self.settings.mode == "sync":
                    self._take(rec, upload.arrays)
                    self._maybe_close(now)
                else:
                    self._pending.append(rec)
                    self._maybe_aggregate_async(now)
                return Decision("accepted", round_id, self.version, staleness)
        except ValueError as err:
            self.count_refusal(refusal_code(err))
            raise

    def _duplicate_of(self, upload: Upload) -> Decision | None:
        rec = self._keys.get(upload.key)
        if rec is None:
            return None
        if rec.client != upload.client:
            raise ConflictingUpload(
                f"client {upload.client}: idempotency key {upload.key!r} was already used by "
                f"client {rec.client}"
            )
        self._bump("duplicates")
        return Decision("duplicate", rec.round_id, self.version, self.version - rec.base_version)

    def _check_round(self, upload: Upload) -> None:
        rnd = self._round
        assert rnd is not None  # sync mode always has an open round
        who = f"client {upload.client}"
        if upload.round_id is None:
            raise StaleUpdate(f"{who}: the upload names no round; round {rnd.round_id} is open")
        if upload.round_id < rnd.round_id:
            past = self.store.round(upload.round_id)
            how = f" ({past.status})" if past is not None else ""
            raise StaleUpdate(
                f"{who}: round {upload.round_id} is closed{how}; round {rnd.round_id} is open"
            )
        if upload.round_id > rnd.round_id:
            raise StaleUpdate(
                f"{who}: round {upload.round_id} has not opened; round {rnd.round_id} is open"
            )
        if upload.client not in rnd.selected:
            raise NotSelected(f"{who}: not selected for round {rnd.round_id}")

    # -- synchronous rounds -----------------------------------------------------------

    def _inbox_clients(self) -> set[str]:
        return {u.client for u in self._round_uploads}

    def _take(self, rec: UploadRecord, arrays: NamedArrays) -> None:
        assert self._stack is not None and self._round is not None
        self._stack.put(self._round.selected.index(rec.client), arrays, rec.experience)
        self._round_uploads.append(rec)

    def _restore_round(self, now: float) -> None:
        rounds = self.store.rounds()
        open_rounds = [r for r in rounds if r.status == "open"]
        if open_rounds:
            rnd = open_rounds[-1]
            self._enter_round(rnd)
            for rec in self.store.uploads(round_id=rnd.round_id):
                self._take(rec, self.store.load_upload(rec.seq))
            self._maybe_close(now)
        else:
            self._open_round(rounds[-1].round_id + 1 if rounds else 0, now)

    def _open_round(self, round_id: int, now: float) -> None:
        opening = self._next_round(round_id, now, self.version)
        with self.store.transaction() as db:
            self._record_round(db, opening)
        self._enter_round(opening)

    def _next_round(self, round_id: int, now: float, base_version: int) -> RoundRecord:
        """The record of a round about to open (nothing written yet)."""
        selected = select_clients(
            self.clients, self.cfg.participation_ratio, self.settings.selection_seed, round_id
        )
        deadline = now + self.settings.round_deadline_s
        return RoundRecord(
            round_id, now, deadline, tuple(selected), base_version, "open", None, None, ""
        )

    def _record_round(self, db: sqlite3.Connection, rnd: RoundRecord) -> None:
        self.store.open_round(
            db, rnd.round_id, rnd.opened, rnd.deadline, rnd.selected, rnd.base_version
        )

    def _enter_round(self, rnd: RoundRecord) -> None:
        self._round = rnd
        if self._stack is None or self._stack.capacity < len(rnd.selected):
            self._stack = UpdateStack(self.layout, len(rnd.selected))
        self._stack.clear()  # the rows are reused round after round
        self._round_uploads = []

    def _deadline(self) -> float:
        """When the open round closes if not every selected UAV has uploaded by then: its
        ledger deadline (``round_deadline_s`` after it opened), or with ``round_deadline_from:
        first_upload`` and an upload in, ``round_deadline_s`` after the first (restored with
        the uploads after a restart, so the same)."""
        assert self._round is not None
        if self.settings.round_deadline_from == "first_upload" and self._round_uploads:
            first = min(u.received for u in self._round_uploads)
            return max(self._round.deadline, first + self.settings.round_deadline_s)
        return self._round.deadline

    def tick(self, now: float) -> None:
        """Close a round whose deadline has passed (the app calls this a few times a second)."""
        with self._lock:
            if self.settings.mode == "sync":
                self._maybe_close(now)

    def _maybe_close(self, now: float) -> None:
        rnd, uploads = self._round, self._stack
        assert rnd is not None and uploads is not None
        complete = set(rnd.selected) <= self._inbox_clients()
        if not complete and now < self._deadline():
            return
        n = len(self._round_uploads)
        used = [u.seq for u in self._round_uploads]
        nxt = rnd.round_id + 1
        if n >= self.settings.quorum:
            new = aggregate(
                self.cfg.strategy,
                uploads.stacked(),
                trim_ratio=self.cfg.trim_ratio,
                byzantine=self.cfg.krum_byzantine,
                base=self.global_model,
            )
            version = self.version + 1
            digest = self._write_model(version, new)
            how = "all selected" if complete else "deadline with quorum"
            note = f"{n} of {len(rnd.selected)} uploads ({how})"
            opening = self._next_round(nxt, now, version)
            with self.store.transaction() as db:
                self.store.record_model(db, version, digest, now, f"round {rnd.round_id}: {note}")
                self.store.mark_used(db, used, version)
                self.store.close_round(db, rnd.round_id, "aggregated", now, version, note)
                self._record_round(db, opening)
            # Memory follows the ledger only once the ledger has committed.
            self._adopt(version, new, digest)
            log.info("round %d aggregated: %s -> version %d", rnd.round_id, note, version)
        else:
            note = (
                f"deadline passed with {n} of {len(rnd.selected)} uploads "
                f"(quorum {self.settings.quorum}); no new model"
            )
            opening = self._next_round(nxt, now, self.version)
            with self.store.transaction() as db:
                self.store.close_round(db, rnd.round_id, "failed", now, None, note)
                self._record_round(db, opening)
            log.warning("round %d failed: %s", rnd.round_id, note)
        self._enter_round(opening)
        self.store.discard_upload_files(used)

    # -- asynchronous mode ------------------------------------------------------------

    def _maybe_aggregate_async(self, now: float) -> None:
        k = self.settings.async_buffer
        while len(self._pending) >= k:
            batch, self._pending = self._pending[:k], self._pending[k:]
            current = self.global_model
            deltas: list[Update] = []
            for rec in batch:
                arrays = self.store.load_upload(rec.seq)
                base = self.model(rec.base_version)
                staleness = self.version - rec.base_version
                discount = (1.0 + staleness) ** -self.settings.staleness_exponent
                delta = {
                    name: (arrays[name].astype(np.float64) - base[name]).astype(arrays[name].dtype)
                    for name in current
                }
                deltas.append((delta, rec.experience * discount))
            step = aggregate(
                self.cfg.strategy,
                deltas,
                trim_ratio=self.cfg.trim_ratio,
                byzantine=self.cfg.krum_byzantine,
            )
            new = {
                name: (current[name] + step[name]).astype(current[name].dtype) for name in current
            }
            version = self.version + 1
            digest = self._write_model(version, new)
            lags = [self.version - r.base_version for r in batch]
            note = f"async: {len(batch)} updates, staleness {lags}"
            with self.store.transaction() as db:
                self.store.record_model(db, version, digest, now, note)
                self.store.mark_used(db, [r.seq for r in batch], version)
            self._adopt(version, new, digest)
            self.store.discard_upload_files([r.seq for r in batch])
            log.info("%s -> version %d", note, version)

    # -- status -----------------------------------------------------------------------

    def status(self, now: float) -> dict[str, Any]:
        """Server and round status (the ``GET /v1/status`` body)."""
        with self._lock:
            out: dict[str, Any] = {
                "mode": self.settings.mode,
                "strategy": self.cfg.strategy,
                "version": self.version,
                "checksum": self.model_checksums[self.version],
                "clients": list(self.clients),
                "accepted": self.accepted,
                "duplicates": self.duplicates,
                "rejected": self.rejected,
                "refused": self.refusals,
                "round": None,
                "pending": len(self._pending),
            }
            if self._round is not None:
                rnd, deadline = self._round, self._deadline()
                out["round"] = {
                    "round_id": rnd.round_id,
                    "status": rnd.status,
                    "base_version": rnd.base_version,
                    "selected": list(rnd.selected),
                    "uploaded": sorted(self._inbox_clients(), key=self._index.__getitem__),
                    "opened": rnd.opened,
                    "deadline": deadline,
                    "deadline_in_s": max(0.0, deadline - now),
                    "quorum": self.settings.quorum,
                }
            return out

    def round_info(self, round_id: int) -> RoundRecord | None:
        """A round's ledger record (open or closed), or None if it never opened."""
        with self._lock:
            if self._round is not None and round_id == self._round.round_id:
                return self._round
        return self.store.round(round_id)

    def encoded_size(self) -> int:
        """Bytes of the current model as f32 safetensors."""
        return len(encode(self.global_model))
