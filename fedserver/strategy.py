"""Aggregation strategies: pure functions from client updates to a global model.

An update is ``(arrays, weight)``: a client's model weights and its experience weight
(environment steps trained on since the last round, say). The updates come either as a
sequence of such pairs or as ``StackedUpdates``, one float64 matrix whose row i is update
i laid out flat (what the server fills as uploads arrive, so that aggregating is one pass
over one matrix). Every function validates its input the same way: at least one update,
every update compatible with the first (same names, shapes, floating dtype, finite
values), every weight finite and non-negative. The aggregate is computed in float64 and
returned in the updates' dtype; a sequence and its ``stack`` give the same bits.

Speed (bench/fedserver_load.py, docs/results.md): FedAvg is one float64 matrix-vector
product (BLAS) over the stacked rows; the median and the trimmed mean sort blocks of
coordinates, each block transposed so that a coordinate's n values are contiguous (one
SIMD sort per row) and small enough to stay in cache. Finiteness is checked on what each
pass computes anyway (FedAvg's result, each sorted block's ends), not in a pass of its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import NoReturn, TypeAlias

import numpy as np

from fedserver.errors import IncompatibleUpdate
from fedserver.weights import Layout, NamedArrays, check_compatible, check_finite

Update: TypeAlias = tuple[NamedArrays, float]
"""One client's model weights and its experience weight."""

STRATEGIES = ("fedavg", "median", "trimmed_mean")
"""Names ``aggregate`` knows (the mission schema's ``federation.strategy``)."""

__all__ = [
    "STRATEGIES",
    "StackedUpdates",
    "Update",
    "UpdateStack",
    "Updates",
    "aggregate",
    "fedavg",
    "median",
    "stack",
    "trimmed_mean",
]

# Coordinates per sorted block: about 2 MiB of float32 whatever the client count, so a
# block, its sorted copy and its transposed middle stay in the core's cache.
_BLOCK_VALUES = 1 << 19


@dataclass(frozen=True, eq=False)
class StackedUpdates:
    """n updates as one matrix: row i is update i's tensors flattened and laid end to end in
    ``layout`` order, in float64 (exact for float32 and float16 weights)."""

    layout: Layout
    rows: np.ndarray
    """float64 (n, layout.size), C-contiguous."""
    weights: np.ndarray
    """float64 (n,): the experience weights."""

    def __len__(self) -> int:
        return int(self.weights.size)

    def tensor(self, name: str) -> np.ndarray:
        """float64 (n, elements): every update's tensor ``name`` (a view)."""
        t = self.layout.names.index(name)
        return self.rows[:, self.layout.offsets[t] : self.layout.offsets[t + 1]]


Updates: TypeAlias = "Sequence[Update] | StackedUpdates"
"""What every strategy takes: a sequence of ``(arrays, weight)`` or its ``stack``."""


class UpdateStack:
    """Rows for up to ``capacity`` updates of one layout, filled slot by slot as they arrive.

    ``stacked()`` gives the filled slots in slot order: the server gives each selected client
    its slot by registration order, so a round aggregates to the same bits however its
    uploads were interleaved. The arrays are copied in; the caller's are not kept.
    """

    def __init__(self, layout: Layout, capacity: int) -> None:
        self.layout = layout
        self.capacity = capacity
        self._rows = np.zeros((capacity, layout.size), dtype=np.float64)
        self._weights = np.zeros(capacity, dtype=np.float64)
        self._filled = np.zeros(capacity, dtype=bool)

    def clear(self) -> None:
        """Empty every slot (the rows' memory is kept for the next round)."""
        self._filled[:] = False
        self._weights[:] = 0.0

    def put(self, slot: int, arrays: NamedArrays, weight: float) -> None:
        """Copy one update into ``slot`` (its names, shapes and dtypes already checked)."""
        _put_row(self._rows[slot], self.layout, arrays)
        self._weights[slot] = weight
        self._filled[slot] = True

    def __len__(self) -> int:
        return int(self._filled.sum())

    def stacked(self) -> StackedUpdates:
        """The filled slots, in slot order (a view when every slot is filled)."""
        if self._filled.all():
            return StackedUpdates(self.layout, self._rows, self._weights.copy())
        if not self._filled.any():
            raise ValueError("cannot aggregate an empty list of updates")
        keep = np.flatnonzero(self._filled)
        return StackedUpdates(self.layout, self._rows[keep], self._weights[keep])


