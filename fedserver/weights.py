"""Named model weights and the check that an update fits the model it claims to update."""

from __future__ import annotations

from typing import TypeAlias

import numpy as np

from fedserver.errors import IncompatibleUpdate

NamedArrays: TypeAlias = dict[str, np.ndarray]
"""Model weights by tensor name (``actor.0.weight``), floating-point arrays (float32 in use)."""

__all__ = ["IncompatibleUpdate", "NamedArrays", "check_compatible"]


def check_compatible(reference: NamedArrays, candidate: NamedArrays) -> None:
    """Raise ``IncompatibleUpdate`` naming the first tensor where ``candidate`` does not fit.

    The candidate must have exactly the reference's tensor names, and for each the same shape
    and the same floating-point dtype, with only finite values. Names are checked first
    (missing, then extra), then tensors in the reference's order.
    """
    missing = [name for name in reference if name not in candidate]
    if missing:
        raise IncompatibleUpdate(
            f"tensor {missing[0]!r} is missing from the update ({len(missing)} missing in all)"
        )
    extra = [name for name in candidate if name not in reference]
    if extra:
        raise IncompatibleUpdate(
            f"tensor {extra[0]!r} is not in the model ({len(extra)} unexpected in all)"
        )
    for name, ref in reference.items():
        arr = candidate[name]
        if not isinstance(arr, np.ndarray):
            raise IncompatibleUpdate(
                f"tensor {name!r} is a {type(arr).__name__}, expected a numpy array"
            )
        if arr.shape != ref.shape:
            raise IncompatibleUpdate(f"tensor {name!r} has shape {arr.shape}, expected {ref.shape}")
        if arr.dtype != ref.dtype:
            raise IncompatibleUpdate(f"tensor {name!r} has dtype {arr.dtype}, expected {ref.dtype}")
        if not np.issubdtype(arr.dtype, np.floating):
            raise IncompatibleUpdate(
                f"tensor {name!r} has dtype {arr.dtype}; model weights must be floating point"
            )
        finite = np.isfinite(arr)
        if not finite.all():
            raise IncompatibleUpdate(
                f"tensor {name!r} has {int(finite.size - finite.sum())} non-finite values "
                "(NaN or inf)"
            )
