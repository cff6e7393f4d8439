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
