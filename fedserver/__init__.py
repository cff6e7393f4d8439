"""Federation server parts: aggregation strategies, the weight codec, the upload inbox and
the simulated lossy channel. numpy and safetensors only; no torch.

Modules:

- ``weights``: ``NamedArrays`` and ``check_compatible``.
- ``strategy``: ``fedavg`` (weighted mean), ``median``, ``trimmed_mean``, ``aggregate``.
- ``codec``: safetensors bytes and files (never pickle), ``checksum``.
- ``inbox``: ``UploadInbox``, one round's uploads with duplicates removed.
- ``channel``: ``SimulatedChannel``, one round over a lossy link (Sections 5.4-5.6).

Exceptions (all in ``fedserver.errors``; every one is a ``ValueError``)::

    ValueError
    └── FederationError          data about federation is wrong
        ├── IncompatibleUpdate   tensors differ from the model: name, shape, dtype, NaN/inf
        ├── MalformedWeights     bytes that are not a safetensors model of float tensors
        ├── StaleUpdate          an upload for a round other than the one being collected
        └── ConflictingUpload    an idempotency key reused by another client in a round

Strategies also raise plain ``ValueError`` for an empty list of updates, a negative or
non-finite weight, a zero total weight (fedavg) or an unknown strategy name.
"""

from fedserver.channel import RoundResult, SimulatedChannel, participants
from fedserver.codec import checksum, decode, encode, load_file, save_file
from fedserver.errors import (
    ConflictingUpload,
    FederationError,
    IncompatibleUpdate,
    MalformedWeights,
    StaleUpdate,
)
from fedserver.inbox import UploadInbox
from fedserver.strategy import STRATEGIES, Update, aggregate, fedavg, median, trimmed_mean
from fedserver.weights import NamedArrays, check_compatible

__all__ = [
    "STRATEGIES",
    "ConflictingUpload",
    "FederationError",
    "IncompatibleUpdate",
    "MalformedWeights",
    "NamedArrays",
    "RoundResult",
    "SimulatedChannel",
    "StaleUpdate",
    "Update",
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
