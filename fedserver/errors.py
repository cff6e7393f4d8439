"""The errors fedserver raises; the whole tree is drawn in the package docstring.

Every one is a ``ValueError``: each says that a piece of data (an update, a byte string,
a round number) is wrong, and names what is wrong with it.
"""

from __future__ import annotations


class FederationError(ValueError):
    """Base of the errors about federation data."""


class IncompatibleUpdate(FederationError):
    """An update's tensors do not match the reference model (name, shape, dtype, finiteness)."""


class MalformedWeights(FederationError):
    """Bytes (or arrays) that are not a valid safetensors model of floating-point tensors."""


class StaleUpdate(FederationError):
    """An update offered for a round other than the one being collected."""


class ConflictingUpload(FederationError):
    """An idempotency key already used by a different client in the same round."""


class ChecksumMismatch(MalformedWeights):
    """A body whose SHA-256 is not the checksum its sender declared."""


class UnknownBaseVersion(FederationError):
    """An update that claims a base model the server never published (or no longer accepts)."""


class NotSelected(FederationError):
    """An update from a client that was not selected for the round it names."""


class UpdateOutOfBounds(IncompatibleUpdate):
    """An update that moves the model further from its base than the configured bound."""


class TooStale(StaleUpdate):
    """An update whose base lags the current model by more than the server accepts."""
