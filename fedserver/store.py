"""What the federation server must not lose: an SQLite ledger and atomically written files.

Layout of a state folder::

    ledger.sqlite        rounds, accepted uploads, published models, settings, counters (WAL)
    models/v000007.safetensors    every published global model, float32, never rewritten
    uploads/<seq>.safetensors     every accepted upload, float32, until the folder is pruned

Order of writes, so that ``kill -9`` at any instant loses nothing that was acknowledged:
an upload's file is written and fsynced before its ledger row commits, and the server
answers only after the commit; a model's file is written before the one transaction that
records it, closes its round and opens the next. A crash between the two leaves an
orphan file that the next run overwrites or ignores, never a row without its file; a
temporary file of a write that never finished (``.*.tmp``) is deleted when the folder is
opened.

Counters (accepted uploads, duplicates, refusals by reason) live in the ledger too: the
accepted count commits with its upload; the others commit on their own (WAL, synchronous
NORMAL: they survive ``kill -9``, and a power cut may lose the last few).
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from fedserver.codec import load_file, save_file
from fedserver.weights import NamedArrays

__all__ = ["ModelRecord", "RoundRecord", "Store", "UploadRecord"]

log = logging.getLogger("fedserver")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS models (
    version INTEGER PRIMARY KEY,
    checksum TEXT NOT NULL,
    created REAL NOT NULL,
    origin TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS rounds (
    round_id INTEGER PRIMARY KEY,
    opened REAL NOT NULL,
    deadline REAL NOT NULL,
    selected TEXT NOT NULL,
    base_version INTEGER NOT NULL,
    status TEXT NOT NULL,
    closed REAL,
    new_version INTEGER,
    note TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS uploads (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    client TEXT NOT NULL,
    round_id INTEGER,
    idem_key TEXT NOT NULL UNIQUE,
    base_version INTEGER NOT NULL,
    experience REAL NOT NULL,
    checksum TEXT NOT NULL,
    received REAL NOT NULL,
    used_in INTEGER
);
"""


@dataclass(frozen=True)
class ModelRecord:
    """One published global model."""

    version: int
    checksum: str
    """SHA-256 of the model's f32 safetensors file."""
    created: float
    origin: str
    """What made it: ``initial``, ``round 4 (3 uploads)``, ``async (3 updates)``."""


@dataclass(frozen=True)
class RoundRecord:
    """One synchronous round as the ledger holds it."""

    round_id: int
    opened: float
    deadline: float
    selected: tuple[str, ...]
    base_version: int
    status: str
    """``open``, ``aggregated`` or ``failed``."""
    closed: float | None
    new_version: int | None
    note: str


@dataclass(frozen=True)
class UploadRecord:
    """One accepted upload (its arrays are in ``uploads/<seq>.safetensors``)."""

    seq: int
    client: str
    round_id: int | None
    idem_key: str
    base_version: int
    experience: float
    checksum: str
    received: float
    used_in: int | None
    """The model version it went into; None while it waits."""


