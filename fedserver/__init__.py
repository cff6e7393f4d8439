"""Federation: aggregation strategies, the weight codec, the upload inbox, the simulated
lossy channel, and the live HTTP service with its client. numpy and safetensors; no torch.

Modules (the first five are imported by ``import fedserver``; the rest on demand, so the
offline trainer does not load the HTTP stack):

- ``weights``: ``NamedArrays`` and ``check_compatible``.
- ``strategy``: ``fedavg`` (weighted mean), ``median``, ``trimmed_mean``, ``aggregate``,
  over a list of updates or their ``stack`` (``StackedUpdates``, ``UpdateStack``).
- ``codec``: safetensors bytes and files (never pickle), ``checksum``.
- ``inbox``: ``UploadInbox``, one round's uploads with duplicates removed.
- ``channel``: ``SimulatedChannel``, one round over a lossy link (Sections 5.4-5.6).
- ``wire``: the HTTP wire formats, ``f32`` (safetensors) and ``f16z`` (float16, shuffled,
  zstd).
- ``store``: the SQLite ledger and model files of a state folder.
- ``rounds``: ``Coordinator``, synchronous rounds and buffered asynchronous aggregation.
- ``app``: the FastAPI service, assembled from ``api`` (its routes, response bodies and
  refusals, one concern a module); ``cli``: ``fedserver serve``; ``local``:
  ``LocalServer``, a real server process on loopback.
- ``client``: ``FedClient`` (blocking, retries, multipath) and ``BackgroundClient``.

Exceptions (all in ``fedserver.errors``; every one is a ``ValueError``)::

    ValueError
    └── FederationError          data about federation is wrong
        ├── IncompatibleUpdate   tensors differ from the model: name, shape, dtype, NaN/inf
        │   └── UpdateOutOfBounds    ||update - base|| beyond the configured bound
        ├── MalformedWeights     bytes that are not a safetensors model of float tensors
        │   ├── ChecksumMismatch     a body whose SHA-256 is not the declared one
        │   └── BodyTooLarge         a body (or its inflation) beyond the model's size
        ├── OutOfRange           a number from a client out of range or not finite
        ├── StaleUpdate          an upload for a round other than the one being collected
        │   └── TooStale             a base version further behind than accepted
        ├── ConflictingUpload    an idempotency key reused by another client
        ├── UnknownBaseVersion   a base model the server never published
        └── NotSelected          an upload from a client the round did not select

The client's own errors (``FedClientError``, ``Rejected``, ``Unreachable``) are in
``fedserver.client``.

Strategies also raise plain ``ValueError`` for an empty list of updates, a negative or
non-finite weight, a zero total weight (fedavg) or an unknown strategy name.
"""

from fedserver.channel import RoundResult, SimulatedChannel, participants
from fedserver.codec import checksum, decode, encode, load_file, save_file
from fedserver.errors import (
    BodyTooLarge,
    ChecksumMismatch,
    ConflictingUpload,
    FederationError,
    IncompatibleUpdate,
    MalformedWeights,
    NotSelected,
    OutOfRange,
    StaleUpdate,
    TooStale,
    UnknownBaseVersion,
    UpdateOutOfBounds,
)
from fedserver.inbox import UploadInbox
from fedserver.strategy import STRATEGIES, Update, aggregate, fedavg, median, trimmed_mean
from fedserver.weights import NamedArrays, check_compatible

__all__ = [
    "STRATEGIES",
    "BodyTooLarge",
    "ChecksumMismatch",
    "ConflictingUpload",
    "FederationError",
    "IncompatibleUpdate",
    "MalformedWeights",
    "NamedArrays",
    "NotSelected",
    "OutOfRange",
    "RoundResult",
    "SimulatedChannel",
    "StaleUpdate",
    "TooStale",
    "UnknownBaseVersion",
    "Update",
    "UpdateOutOfBounds",
    "UploadInbox",
    "aggregate",
    "check_compatible",
    "checksum",
    "decode",
    "encode",
    "fedavg",
    "load_file",
    "median",
    "participants",
    "save_file",
    "trimmed_mean",
]