def stack(updates: Sequence[Update]) -> StackedUpdates:
    """The updates as one float64 matrix (checked as the module docstring says, finiteness
    aside: the strategies check that on their results)."""
    reference = _validate(updates)
    layout = Layout.of(reference)
    rows = np.empty((len(updates), layout.size), dtype=np.float64)
    for row, (arrays, _) in zip(rows, updates, strict=True):
        _put_row(row, layout, arrays)
    weights = np.array([w for _, w in updates], dtype=np.float64)
    return StackedUpdates(layout, rows, weights)


def fedavg(updates: Updates) -> NamedArrays:
    """Weighted mean of the updates, each weighted by its experience weight.

    This is FedAvg as McMahan et al. define it: W_G = Σ n_i W_i / Σ n_i. The paper's Eq. 1
    writes a plain sum, W_G = Σ W_i, which would multiply the weights by the number of
    clients every round; we take the weighted mean instead. Equal weights give the plain
    (unweighted) mean.

    The weights are first scaled by a power of two that brings the largest into [0.5, 1)
    (exact, so the shares are the same bits as n_i / Σ n_i wherever that sum is finite):
    weights near the float maximum, which overflowed Σ n_i to inf and every share to 0, now
    give the right mean. The mean is one float64 matrix-vector product (BLAS) over the
    stacked rows; a list is stacked first, so both give the same bits.
    """
    st = updates if isinstance(updates, StackedUpdates) else stack(updates)
    _check_weights(st.weights)
    shares = _shares(st.weights)
    flat = np.dot(shares, st.rows)
    zero = shares == 0.0
    out: NamedArrays = {}
    offsets = st.layout.offsets
    for t, (name, shape, dtype) in enumerate(
        zip(st.layout.names, st.layout.shapes, st.layout.dtypes, strict=True)
    ):
        mean = flat[offsets[t] : offsets[t + 1]]
        # A NaN or inf in any update with a positive share makes its coordinate of the
        # mean NaN or inf: one check of the result covers them all. A zero share may be
        # skipped by BLAS, so those rows are checked on their own (rarely any).
        if not np.isfinite(mean).all() or (
            zero.any() and not np.isfinite(st.tensor(name)[zero]).all()
        ):
            _raise_non_finite_tensor(st.tensor(name), name)
        out[name] = mean.astype(dtype).reshape(shape)
    return out