class Store:
    """The ledger and the files of one state folder. Thread-safe (one lock)."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = state_dir
        self.models_dir = state_dir / "models"
        self.uploads_dir = state_dir / "uploads"
        for d in (state_dir, self.models_dir, self.uploads_dir):
            d.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(
            state_dir / "ledger.sqlite", isolation_level=None, check_same_thread=False
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        # Counters that commit on their own: no fsync per refusal (a flood of refusals must
        # not become a flood of disk flushes). Same lock, so never two writers at once.
        self._counts_db = sqlite3.connect(
            state_dir / "ledger.sqlite", isolation_level=None, check_same_thread=False
        )
        self._counts_db.execute("PRAGMA synchronous=NORMAL")
        self._seed_counters()
        self.swept = self._sweep_temporaries()
        """Temporary files of unfinished writes deleted when the folder was opened."""

    def close(self) -> None:
        with self._lock:
            self._counts_db.close()
            self._db.close()

    def _sweep_temporaries(self) -> list[Path]:
        """Delete the ``.NAME.XXXX.tmp`` files ``write_atomic`` leaves when killed mid-write."""
        swept = []
        for folder in (self.state_dir, self.models_dir, self.uploads_dir):
            for path in folder.glob(".*.tmp"):
                path.unlink(missing_ok=True)
                swept.append(path)
        if swept:
            log.info("deleted %d temporary files of unfinished writes", len(swept))
        return swept

    # -- counters ---------------------------------------------------------------------

    def _seed_counters(self) -> None:
        """A ledger from before the counters: accepted = the uploads it holds."""
        with self._lock:
            row = self._db.execute("SELECT value FROM counters WHERE name = 'accepted'").fetchone()
            if row is None:
                self._db.execute(
                    "INSERT INTO counters (name, value) SELECT 'accepted', COUNT(*) FROM uploads"
                )

    def bump(self, name: str, by: int = 1) -> None:
        """Add ``by`` to counter ``name`` (its own commit, synchronous NORMAL)."""
        with self._lock:
            self._counts_db.execute(
                "INSERT INTO counters (name, value) VALUES (?, ?) "
                "ON CONFLICT(name) DO UPDATE SET value = value + excluded.value",
                (name, by),
            )

    def counters(self) -> dict[str, int]:
        """Every counter by name."""
        with self._lock:
            rows = self._db.execute("SELECT name, value FROM counters ORDER BY name").fetchall()
        return {str(n): int(v) for n, v in rows}

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic ledger transaction (BEGIN IMMEDIATE ... COMMIT, ROLLBACK on error)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # -- settings ---------------------------------------------------------------------

    def get_meta(self, key: str) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def set_meta(self, db: sqlite3.Connection, key: str, value: str) -> None:
        db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    # -- models -----------------------------------------------------------------------

    def model_path(self, version: int) -> Path:
        return self.models_dir / f"v{version:06d}.safetensors"

    def write_model_file(
        self, version: int, arrays: NamedArrays, metadata: dict[str, str] | None
    ) -> None:
        """Write a model's file (before ``record_model`` in the same publication)."""
        save_file(self.model_path(version), arrays, metadata=metadata)

    def record_model(
        self, db: sqlite3.Connection, version: int, checksum: str, created: float, origin: str
    ) -> None:
        db.execute(
            "INSERT INTO models (version, checksum, created, origin) VALUES (?, ?, ?, ?)",
            (version, checksum, created, origin),
        )

    def models(self) -> list[ModelRecord]:
        with self._lock:
            rows = self._db.execute(
                "SELECT version, checksum, created, origin FROM models ORDER BY version"
            ).fetchall()
        return [ModelRecord(int(v), str(c), float(t), str(o)) for v, c, t, o in rows]

    def load_model(self, version: int) -> NamedArrays:
        return load_file(self.model_path(version))

    # -- rounds -----------------------------------------------------------------------

    def open_round(
        self,
        db: sqlite3.Connection,
        round_id: int,
        opened: float,
        deadline: float,
        selected: Sequence[str],
        base_version: int,
    ) -> None:
        db.execute(
            "INSERT INTO rounds (round_id, opened, deadline, selected, base_version, status) "
            "VALUES (?, ?, ?, ?, ?, 'open')",
            (round_id, opened, deadline, json.dumps(list(selected)), base_version),
        )

    def close_round(
        self,
        db: sqlite3.Connection,
        round_id: int,
        status: str,
        closed: float,
        new_version: int | None,
        note: str,
    ) -> None:
        db.execute(
            "UPDATE rounds SET status = ?, closed = ?, new_version = ?, note = ? "
            "WHERE round_id = ?",
            (status, closed, new_version, note, round_id),
        )

    def rounds(self, since: int = 0) -> list[RoundRecord]:
        with self._lock:
            rows = self._db.execute(
                "SELECT round_id, opened, deadline, selected, base_version, status, closed, "
                "new_version, note FROM rounds WHERE round_id >= ? ORDER BY round_id",
                (since,),
            ).fetchall()
        return [
            RoundRecord(
                round_id=int(r[0]),
                opened=float(r[1]),
                deadline=float(r[2]),
                selected=tuple(json.loads(r[3])),
                base_version=int(r[4]),
                status=str(r[5]),
                closed=None if r[6] is None else float(r[6]),
                new_version=None if r[7] is None else int(r[7]),
                note=str(r[8]),
            )
            for r in rows
        ]

    def round(self, round_id: int) -> RoundRecord | None:
        found = [r for r in self.rounds(round_id) if r.round_id == round_id]
        return found[0] if found else None

    # -- uploads ----------------------------------------------------------------------

    def next_upload_seq(self) -> int:
        with self._lock:
            row = self._db.execute("SELECT COALESCE(MAX(seq), 0) FROM uploads").fetchone()
        return int(row[0]) + 1

    def upload_path(self, seq: int) -> Path:
        return self.uploads_dir / f"{seq:08d}.safetensors"

    def add_upload(self, rec: UploadRecord, arrays: NamedArrays) -> None:
        """Persist an accepted upload: its file first, then its ledger row and the accepted
        counter (one commit)."""
        with self._lock:
            save_file(self.upload_path(rec.seq), arrays)
            with self.transaction() as db:
                db.execute(
                    "INSERT INTO uploads (seq, client, round_id, idem_key, base_version, "
                    "experience, checksum, received) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        rec.seq,
                        rec.client,
                        rec.round_id,
                        rec.idem_key,
                        rec.base_version,
                        rec.experience,
                        rec.checksum,
                        rec.received,
                    ),
                )
                db.execute("UPDATE counters SET value = value + 1 WHERE name = 'accepted'")

    def mark_used(self, db: sqlite3.Connection, seqs: Sequence[int], version: int) -> None:
        db.executemany("UPDATE uploads SET used_in = ? WHERE seq = ?", [(version, s) for s in seqs])

    def uploads(self, *, round_id: int | None = None, pending: bool = False) -> list[UploadRecord]:
        """Accepted uploads, oldest first: all, of one round, or (``pending``) not yet used."""
        where = ""
        args: tuple[object, ...] = ()
        if round_id is not None:
            where = "WHERE round_id = ?"
            args = (round_id,)
        elif pending:
            where = "WHERE used_in IS NULL"
        return self._select_uploads(where, args)

    def find_key(self, idem_key: str) -> UploadRecord | None:
        """The accepted upload with this idempotency key, if any."""
        found = self._select_uploads("WHERE idem_key = ?", (idem_key,))
        return found[0] if found else None

    def _select_uploads(self, where: str, args: tuple[object, ...]) -> list[UploadRecord]:
        query = (
            "SELECT seq, client, round_id, idem_key, base_version, experience, checksum, "
            f"received, used_in FROM uploads {where} ORDER BY seq"
        )
        with self._lock:
            rows = self._db.execute(query, args).fetchall()
        return [
            UploadRecord(
                seq=int(r[0]),
                client=str(r[1]),
                round_id=None if r[2] is None else int(r[2]),
                idem_key=str(r[3]),
                base_version=int(r[4]),
                experience=float(r[5]),
                checksum=str(r[6]),
                received=float(r[7]),
                used_in=None if r[8] is None else int(r[8]),
            )
            for r in rows
        ]

    def discard_upload_files(self, seqs: Sequence[int]) -> None:
        """Delete the files of uploads a published model (or a failed round) has settled.

        Their ledger rows stay: the idempotency keys still answer retries as duplicates.
        """
        for seq in seqs:
            self.upload_path(seq).unlink(missing_ok=True)

    def discard_model_file(self, version: int) -> None:
        """Delete an old model's file (``keep_models``); its ledger row stays as history."""
        self.model_path(version).unlink(missing_ok=True)

    def load_upload(self, seq: int) -> NamedArrays:
        return load_file(self.upload_path(seq))
