"""Array aliases and the shape checks every world-model module shares."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


def _shape_text(shape: tuple[int | None, ...]) -> str:
    dims = ", ".join("n" if d is None else str(d) for d in shape)
    return f"({dims},)" if len(shape) == 1 else f"({dims})"


def frozen_array(value: npt.ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    """A read-only float64 copy of ``value``, checked against ``shape`` (None: any length)."""
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(
        want is not None and want != got for want, got in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{name}: expected shape {_shape_text(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite")
    arr.setflags(write=False)
    return arr


def points_array(points: npt.ArrayLike, dim: int, name: str = "points") -> FloatArray:
    """``points`` as a float64 (m, dim) array without copying; ValueError on another shape."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (m, {dim}), got {arr.shape}")
    return arr


def row_norms(vectors: FloatArray) -> FloatArray:
    """Euclidean norm along the last axis: (..., d) -> (...)."""
    return np.sqrt(np.einsum("...i,...i->...", vectors, vectors))