def median(updates: Updates) -> NamedArrays:
    """Coordinate-wise median of the updates; the experience weights are ignored.

    With an even number of updates a coordinate is the mean of its two middle values.
    Robust to fewer than half of the clients sending arbitrary (finite) values.
    """
    n = len(updates)

    def pick(ordered: np.ndarray) -> np.ndarray:
        if n % 2:
            return ordered[:, n // 2]
        low = ordered[:, n // 2 - 1].astype(np.float64)
        return (low + ordered[:, n // 2]) / 2

    return _coordinate_wise(updates, pick)


def trimmed_mean(updates: Updates, trim_ratio: float) -> NamedArrays:
    """Coordinate-wise mean after dropping the floor(trim_ratio * n) lowest and highest values.

    The experience weights are ignored. ``trim_ratio`` is in [0, 0.5); 0 is the plain mean.
    """
    if not 0.0 <= trim_ratio < 0.5:
        raise ValueError(f"trim_ratio must be in [0, 0.5), got {trim_ratio}")
    n = len(updates)
    # The tolerance keeps 0.3 * 10 = 3.0000000000000004 and 0.29 * 100 = 28.999999999999996
    # at 3 and 29; the cap keeps at least one value whatever the rounding.
    cut = min(math.floor(trim_ratio * n + 1e-9), (n - 1) // 2)

    def mean_of_middle(ordered: np.ndarray) -> np.ndarray:
        # (kept, coords), C-ordered: numpy then sums each coordinate's values one after
        # another in ascending order, as the mean over axis 0 of a sorted stack does.
        middle = np.ascontiguousarray(ordered[:, cut : n - cut].T)
        total = np.add.reduce(middle, axis=0, dtype=np.float64)
        return np.true_divide(total, n - 2 * cut)

    return _coordinate_wise(updates, mean_of_middle)


def aggregate(name: str, updates: Updates, *, trim_ratio: float = 0.1) -> NamedArrays:
    """Aggregate with the strategy called ``name`` (one of ``STRATEGIES``).

    ``trim_ratio`` is read by ``trimmed_mean`` only.
    """
    strategies: dict[str, Callable[[Updates], NamedArrays]] = {
        "fedavg": fedavg,
        "median": median,
        "trimmed_mean": lambda u: trimmed_mean(u, trim_ratio),
    }
    if name not in strategies:
        raise ValueError(f"unknown strategy {name!r}; expected one of {list(STRATEGIES)}")
    return strategies[name](updates)


# -- the pieces ---------------------------------------------------------------------------


def _validate(updates: Sequence[Update]) -> NamedArrays:
    """Check names, shapes, dtypes and weights; return the first update's arrays."""
    if len(updates) == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    reference = updates[0][0]
    for i, (arrays, weight) in enumerate(updates):
        _check_weight(i, weight)
        try:
            check_compatible(reference, arrays, finite=False)
        except ValueError as err:
            raise type(err)(f"update {i} does not match update 0: {err}") from err
    return reference


def _check_weight(i: int, weight: float) -> None:
    if not math.isfinite(weight) or weight < 0:
        raise ValueError(f"update {i}: weight must be finite and non-negative, got {weight}")


def _check_weights(weights: np.ndarray) -> None:
    if weights.size == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    for i, w in enumerate(weights.tolist()):
        _check_weight(i, w)


def _shares(weights: np.ndarray) -> np.ndarray:
    """weights / Σ weights, computed so that no weight or sum can overflow."""
    largest = float(weights.max())
    if largest <= 0.0:
        raise ValueError(
            f"fedavg needs a positive total weight; the {weights.size} updates weigh 0 in all"
        )
    _, exponent = math.frexp(largest)
    scaled = np.ldexp(weights, -exponent)  # exact: a power of two; the largest in [0.5, 1)
    total = float(scaled.sum())  # at most n: finite
    return scaled / total


def _put_row(row: np.ndarray, layout: Layout, arrays: NamedArrays) -> None:
    offsets = layout.offsets
    for i, name in enumerate(layout.names):
        np.copyto(row[offsets[i] : offsets[i + 1]], arrays[name].reshape(-1))


def _raise_non_finite_tensor(rows: np.ndarray, name: str) -> NoReturn:
    """Name the first update with a NaN or inf in tensor ``name`` (a refusal's slow path);
    ``rows`` are that tensor's values, one row per update."""
    for i, row in enumerate(rows):
        try:
            check_finite(name, row)
        except IncompatibleUpdate as err:
            raise IncompatibleUpdate(f"update {i} does not match update 0: {err}") from None
    raise ValueError(f"tensor {name!r}: the weighted mean overflows the float64 range")


def _blocks(updates: Updates) -> Iterator[tuple[str, np.ndarray, slice]]:
    """(tensor name, block, where in the flat tensor): blocks of (coords, n) values in the
    tensor's dtype, each coordinate's n values contiguous, n the number of updates."""
    if isinstance(updates, StackedUpdates):
        _check_weights(updates.weights)
        layout, n = updates.layout, len(updates)
        step = max(256, _BLOCK_VALUES // max(n, 1))
        for name, size, dtype in zip(layout.names, layout.sizes, layout.dtypes, strict=True):
            rows = updates.tensor(name)
            for lo in range(0, size, step):
                hi = min(lo + step, size)
                yield name, rows[:, lo:hi].T.astype(dtype, order="C"), slice(lo, hi)
        return
    reference = _validate(updates)
    n = len(updates)
    step = max(256, _BLOCK_VALUES // n)
    for name, ref in reference.items():
        flats = [arrays[name].reshape(-1) for arrays, _ in updates]
        for lo in range(0, ref.size, step):
            hi = min(lo + step, ref.size)
            yield name, np.stack([f[lo:hi] for f in flats], axis=1), slice(lo, hi)


def _coordinate_wise(updates: Updates, reduce: Callable[[np.ndarray], np.ndarray]) -> NamedArrays:
    """Sort every coordinate's values and ``reduce`` each sorted block to one value each."""
    if len(updates) == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    if isinstance(updates, StackedUpdates):
        layout = updates.layout
    else:
        layout = Layout.of(_validate(updates))
    out = {
        name: np.empty(math.prod(shape), dtype=dtype)
        for name, shape, dtype in zip(layout.names, layout.shapes, layout.dtypes, strict=True)
    }
    for name, block, where in _blocks(updates):
        block.sort(axis=1)
        # NaN sorts last and -inf first, so the two ends show any non-finite value.
        if not (np.isfinite(block[:, 0]).all() and np.isfinite(block[:, -1]).all()):
            _raise_non_finite_in(updates, name)
        out[name][where] = reduce(block)
    return {
        name: out[name].reshape(shape)
        for name, shape in zip(layout.names, layout.shapes, strict=True)
    }


def _raise_non_finite_in(updates: Updates, name: str) -> NoReturn:
    if isinstance(updates, StackedUpdates):
        rows = updates.tensor(name)
    else:
        rows = np.stack([arrays[name].reshape(-1) for arrays, _ in updates])
    _raise_non_finite_tensor(rows, name)
