"""The errors fedserver raises (the whole tree is drawn in the package docstring), and the
refusal codes the HTTP service answers with.

Every error is a ``ValueError``: each says that a piece of data (an update, a byte string,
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


class BodyTooLarge(MalformedWeights):
    """A body larger than the model it claims to be could be, or one that inflates beyond it."""


class OutOfRange(FederationError):
    """A number from a client (an experience weight, say) outside its accepted range, or not
    finite."""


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


REFUSALS: dict[str, tuple[int, str]] = {
    "bad_request": (400, "a header or parameter missing, malformed or out of range"),
    "checksum_mismatch": (400, "the body's SHA-256 differs from X-Checksum-Sha256"),
    "malformed_weights": (400, "not a safetensors (or f16z) model of float tensors"),
    "unauthorized": (401, "no token, or a token of no one"),
    "forbidden": (403, "the token belongs to another client"),
    "unknown_client": (403, "an unregistered client"),
    "no_such_round": (404, "a round that never opened"),
    "no_such_version": (404, "a model version never published (or pruned)"),
    "not_found": (404, "no such path"),
    "method_not_allowed": (405, "the path does not take that method"),
    "body_timeout": (408, "the body did not arrive within body_timeout_s"),
    "round_closed": (409, "the upload names a closed round, one not yet open, or none (sync)"),
    "not_selected": (409, "the client was not drawn for this round"),
    "unknown_base_version": (409, "a base version never published (or pruned)"),
    "too_stale": (409, "a base more than max_staleness versions behind"),
    "key_conflict": (409, "the idempotency key was used by another client"),
    "too_large": (413, "a body, or what it inflates to, larger than the model or max_body_bytes"),
    "unsupported_format": (415, "a Content-Type that is not a wire format"),
    "incompatible_update": (422, "tensor names, shapes or dtypes unlike the model, NaN or inf"),
    "update_out_of_bounds": (422, "||update - base|| > max_update_ratio * ||base||"),
    "too_many_uploads": (429, "the client has max_uploads_per_client uploads in progress"),
    "server_busy": (429, "no upload slot freed within body_timeout_s"),
}
"""Every refusal the HTTP service answers: code -> (HTTP status, when). docs/fedserver.md
lists the same (a test keeps the two equal)."""

_ERROR_CODES: tuple[tuple[type[ValueError], str], ...] = (
    (BodyTooLarge, "too_large"),
    (ChecksumMismatch, "checksum_mismatch"),
    (MalformedWeights, "malformed_weights"),
    (UpdateOutOfBounds, "update_out_of_bounds"),
    (IncompatibleUpdate, "incompatible_update"),
    (TooStale, "too_stale"),
    (StaleUpdate, "round_closed"),
    (NotSelected, "not_selected"),
    (UnknownBaseVersion, "unknown_base_version"),
    (ConflictingUpload, "key_conflict"),
    (OutOfRange, "bad_request"),
)


def refusal_code(err: ValueError) -> str:
    """The ``REFUSALS`` code for an error about an upload (``incompatible_update`` for a
    plain ``ValueError``: data that does not fit)."""
    for kind, code in _ERROR_CODES:
        if isinstance(err, kind):
            return code
    return "incompatible_update"
