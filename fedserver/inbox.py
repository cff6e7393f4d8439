"""The uploads of one federation round, with duplicates removed.

A client may send the same update several times: over several paths at once (Section
5.6's duplicate sending) or again after a timeout. The inbox keeps the first copy that
arrives from each client and counts the others. The simulated channel collects uploads
through it (the live server keeps its round's uploads in a ``strategy.UpdateStack``).
"""

from __future__ import annotations

import math

from fedserver.errors import ConflictingUpload, StaleUpdate
from fedserver.strategy import Update
from fedserver.weights import NamedArrays, check_compatible

__all__ = ["ConflictingUpload", "StaleUpdate", "UploadInbox"]


class UploadInbox:
    """Collects one round's uploads, one per client.

    ``reference``, when given (the global model the round started from), is the model every
    upload must be compatible with: a bad upload is refused at ``offer`` with
    ``IncompatibleUpdate`` and the rest of the round survives it. The inbox keeps
    references to the offered arrays; it does not copy them.
    """

    def __init__(self, round_id: int, *, reference: NamedArrays | None = None) -> None:
        self._round_id = round_id
        self._reference = reference
        self._accepted: dict[int, Update] = {}
        self._key_owner: dict[str, int] = {}
        self._duplicates = 0

    @property
    def round_id(self) -> int:
        """The round this inbox collects."""
        return self._round_id

    @property
    def duplicates(self) -> int:
        """Copies offered and dropped as duplicates so far."""
        return self._duplicates

    def offer(
        self,
        client_id: int,
        round_id: int,
        arrays: NamedArrays,
        weight: float,
        key: str | None = None,
    ) -> bool:
        """Accept an upload (True) or drop it as a duplicate (False).

        ``key`` is the upload's idempotency key, ``f"{client_id}:{round_id}"`` by default. A
        copy is a duplicate when its key was seen, or when this client already has an
        upload this round (whatever its key or path).

        Raises ``StaleUpdate`` for another round, ``ConflictingUpload`` for a key that a
        different client used this round, ``ValueError`` for a negative or non-finite
        weight, and ``IncompatibleUpdate`` when ``arrays`` does not fit the reference.
        """
        if round_id != self._round_id:
            raise StaleUpdate(
                f"client {client_id}: update for round {round_id}, but round "
                f"{self._round_id} is being collected"
            )
        key = f"{client_id}:{round_id}" if key is None else key
        owner = self._key_owner.get(key)
        if owner is not None and owner != client_id:
            raise ConflictingUpload(
                f"client {client_id}: idempotency key {key!r} was already used by client "
                f"{owner} in round {round_id}"
            )
        if owner is not None or client_id in self._accepted:
            self._key_owner.setdefault(key, client_id)
            self._duplicates += 1
            return False
        if not math.isfinite(weight) or weight < 0:
            raise ValueError(
                f"client {client_id}: weight must be finite and non-negative, got {weight}"
            )
        if self._reference is not None:
            try:
                check_compatible(self._reference, arrays)
            except ValueError as err:
                raise type(err)(f"client {client_id}: {err}") from err
        self._key_owner[key] = client_id
        self._accepted[client_id] = (arrays, float(weight))
        return True

    def clients(self) -> tuple[int, ...]:
        """Clients with an accepted upload, in increasing id order."""
        return tuple(sorted(self._accepted))

    def updates(self) -> list[Update]:
        """Accepted ``(arrays, weight)`` pairs in increasing client id order.

        The order does not depend on arrival order, so a round aggregates to the same bits
        however its uploads were interleaved.
        """
        return [self._accepted[c] for c in self.clients()]

    def __len__(self) -> int:
        return len(self._accepted)
