"""Named model weights, their ``Layout``, and the check that an update fits the model it
claims to update."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

from fedserver.errors import IncompatibleUpdate

NamedArrays: TypeAlias = dict[str, np.ndarray]
"""Model weights by tensor name (``actor.0.weight``), floating-point arrays (float32 in use)."""

__all__ = ["IncompatibleUpdate", "Layout", "NamedArrays", "check_compatible", "check_finite"]


def check_compatible(
    reference: NamedArrays, candidate: NamedArrays, *, finite: bool = True
) -> None:
    """Raise ``IncompatibleUpdate`` naming the first tensor where ``candidate`` does not fit.

    The candidate must have exactly the reference's tensor names, and for each the same shape
    and the same floating-point dtype, with only finite values (unless ``finite`` is False:
    a caller that checks finiteness on its own result). Names are checked first (missing,
    then extra), then tensors in the reference's order.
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
        if finite:
            check_finite(name, arr)


def check_finite(name: str, arr: np.ndarray) -> None:
    """Raise ``IncompatibleUpdate`` if tensor ``name`` holds NaN or inf."""
    ok = np.isfinite(arr)
    if not ok.all():
        raise IncompatibleUpdate(
            f"tensor {name!r} has {int(ok.size - ok.sum())} non-finite values (NaN or inf)"
        )


@dataclass(frozen=True)
class Layout:
    """The names, shapes and dtypes of a model's tensors, in order: what every update must be.

    A model's coordinates laid end to end, tensor after tensor, give one flat vector of
    ``size`` values; ``offsets[i]`` is where tensor i starts in it.
    """

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    dtypes: tuple[np.dtype, ...]

    @classmethod
    def of(cls, model: NamedArrays) -> Layout:
        return cls(
            names=tuple(model),
            shapes=tuple(tuple(int(d) for d in a.shape) for a in model.values()),
            dtypes=tuple(np.dtype(a.dtype) for a in model.values()),
        )

    @property
    def sizes(self) -> tuple[int, ...]:
        """Elements per tensor."""
        return tuple(math.prod(s) for s in self.shapes)

    @property
    def offsets(self) -> tuple[int, ...]:
        """Where each tensor starts in the flat vector (len(names) + 1 entries, last = size)."""
        out = [0]
        for n in self.sizes:
            out.append(out[-1] + n)
        return tuple(out)

    @property
    def size(self) -> int:
        """Elements in all (the flat vector's length)."""
        return sum(self.sizes)

    @property
    def nbytes(self) -> int:
        """Bytes of all tensors in their own dtypes."""
        return sum(n * d.itemsize for n, d in zip(self.sizes, self.dtypes, strict=True))
